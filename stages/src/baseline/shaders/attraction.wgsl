// IceWaterAttraction on the device (stages/src/baseline/ice_water_attraction.rs): each water
// particle's pull towards the ice particles in the lattice cells around it and towards the
// water particles in the neighbour grid of grid.wgsl (cell = the reach), in the CPU's order.
struct Params {
    lorigin: vec3<f32>, lspacing: f32, // ice lattice
    ldims: vec3<u32>, nw: u32,         // lattice cells per axis, water particles
    k_ice: f32, k_water: f32, r: f32, floor_d2: f32, // m^2/s^2, m^2/s^2, m, m^2
    reach: i32, pad0: u32, pad1: u32, pad2: u32,     // lattice cells searched each way
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> water: array<u32>;
@group(0) @binding(2) var<storage, read> pos: array<f32>;
@group(0) @binding(3) var<storage, read_write> ext: array<f32>;
@group(0) @binding(4) var<storage, read> lattice: array<u32>;
@group(0) @binding(8) var<storage, read_write> wx: array<vec4<f32>>;

fn position(i: u32) -> vec3<f32> {
    return vec3<f32>(pos[3u * i], pos[3u * i + 1u], pos[3u * i + 2u]);
}

@compute @workgroup_size(64)
fn gather(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k < P.nw) {
        wx[k] = vec4<f32>(position(water[k]), 0.0);
    }
}

@compute @workgroup_size(64)
fn attract(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= P.nw) {
        return;
    }
    let xi = wx[k].xyz;
    let r2 = P.r * P.r;
    var a = vec3<f32>(0.0);
    let c = vec3<i32>(floor((xi - P.lorigin) / P.lspacing));
    for (var dz = -P.reach; dz <= P.reach; dz++) {
        for (var dy = -P.reach; dy <= P.reach; dy++) {
            for (var dx = -P.reach; dx <= P.reach; dx++) {
                let j = occupant(c + vec3<i32>(dx, dy, dz), P.ldims);
                if (j != NONE) {
                    let d = position(j) - xi;
                    let d2 = dot(d, d);
                    if (d2 < r2) {
                        a += P.k_ice * d / max(d2, P.floor_d2);
                    }
                }
            }
        }
    }
    let g = gcoords(xi);
    for (var dz = -1; dz <= 1; dz++) {
        for (var dy = -1; dy <= 1; dy++) {
            for (var dx = -1; dx <= 1; dx++) {
                let q = g + vec3<i32>(dx, dy, dz);
                if (!gvalid(q)) {
                    continue;
                }
                let cell = gkey(q);
                for (var m = gstart[cell]; m < gstart[cell + 1u]; m++) {
                    let j = gsorted[m];
                    if (j == k) {
                        continue;
                    }
                    let d = wx[j].xyz - xi;
                    let d2 = dot(d, d);
                    if (d2 < r2) {
                        a += P.k_water * d / max(d2, P.floor_d2);
                    }
                }
            }
        }
    }
    let i = water[k];
    ext[3u * i] = a.x;
    ext[3u * i + 1u] = a.y;
    ext[3u * i + 2u] = a.z;
}
