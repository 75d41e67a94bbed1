// The ice lattice on the device (framework/src/lattice.rs `Lattice::device_words`): bricks of
// 8x8x8 cells; words [0, nb) are the brick table (slot per brick, linear over the brick grid,
// or 0xffffffff where no cell of the brick holds a particle), slot s's cells follow at
// nb + 512 s (linear within the brick). A shader that appends this declares
// `lattice: array<u32>`.

// The particle in cell u (inside a lattice of `dims` cells), or 0xffffffff.
fn lattice_word(u: vec3<u32>, dims: vec3<u32>) -> u32 {
    let bd = (dims + vec3<u32>(7u)) / 8u;
    let b = u / 8u;
    let slot = lattice[b.x + bd.x * (b.y + bd.y * b.z)];
    if (slot == 0xffffffffu) {
        return 0xffffffffu;
    }
    let l = u % 8u;
    return lattice[bd.x * bd.y * bd.z + slot * 512u + l.x + 8u * (l.y + 8u * l.z)];
}
