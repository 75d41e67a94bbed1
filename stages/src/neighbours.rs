//! A uniform grid over points, built by counting sort (deterministic, O(n)), for fixed-radius
//! neighbour queries in SPH and particle interactions.

use icemelt_framework::glam::{IVec3, Vec3};

/// Points bucketed into cubic cells of edge `cell`.
pub struct Grid {
    origin: Vec3,
    cell: f32,
    dims: IVec3,
    start: Vec<u32>,
    /// Point indices sorted by cell.
    pub sorted: Vec<u32>,
}

impl Grid {
    /// Buckets `points` (all inside `lo .. hi`, others clamped to the border cells).
    pub fn build(points: &[Vec3], lo: Vec3, hi: Vec3, cell: f32) -> Grid {
        let mut g = Grid {
            origin: lo,
            cell,
            dims: IVec3::ONE,
            start: vec![],
            sorted: vec![],
        };
        g.rebuild(points, lo, hi, cell);
        g
    }

    /// [`Grid::build`] again, reusing this grid's buffers (a loop of substeps then allocates
    /// nothing once the grid has reached its largest size).
    pub fn rebuild(&mut self, points: &[Vec3], lo: Vec3, hi: Vec3, cell: f32) {
        self.origin = lo;
        self.cell = cell;
        self.dims = (((hi - lo) / cell).ceil().as_ivec3()).max(IVec3::ONE);
        let ncell = (self.dims.x * self.dims.y * self.dims.z) as usize;
        self.start.clear();
        self.start.resize(ncell + 1, 0);
        self.sorted.clear();
        self.sorted.resize(points.len(), 0);
        // Count into start[k + 1], turn that into each cell's first slot, then place the
        // points, which moves start[k + 1] to the cell's end: the next cell's first slot.
        let keys: Vec<u32> = points.iter().map(|&p| self.key(self.coords(p))).collect();
        for &k in &keys {
            self.start[k as usize + 1] += 1;
        }
        let mut first = 0;
        for c in &mut self.start[1..] {
            (*c, first) = (first, first + *c);
        }
        for (i, &k) in keys.iter().enumerate() {
            let slot = &mut self.start[k as usize + 1];
            self.sorted[*slot as usize] = i as u32;
            *slot += 1;
        }
    }

    fn coords(&self, p: Vec3) -> IVec3 {
        // Truncation equals floor wherever the clamp keeps the value (at and above zero).
        ((p - self.origin) / self.cell)
            .as_ivec3()
            .clamp(IVec3::ZERO, self.dims - IVec3::ONE)
    }

    fn key(&self, c: IVec3) -> u32 {
        (c.x + self.dims.x * (c.y + self.dims.y * c.z)) as u32
    }

    /// The 9 runs of the sorted order that make up the 27 cells around `p` (the three cells
    /// along x of each (y, z) row are consecutive in [`Grid::sorted`]; rows outside the grid
    /// are empty runs), in a fixed order. After the points are permuted into sorted order the
    /// runs index them directly, so a query reads contiguous memory.
    pub fn rows(&self, p: Vec3) -> [std::ops::Range<usize>; 9] {
        let c = self.coords(p);
        let (x0, x1) = ((c.x - 1).max(0), (c.x + 1).min(self.dims.x - 1));
        std::array::from_fn(|k| {
            let (y, z) = (c.y + k as i32 % 3 - 1, c.z + k as i32 / 3 - 1);
            if y < 0 || z < 0 || y >= self.dims.y || z >= self.dims.z {
                return 0..0;
            }
            let a = self.start[self.key(IVec3::new(x0, y, z)) as usize] as usize;
            let b = self.start[self.key(IVec3::new(x1, y, z)) as usize + 1] as usize;
            a..b
        })
    }

    /// Calls `f(j)` for every point in the 27 cells around `p` (a superset of those within one
    /// cell edge), in a fixed order.
    pub fn for_near(&self, p: Vec3, mut f: impl FnMut(u32)) {
        let c = self.coords(p);
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let q = c + IVec3::new(dx, dy, dz);
                    if q.cmplt(IVec3::ZERO).any() || q.cmpge(self.dims).any() {
                        continue;
                    }
                    let k = self.key(q) as usize;
                    for &j in &self.sorted[self.start[k] as usize..self.start[k + 1] as usize] {
                        f(j);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_same_neighbours_as_brute_force() {
        let mut x = 12345u64;
        let mut rnd = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x % 10_000) as f32 / 10_000.0
        };
        let pts: Vec<Vec3> = (0..500).map(|_| Vec3::new(rnd(), rnd(), rnd())).collect();
        let g = Grid::build(&pts, Vec3::ZERO, Vec3::ONE, 0.1);
        for (i, &p) in pts.iter().enumerate().take(50) {
            let mut near = vec![];
            g.for_near(p, |j| {
                if pts[j as usize].distance(p) < 0.1 {
                    near.push(j)
                }
            });
            near.sort();
            let brute: Vec<u32> = (0..pts.len() as u32)
                .filter(|&j| pts[j as usize].distance(p) < 0.1)
                .collect();
            assert_eq!(near, brute, "point {i}");
            let mut rows = vec![];
            for r in g.rows(p) {
                rows.extend(r.map(|k| g.sorted[k]));
            }
            let mut cells = vec![];
            g.for_near(p, |j| cells.push(j));
            rows.sort();
            cells.sort();
            assert_eq!(rows, cells, "point {i}: the rows are the 27 cells");
        }
    }
}
