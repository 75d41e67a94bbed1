//! The voxel lattice: lattice index (i, j, k) <-> particle index, with O(1) neighbour queries.

use glam::{IVec3, Vec3};

/// Marker for "no particle" / "no cell".
pub const NONE: u32 = u32::MAX;

/// The six face directions (+x, -x, +y, -y, +z, -z).
pub const FACES: [IVec3; 6] = [
    IVec3::new(1, 0, 0),
    IVec3::new(-1, 0, 0),
    IVec3::new(0, 1, 0),
    IVec3::new(0, -1, 0),
    IVec3::new(0, 0, 1),
    IVec3::new(0, 0, -1),
];

/// Cells along each edge of a brick: the lattice stores its map in 8x8x8 bricks, allocated
/// only where a cell holds a particle.
pub const BRICK: u32 = 8;

/// Cells in one brick.
pub const BRICK_CELLS: usize = (BRICK * BRICK * BRICK) as usize;

/// A regular grid of cubic cells, each holding at most one particle.
///
/// Cell (i, j, k) covers `origin + spacing * [i, i+1) x [j, j+1) x [k, k+1)`; +y is up. A
/// cell's linear index is `i + nx (j + ny k)` whatever the storage.
///
/// The map from cells to particles is stored in bricks of 8x8x8 cells, each allocated when its
/// first cell is filled and released when its last is emptied (released bricks are reused), so
/// its memory follows the ice, not the domain: 4 bytes per cell of an allocated brick, plus 12
/// bytes per brick of the whole domain for the brick table and its change stamps (at most
/// 1/40 byte per domain cell). Words `[0, nb)` of [`Lattice::device_words`] are the brick
/// table (slot or [`NONE`] per brick, linear over the brick grid), and slot `s`'s cells
/// follow at `nb + 512 s` (linear within the brick); the device shaders read it so.
#[derive(Debug)]
pub struct Lattice {
    /// Number of cells along x, y, z.
    pub dims: [u32; 3],
    /// Position of the minimum corner of cell (0, 0, 0), m.
    pub origin: Vec3,
    /// Cell edge length, m.
    pub spacing: f32,
    /// Bricks along x, y, z.
    bricks: [u32; 3],
    /// The brick table (slot per brick, or [`NONE`]), then the slots' cells.
    words: Vec<u32>,
    /// Filled cells per slot (0: the slot is free).
    fill: Vec<u16>,
    /// Free slots, reused last freed first.
    free: Vec<u32>,
    /// Per brick: the change count when one of its cells last changed (0: never).
    stamps: Vec<u64>,
    /// Changes so far.
    changes: u64,
    /// Cells that hold a particle.
    occupied: usize,
    /// This lattice's identity for [`Watch`] (a clone or a new lattice gets a new one).
    id: u64,
}

fn fresh_id() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static NEXT: AtomicU64 = AtomicU64::new(1);
    NEXT.fetch_add(1, Ordering::Relaxed)
}

impl Clone for Lattice {
    fn clone(&self) -> Self {
        Lattice {
            dims: self.dims,
            origin: self.origin,
            spacing: self.spacing,
            bricks: self.bricks,
            words: self.words.clone(),
            fill: self.fill.clone(),
            free: self.free.clone(),
            stamps: self.stamps.clone(),
            changes: self.changes,
            occupied: self.occupied,
            id: fresh_id(),
        }
    }
}

/// Equal: the same geometry and the same particle in every cell (however the bricks lie).
impl PartialEq for Lattice {
    fn eq(&self, o: &Self) -> bool {
        self.dims == o.dims
            && self.origin == o.origin
            && self.spacing == o.spacing
            && self.occupied == o.occupied
            && self.occupied_cells().all(|(l, p)| o.get_linear(l) == p)
    }
}

impl Lattice {
    /// An empty lattice (no brick allocated).
    pub fn new(dims: [u32; 3], origin: Vec3, spacing: f32) -> Self {
        let bricks = dims.map(|d| d.div_ceil(BRICK));
        let nb = bricks.iter().map(|&d| d as usize).product();
        Lattice {
            dims,
            origin,
            spacing,
            bricks,
            words: vec![NONE; nb],
            fill: vec![],
            free: vec![],
            stamps: vec![0; nb],
            changes: 0,
            occupied: 0,
            id: fresh_id(),
        }
    }

    /// Number of cells.
    pub fn cell_count(&self) -> usize {
        self.dims.iter().map(|&d| d as usize).product()
    }

    /// Volume of one cell, m^3.
    pub fn cell_volume(&self) -> f32 {
        self.spacing * self.spacing * self.spacing
    }

    /// Linear index of (i, j, k), or `None` outside the lattice.
    #[inline]
    pub fn linear(&self, c: IVec3) -> Option<u32> {
        self.inside(c)
            .then(|| (c.x as u32) + self.dims[0] * ((c.y as u32) + self.dims[1] * (c.z as u32)))
    }

    #[inline]
    fn inside(&self, c: IVec3) -> bool {
        let [nx, ny, nz] = self.dims;
        c.x >= 0
            && c.y >= 0
            && c.z >= 0
            && (c.x as u32) < nx
            && (c.y as u32) < ny
            && (c.z as u32) < nz
    }

    /// (i, j, k) of a linear index.
    #[inline]
    pub fn coords(&self, linear: u32) -> IVec3 {
        let [nx, ny, _] = self.dims;
        IVec3::new(
            (linear % nx) as i32,
            ((linear / nx) % ny) as i32,
            (linear / (nx * ny)) as i32,
        )
    }

    /// Centre of cell (i, j, k), m.
    #[inline]
    pub fn centre(&self, c: IVec3) -> Vec3 {
        self.origin + (c.as_vec3() + Vec3::splat(0.5)) * self.spacing
    }

    /// The cell containing a point (may be outside the lattice).
    #[inline]
    pub fn cell_of_point(&self, p: Vec3) -> IVec3 {
        let u = (p - self.origin) / self.spacing;
        IVec3::new(floor_i32(u.x), floor_i32(u.y), floor_i32(u.z))
    }

    /// Brick of a cell inside the lattice (linear over the brick grid), and the cell's index
    /// within it.
    #[inline]
    fn brick_of(&self, c: IVec3) -> (usize, usize) {
        let u = c.as_uvec3();
        let b = u / BRICK;
        let l = u % BRICK;
        let [bx, by, _] = self.bricks;
        (
            (b.x + bx * (b.y + by * b.z)) as usize,
            (l.x + BRICK * (l.y + BRICK * l.z)) as usize,
        )
    }

    #[inline]
    fn word(&self, slot: u32, local: usize) -> u32 {
        self.words[self.stamps.len() + slot as usize * BRICK_CELLS + local]
    }

    /// Particle at (i, j, k), if any.
    #[inline]
    pub fn at(&self, c: IVec3) -> Option<u32> {
        if !self.inside(c) {
            return None;
        }
        let (b, local) = self.brick_of(c);
        let slot = self.words[b];
        if slot == NONE {
            return None;
        }
        let p = self.word(slot, local);
        (p != NONE).then_some(p)
    }

    /// Whether (i, j, k) is inside the lattice and holds a particle.
    #[inline]
    pub fn occupied(&self, c: IVec3) -> bool {
        self.at(c).is_some()
    }

    /// Number of occupied cells among the six face neighbours of (i, j, k).
    pub fn face_neighbours(&self, c: IVec3) -> u32 {
        FACES.iter().filter(|&&d| self.occupied(c + d)).count() as u32
    }

    /// Particle stored in a linear cell (or [`NONE`]); the cell must be inside the lattice.
    #[inline]
    pub fn get_linear(&self, linear: u32) -> u32 {
        debug_assert!((linear as usize) < self.cell_count());
        self.at(self.coords(linear)).unwrap_or(NONE)
    }

    pub(crate) fn set_linear(&mut self, linear: u32, particle: u32) {
        let (b, local) = self.brick_of(self.coords(linear));
        let nb = self.stamps.len();
        let mut slot = self.words[b];
        if slot == NONE {
            if particle == NONE {
                return;
            }
            slot = match self.free.pop() {
                Some(s) => s,
                None => {
                    self.words.extend(std::iter::repeat_n(NONE, BRICK_CELLS));
                    self.fill.push(0);
                    self.fill.len() as u32 - 1
                }
            };
            self.words[b] = slot;
        }
        let cell = &mut self.words[nb + slot as usize * BRICK_CELLS + local];
        let was = *cell;
        *cell = particle;
        match (was == NONE, particle == NONE) {
            (true, false) => {
                self.occupied += 1;
                self.fill[slot as usize] += 1;
            }
            (false, true) => {
                self.occupied -= 1;
                self.fill[slot as usize] -= 1;
                if self.fill[slot as usize] == 0 {
                    self.words[b] = NONE;
                    self.free.push(slot);
                }
            }
            _ => {}
        }
        if (was == NONE) != (particle == NONE) {
            self.changes += 1;
            self.stamps[b] = self.changes;
        }
    }

    /// What the device mirror of the lattice holds: the brick table, then the bricks (see
    /// [`Lattice`]).
    pub fn device_words(&self) -> &[u32] {
        &self.words
    }

    /// Bricks along x, y, z.
    pub fn brick_dims(&self) -> [u32; 3] {
        self.bricks
    }

    /// Bricks allocated now (holding at least one particle).
    pub fn bricks_allocated(&self) -> usize {
        self.fill.len() - self.free.len()
    }

    /// Bytes the lattice holds (its map, the brick table and the stamps).
    pub fn bytes(&self) -> usize {
        self.words.len() * 4 + self.stamps.len() * 8 + self.fill.len() * 2 + self.free.len() * 4
    }

    /// The occupied cells as (linear cell, particle), brick by brick (bricks in linear order
    /// over the brick grid, cells in linear order within each).
    pub fn occupied_cells(&self) -> impl Iterator<Item = (u32, u32)> + '_ {
        let nb = self.stamps.len();
        (0..nb)
            .filter(move |&b| self.words[b] != NONE)
            .flat_map(move |b| {
                let slot = self.words[b] as usize;
                let o = self.brick_origin(b);
                let cells = &self.words[nb + slot * BRICK_CELLS..nb + (slot + 1) * BRICK_CELLS];
                cells
                    .iter()
                    .enumerate()
                    .filter(|(_, &p)| p != NONE)
                    .map(move |(local, &p)| {
                        let l = local as u32;
                        let c = o + IVec3::new(
                            (l % BRICK) as i32,
                            (l / BRICK % BRICK) as i32,
                            (l / (BRICK * BRICK)) as i32,
                        );
                        (self.linear(c).expect("an allocated cell is inside"), p)
                    })
            })
    }

    /// Minimum cell of brick `b`.
    fn brick_origin(&self, b: usize) -> IVec3 {
        let [bx, by, _] = self.bricks;
        let b = b as u32;
        IVec3::new(
            (b % bx) as i32,
            (b / bx % by) as i32,
            (b / (bx * by)) as i32,
        ) * BRICK as i32
    }

    /// Calls `f` with the particle of each occupied cell (i, j, k), i in `i0..=i1`, in order of i
    /// (cells outside the lattice and empty bricks are skipped).
    #[inline]
    pub fn for_each_in_row(&self, j: i32, k: i32, i0: i32, i1: i32, mut f: impl FnMut(u32)) {
        let [nx, ny, nz] = self.dims.map(|d| d as i32);
        if j < 0 || k < 0 || j >= ny || k >= nz {
            return;
        }
        let (i0, i1) = (i0.max(0), i1.min(nx - 1));
        if i0 > i1 {
            return;
        }
        let nb = self.stamps.len();
        let [bx, by, _] = self.bricks;
        let (bj, bk) = ((j as u32 / BRICK), (k as u32 / BRICK));
        let row = (BRICK * (j as u32 % BRICK + BRICK * (k as u32 % BRICK))) as usize;
        for b in i0 as u32 / BRICK..=i1 as u32 / BRICK {
            let slot = self.words[(b + bx * (bj + by * bk)) as usize];
            if slot == NONE {
                continue;
            }
            let lo = (i0 as u32).max(b * BRICK) - b * BRICK;
            let hi = (i1 as u32).min(b * BRICK + BRICK - 1) - b * BRICK;
            let base = nb + slot as usize * BRICK_CELLS + row;
            for &p in &self.words[base + lo as usize..=base + hi as usize] {
                if p != NONE {
                    f(p);
                }
            }
        }
    }

    /// Number of occupied cells.
    pub fn occupied_count(&self) -> usize {
        self.occupied
    }
}

/// A value per lattice cell, stored in 8x8x8 bricks allocated on first write: memory follows
/// the cells written, not the domain. Reads of a cell never written give the default.
#[derive(Clone, Debug, Default)]
pub struct BrickMap<T> {
    dims: [u32; 3],
    bricks: [u32; 3],
    /// Slot per brick of the domain, or [`NONE`].
    table: Vec<u32>,
    /// The slots' values, 512 per slot.
    data: Vec<T>,
    /// The value of a cell never written.
    empty: T,
}

impl<T: Copy> BrickMap<T> {
    /// A map over a lattice of `dims` cells, every cell `empty`.
    pub fn new(dims: [u32; 3], empty: T) -> Self {
        let bricks = dims.map(|d| d.div_ceil(BRICK));
        BrickMap {
            dims,
            bricks,
            table: vec![NONE; bricks.iter().map(|&b| b as usize).product()],
            data: vec![],
            empty,
        }
    }

    /// The index of cell `c` in `data` if its brick is allocated, else `Err(brick)`; `None`
    /// outside the lattice.
    #[inline]
    fn locate(&self, c: IVec3) -> Option<Result<usize, usize>> {
        let [nx, ny, nz] = self.dims;
        if c.x < 0 || c.y < 0 || c.z < 0 || c.x as u32 >= nx || c.y as u32 >= ny || c.z as u32 >= nz
        {
            return None;
        }
        let u = c.as_uvec3();
        let (b, l) = (u / BRICK, u % BRICK);
        let b = (b.x + self.bricks[0] * (b.y + self.bricks[1] * b.z)) as usize;
        let local = (l.x + BRICK * (l.y + BRICK * l.z)) as usize;
        Some(match self.table[b] {
            NONE => Err(b),
            slot => Ok(slot as usize * BRICK_CELLS + local),
        })
    }

    /// The value at cell `c` (the default outside the lattice or where never written).
    #[inline]
    pub fn get(&self, c: IVec3) -> T {
        match self.locate(c) {
            Some(Ok(i)) => self.data[i],
            _ => self.empty,
        }
    }

    /// The value at cell `c` to change, if its brick is allocated.
    #[inline]
    pub fn get_mut(&mut self, c: IVec3) -> Option<&mut T> {
        match self.locate(c) {
            Some(Ok(i)) => Some(&mut self.data[i]),
            _ => None,
        }
    }

    /// Sets cell `c` (inside the lattice), allocating its brick.
    pub fn set(&mut self, c: IVec3, value: T) {
        let i = match self.locate(c).expect("BrickMap::set inside the lattice") {
            Ok(i) => i,
            Err(b) => {
                let slot = self.data.len() / BRICK_CELLS;
                self.table[b] = slot as u32;
                self.data
                    .extend(std::iter::repeat_n(self.empty, BRICK_CELLS));
                let u = c.as_uvec3() % BRICK;
                slot * BRICK_CELLS + (u.x + BRICK * (u.y + BRICK * u.z)) as usize
            }
        };
        self.data[i] = value;
    }

    /// Cells along x, y, z.
    pub fn dims(&self) -> [u32; 3] {
        self.dims
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.table.len() * 4 + self.data.len() * std::mem::size_of::<T>()
    }
}

/// Follows a lattice's occupancy from call to call: which cells were filled or emptied since
/// the last look, found from the bricks changed since then (the rest are not read). Holds a
/// bit per cell of the bricks it has seen occupied.
#[derive(Clone, Debug, Default)]
pub struct Watch {
    /// The lattice followed and its change count at the last look.
    seen: Option<(u64, u64)>,
    /// Occupancy bits of each brick seen with a particle.
    bits: std::collections::HashMap<usize, [u64; BRICK_CELLS / 64]>,
}

impl Watch {
    /// The cells whose occupancy changed since the last call, as (linear cell, occupied now),
    /// in brick order; `None` when `lat` is not the lattice of the last call (or on the first
    /// call): the watch then starts from `lat` as it is, and the caller rebuilds from it.
    pub fn changes(&mut self, lat: &Lattice) -> Option<Vec<(u32, bool)>> {
        let nb = lat.stamps.len();
        let bits_of = |b: usize| {
            let mut out = [0u64; BRICK_CELLS / 64];
            let slot = lat.words[b];
            if slot != NONE {
                let cells = &lat.words[nb + slot as usize * BRICK_CELLS..][..BRICK_CELLS];
                for (l, &p) in cells.iter().enumerate() {
                    out[l / 64] |= ((p != NONE) as u64) << (l % 64);
                }
            }
            out
        };
        let fresh = self.seen.is_none_or(|(id, _)| id != lat.id);
        let since = self.seen.map_or(0, |s| s.1);
        self.seen = Some((lat.id, lat.changes));
        if fresh {
            self.bits.clear();
            for b in (0..nb).filter(|&b| lat.words[b] != NONE) {
                self.bits.insert(b, bits_of(b));
            }
            return None;
        }
        let mut out = vec![];
        for b in (0..nb).filter(|&b| lat.stamps[b] > since) {
            let now = bits_of(b);
            let was = self.bits.get(&b).copied().unwrap_or_default();
            let o = lat.brick_origin(b);
            for (w, (&n, &p)) in now.iter().zip(&was).enumerate() {
                let mut diff = n ^ p;
                while diff != 0 {
                    let bit = diff.trailing_zeros() as usize;
                    diff &= diff - 1;
                    let l = (w * 64 + bit) as u32;
                    let c = o + IVec3::new(
                        (l % BRICK) as i32,
                        (l / BRICK % BRICK) as i32,
                        (l / (BRICK * BRICK)) as i32,
                    );
                    out.push((
                        lat.linear(c).expect("a changed cell is inside"),
                        n >> bit & 1 == 1,
                    ));
                }
            }
            if now == [0; BRICK_CELLS / 64] {
                self.bits.remove(&b);
            } else {
                self.bits.insert(b, now);
            }
        }
        Some(out)
    }
}

/// `v.floor() as i32` (saturating likewise, NaN to 0) without the call into libm that the
/// baseline x86-64 target makes for `floor`.
#[inline]
pub fn floor_i32(v: f32) -> i32 {
    let t = v as i32;
    t.saturating_sub((v < t as f32) as i32)
}

/// `v.ceil() as i32`, likewise.
#[inline]
pub fn ceil_i32(v: f32) -> i32 {
    let t = v as i32;
    t.saturating_add((v > t as f32) as i32)
}

#[cfg(test)]
mod tests {
    use super::*;

    use proptest::prelude::*;

    /// The dense map a lattice stands for, read through its device words as the shaders do.
    fn device_read(lat: &Lattice, c: IVec3) -> u32 {
        let w = lat.device_words();
        let bd = lat.dims.map(|d| d.div_ceil(8));
        let u = c.as_uvec3();
        let slot = w[((u.x / 8) + bd[0] * ((u.y / 8) + bd[1] * (u.z / 8))) as usize];
        if slot == NONE {
            return NONE;
        }
        let nb = (bd[0] * bd[1] * bd[2]) as usize;
        w[nb + slot as usize * 512 + ((u.x % 8) + 8 * ((u.y % 8) + 8 * (u.z % 8))) as usize]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        /// Random fills and clears on a lattice whose sides are not multiples of a brick: every
        /// read (host, row, device words, occupied list) agrees with a dense reference map,
        /// the watch reports exactly the cells whose occupancy changed, and the bricks held
        /// are those with a particle.
        #[test]
        fn the_bricked_map_reads_as_the_dense_map_it_stands_for(
            dims in prop::array::uniform3(1u32..21),
            ops in prop::collection::vec((0u32..10_000, prop::bool::ANY), 1..400),
            looks in 1usize..5,
        ) {
            let mut lat = Lattice::new(dims, Vec3::ZERO, 1.0);
            let n = lat.cell_count();
            let mut dense = vec![NONE; n];
            let mut watch = Watch::default();
            prop_assert!(watch.changes(&lat).is_none());
            let mut seen = dense.clone();
            for (step, chunk) in ops.chunks(ops.len().div_ceil(looks)).enumerate() {
                for (k, &(cell, fill)) in chunk.iter().enumerate() {
                    let l = cell % n as u32;
                    let p = if fill { (step * 1000 + k) as u32 } else { NONE };
                    lat.set_linear(l, p);
                    dense[l as usize] = p;
                }
                let changes = watch.changes(&lat).expect("the same lattice");
                let mut want: Vec<(u32, bool)> = (0..n)
                    .filter(|&l| (dense[l] != NONE) != (seen[l] != NONE))
                    .map(|l| (l as u32, dense[l] != NONE))
                    .collect();
                let mut got = changes.clone();
                got.sort_unstable();
                want.sort_unstable();
                prop_assert_eq!(got, want);
                seen = dense.clone();
            }
            for l in 0..n as u32 {
                let c = lat.coords(l);
                prop_assert_eq!(lat.get_linear(l), dense[l as usize]);
                prop_assert_eq!(lat.at(c), Some(dense[l as usize]).filter(|&p| p != NONE));
                prop_assert_eq!(device_read(&lat, c), dense[l as usize]);
            }
            prop_assert_eq!(lat.occupied_count(), dense.iter().filter(|&&p| p != NONE).count());
            let mut listed: Vec<(u32, u32)> = lat.occupied_cells().collect();
            listed.sort_unstable();
            let want: Vec<(u32, u32)> = (0..n as u32)
                .filter(|&l| dense[l as usize] != NONE)
                .map(|l| (l, dense[l as usize]))
                .collect();
            prop_assert_eq!(listed, want);
            let held: std::collections::BTreeSet<[i32; 3]> = (0..n as u32)
                .filter(|&l| dense[l as usize] != NONE)
                .map(|l| (lat.coords(l) / 8).to_array())
                .collect();
            prop_assert_eq!(lat.bricks_allocated(), held.len());
            let [nx, ny, nz] = dims.map(|d| d as i32);
            for k in -1..=nz {
                for j in -1..=ny {
                    let (i0, i1) = ((j * 7 + k) % 5 - 2, nx + (j % 3) - 1);
                    let mut row = vec![];
                    lat.for_each_in_row(j, k, i0, i1, |p| row.push(p));
                    let want: Vec<u32> = (i0..=i1)
                        .filter_map(|i| lat.at(IVec3::new(i, j, k)))
                        .collect();
                    prop_assert_eq!(row, want);
                }
            }
            // A clone is another lattice to a watch.
            prop_assert!(watch.changes(&lat.clone()).is_none());
            let mut again = Lattice::new(dims, Vec3::ZERO, 1.0);
            for (l, p) in lat.occupied_cells() {
                again.set_linear(l, p);
            }
            prop_assert!(again == lat);
        }

        /// A brick map reads back what was written and the default elsewhere.
        #[test]
        fn a_brick_map_reads_back_what_was_written(
            dims in prop::array::uniform3(1u32..20),
            writes in prop::collection::vec((0u32..10_000, -50i32..50), 0..200),
        ) {
            let mut map = BrickMap::new(dims, -1i32);
            let lat = Lattice::new(dims, Vec3::ZERO, 1.0);
            let n = lat.cell_count() as u32;
            let mut dense = vec![-1; n as usize];
            for &(l, v) in &writes {
                map.set(lat.coords(l % n), v);
                dense[(l % n) as usize] = v;
            }
            for l in 0..n {
                prop_assert_eq!(map.get(lat.coords(l)), dense[l as usize]);
            }
            prop_assert_eq!(map.get(IVec3::new(-1, 0, 0)), -1);
            prop_assert!(map.get_mut(IVec3::from_array(dims.map(|d| d as i32))).is_none());
        }
    }

    #[test]
    fn memory_follows_the_ice_not_the_domain() {
        // A 26^3 cube in a 1024^3 domain (the small cube at Cells(1024)).
        let dims = [1024; 3];
        let mut lat = Lattice::new(dims, Vec3::ZERO, 1e-4);
        for z in 500..526 {
            for y in 0..26 {
                for x in 500..526 {
                    let l = lat.linear(IVec3::new(x, y, z)).unwrap();
                    lat.set_linear(l, l);
                }
            }
        }
        assert_eq!(lat.occupied_count(), 26 * 26 * 26);
        // 4 x 4 x 4 bricks (26 cells from 500 meet bricks 62..=65), the table and stamps.
        assert_eq!(lat.bricks_allocated(), 4 * 4 * 4);
        assert!(lat.bytes() < 30 << 20, "{} bytes", lat.bytes());
        // Emptying the cube releases every brick, and the next fill reuses them.
        let cells: Vec<u32> = lat.occupied_cells().map(|c| c.0).collect();
        for &l in &cells {
            lat.set_linear(l, NONE);
        }
        assert_eq!(lat.bricks_allocated(), 0);
        let before = lat.device_words().len();
        lat.set_linear(cells[0], 7);
        assert_eq!(
            (lat.bricks_allocated(), lat.device_words().len()),
            (1, before)
        );
    }

    #[test]
    fn floor_and_ceil_match_the_library_on_every_kind_of_value() {
        let mut values = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            2.999_999_8,
            -2.999_999_8,
            1e-30,
            -1e-30,
            16_777_217.0,
            -16_777_217.0,
            3e9,
            -3e9,
            f32::MAX,
            f32::MIN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
        ];
        values.extend((-2000..2000).map(|k| k as f32 * 0.013_7));
        for v in values {
            assert_eq!(floor_i32(v), v.floor() as i32, "floor {v}");
            assert_eq!(ceil_i32(v), v.ceil() as i32, "ceil {v}");
        }
    }
}
