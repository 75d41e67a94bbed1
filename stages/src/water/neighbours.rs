//! A uniform grid over points, built by counting sort (deterministic, O(n)), for fixed-radius
//! neighbour queries in SPH and particle interactions.

use icemelt_framework::glam::{IVec3, Vec3, Vec4};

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

    /// Each cell's first slot in [`Grid::sorted`] and, last, the number of points (cells in
    /// x-fastest order): what a device kernel walks to visit a cell's points.
    pub fn starts(&self) -> &[u32] {
        &self.start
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

    /// One past the last slot of [`Grid::sorted`] that the 27 cells around any point at or
    /// before `p`'s cell (in the sorted order) can hold.
    pub fn reach(&self, p: Vec3) -> usize {
        // The block's highest cell is (x + 1, y + 1, z + 1); its end is the next cell's start.
        let top =
            self.key(self.coords(p)) as usize + 1 + (self.dims.x * (1 + self.dims.y)) as usize;
        self.start[(top + 1).min(self.start.len() - 1)] as usize
    }

    /// The 25 runs of the sorted order that make up the 5 x 5 x 5 cells around `p` (for a
    /// grid of cells of half the query radius: 15.6 instead of 27 radius^3 of candidates), in
    /// a fixed order; rows outside the grid are empty runs.
    pub fn rows2(&self, p: Vec3) -> [std::ops::Range<usize>; 25] {
        self.block_rows::<25>(p, 2)
    }

    /// The 9 runs of the sorted order that make up the 27 cells around `p` (the three cells
    /// along x of each (y, z) row are consecutive in [`Grid::sorted`]; rows outside the grid
    /// are empty runs), in a fixed order. After the points are permuted into sorted order the
    /// runs index them directly, so a query reads contiguous memory.
    pub fn rows(&self, p: Vec3) -> [std::ops::Range<usize>; 9] {
        self.block_rows::<9>(p, 1)
    }

    /// The `K = (2 reach + 1)^2` rows of the block of cells within `reach` cells of `p`'s.
    fn block_rows<const K: usize>(&self, p: Vec3, reach: i32) -> [std::ops::Range<usize>; K] {
        let side = 2 * reach + 1;
        debug_assert_eq!(K as i32, side * side);
        let c = self.coords(p);
        let (x0, x1) = ((c.x - reach).max(0), (c.x + reach).min(self.dims.x - 1));
        // The first cell of the middle row, and the steps to the rows around it.
        let mid = self.key(IVec3::new(x0, c.y, c.z)) as isize;
        let (len, dy, dz) = (
            (x1 - x0 + 1) as isize,
            self.dims.x as isize,
            (self.dims.x * self.dims.y) as isize,
        );
        std::array::from_fn(|k| {
            let (oy, oz) = (k as i32 % side - reach, k as i32 / side - reach);
            let (y, z) = (c.y + oy, c.z + oz);
            if y < 0 || z < 0 || y >= self.dims.y || z >= self.dims.z {
                return 0..0;
            }
            let first = (mid + oy as isize * dy + oz as isize * dz) as usize;
            self.start[first] as usize..self.start[first + len as usize] as usize
        })
    }
}

/// Points, m, one column per axis, so that a pass over candidates can load four of them at a
/// time into 4-lane vectors.
#[derive(Default)]
pub struct Columns {
    /// x of each point.
    pub x: Vec<f32>,
    /// y of each point.
    pub y: Vec<f32>,
    /// z of each point.
    pub z: Vec<f32>,
}

impl Columns {
    /// The columns of `points`, reusing these buffers.
    pub fn fill(&mut self, points: &[Vec3]) {
        for (c, k) in [&mut self.x, &mut self.y, &mut self.z].into_iter().zip(0..) {
            c.clear();
            c.extend(points.iter().map(|p| p[k]));
        }
    }

    /// Points `j .. j + 4` minus `origin` (given splatted, one vector per axis), as three
    /// 4-lane vectors.
    #[inline]
    pub fn offsets4(&self, j: usize, origin: [Vec4; 3]) -> [Vec4; 3] {
        [
            Vec4::from_slice(&self.x[j..j + 4]) - origin[0],
            Vec4::from_slice(&self.y[j..j + 4]) - origin[1],
            Vec4::from_slice(&self.z[j..j + 4]) - origin[2],
        ]
    }
}

/// `p` splatted, one 4-lane vector per axis.
#[inline]
pub fn splat3(p: Vec3) -> [Vec4; 3] {
    [Vec4::splat(p.x), Vec4::splat(p.y), Vec4::splat(p.z)]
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
        // A grid rebuilt from another point set gives the same as one built afresh.
        let mut g = Grid::build(&pts[..100], Vec3::splat(0.2), Vec3::ONE, 0.3);
        g.rebuild(&pts, Vec3::ZERO, Vec3::ONE, 0.1);
        let fresh = Grid::build(&pts, Vec3::ZERO, Vec3::ONE, 0.1);
        assert_eq!((&g.start, &g.sorted), (&fresh.start, &fresh.sorted));
        // The reach of a point bounds the rows of every point sorted before it.
        let mut furthest = 0;
        for &k in &g.sorted {
            let p = pts[k as usize];
            furthest = g.rows(p).iter().fold(furthest, |a, r| a.max(r.end));
            assert!(furthest <= g.reach(p), "point {k}");
        }
        for (i, &p) in pts.iter().enumerate() {
            let mut read: Vec<u32> = g
                .rows(p)
                .into_iter()
                .flat_map(|r| r.map(|k| g.sorted[k]))
                .collect();
            read.sort();
            // The runs are exactly the points of the 27 cells around p's cell ...
            let c = g.coords(p);
            let block: Vec<u32> = (0..pts.len() as u32)
                .filter(|&j| (g.coords(pts[j as usize]) - c).abs().max_element() <= 1)
                .collect();
            assert_eq!(read, block, "point {i}: the rows are the 27 cells");
            // ... so they hold every point within one cell edge.
            let near: Vec<u32> = read
                .iter()
                .copied()
                .filter(|&j| pts[j as usize].distance(p) < 0.1)
                .collect();
            let brute: Vec<u32> = (0..pts.len() as u32)
                .filter(|&j| pts[j as usize].distance(p) < 0.1)
                .collect();
            assert_eq!(near, brute, "point {i}");
        }
    }
}
