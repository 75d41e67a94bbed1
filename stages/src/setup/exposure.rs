//! Interior / external classification of ice particles (Sec. 3): a particle is interior when
//! ice touches all six faces of its voxel. Open faces resting on a floor, table or ceiling
//! touch that plane, not air.

use icemelt_framework::glam::{IVec3, Vec3};
use icemelt_framework::lattice::{BrickMap, Watch, FACES, NONE};
use icemelt_framework::scene::{Facing, Plane};
use icemelt_framework::Lattice;

/// Whether face `dir` (one of [`FACES`]) of cell `c` rests on one of the planes.
pub fn face_on_plane(lat: &Lattice, c: IVec3, dir: IVec3, planes: &[Plane]) -> bool {
    if dir.y == 0 {
        return false;
    }
    let centre: Vec3 = lat.centre(c);
    let face_y = centre.y + 0.5 * lat.spacing * dir.y as f32;
    planes.iter().any(|p| {
        let facing_ok = matches!((p.facing, dir.y), (Facing::Up, -1) | (Facing::Down, 1));
        let in_rect = p.rect.is_none_or(|(lo, hi)| {
            centre.x >= lo.x && centre.x <= hi.x && centre.z >= lo.y && centre.z <= hi.y
        });
        facing_ok && in_rect && (face_y - p.height).abs() <= 0.5 * lat.spacing
    })
}

/// (open faces, air faces) of cell `c`, treating cells for which `gone` is true as empty.
pub fn classify(
    lat: &Lattice,
    c: IVec3,
    planes: &[Plane],
    gone: impl Fn(u32) -> bool,
) -> (u32, u32) {
    classify_with(lat, c, planes, |n| lat.at(n).is_some_and(|p| !gone(p)))
}

/// (open faces, air faces) of cell `c`, where `filled` says which cells hold ice.
pub fn classify_with(
    lat: &Lattice,
    c: IVec3,
    planes: &[Plane],
    filled: impl Fn(IVec3) -> bool,
) -> (u32, u32) {
    let mut open = 0;
    let mut air = 0;
    for d in FACES {
        if !filled(c + d) {
            open += 1;
            if !face_on_plane(lat, c, d, planes) {
                air += 1;
            }
        }
    }
    (open, air)
}

/// Ratio of true to staircase surface area at cell `c`: a voxel surface with unit normal n has
/// `|n_x| + |n_y| + |n_z|` times the area of the smooth surface it approximates (1 on a face
/// aligned with an axis, 1.5 on average over a sphere). The normal is estimated from the ice
/// occupancy of the 5x5x5 block around `c`, weighted by `exp(-|d|^2 / 1.44)` (isotropic: the
/// 3x3x3 block weighted by `d / |d|` over-counted a voxelised sphere's area by 3.5% at any
/// resolution, this one by 1.2% at 8 voxels across the radius and 0.3% at 20); with no
/// estimate (an isolated voxel) the factor is 1. [`StaircaseNormals`] keeps the same sums up
/// to date for a whole lattice.
pub fn staircase_factor(lat: &Lattice, c: IVec3) -> f64 {
    let mut g = IVec3::ZERO;
    for (d, w) in block() {
        if lat.occupied(c + d) {
            g += d * w;
        }
    }
    factor_of(g)
}

/// The factor of a fixed-point occupancy gradient.
fn factor_of(g: IVec3) -> f64 {
    let g = g.as_dvec3();
    let len = g.length();
    if len < 1e-3 * WEIGHTS[0] as f64 {
        return 1.0;
    }
    let n = g / len;
    1.0 / (n.x.abs() + n.y.abs() + n.z.abs())
}

/// The offsets of the 5x5x5 block (centre excluded) with their weights.
fn block() -> impl Iterator<Item = (IVec3, i32)> {
    (-2..=2).flat_map(|dz| {
        (-2..=2).flat_map(move |dy| {
            (-2..=2).filter_map(move |dx| {
                let d = IVec3::new(dx, dy, dz);
                (d != IVec3::ZERO).then(|| (d, WEIGHTS[d.length_squared() as usize]))
            })
        })
    })
}

/// `exp(-|d|^2 / 1.44)` by `|d|^2` (0..=12), in units of 2^-16: the sums are exact integers,
/// so they do not depend on the order in which cells change.
const WEIGHTS: [i32; 13] = [
    65536, 32726, 16342, 8160, 4075, 2035, 1016, 507, 253, 127, 63, 32, 16,
];

/// The occupancy gradients of [`staircase_factor`] for the cells of a lattice that have been
/// asked for, updated by the cells that changed since the last call (a melting solid loses a
/// few cells per step; the 124-cell sums are then not rebuilt for each exposed particle). A
/// cell's sum is formed when it is first asked for ([`StaircaseNormals::prepare`]), so memory
/// and the first call's work follow the surface, not the domain. Not part of any
/// configuration: equal whatever it holds.
#[derive(Clone, Debug, Default)]
pub struct StaircaseNormals {
    /// The lattice's occupancy changes since the last update.
    watch: Watch,
    /// Per cell: the gradient, or [`UNSET`] in x until it is asked for (bricked: memory
    /// follows the cells asked for).
    grad: BrickMap<IVec3>,
}

/// A gradient not formed yet.
const UNSET: i32 = i32::MIN;

impl PartialEq for StaircaseNormals {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl StaircaseNormals {
    /// Forms the gradients of the linear cells `cells` not formed yet (after
    /// [`StaircaseNormals::update`] with the same lattice), in parallel: each gathers its
    /// block, the same integer sum the updates keep.
    pub fn prepare(&mut self, lat: &Lattice, cells: &[u32]) {
        use rayon::prelude::*;
        let mut todo: Vec<u32> = cells
            .iter()
            .copied()
            .filter(|&l| l != NONE && self.grad.get(lat.coords(l)).x == UNSET)
            .collect();
        todo.sort_unstable();
        todo.dedup();
        let sums: Vec<IVec3> = todo
            .par_iter()
            .map(|&l| {
                let c = lat.coords(l);
                let mut g = IVec3::ZERO;
                for (d, w) in block() {
                    if lat.occupied(c + d) {
                        g += d * w;
                    }
                }
                g
            })
            .collect();
        for (&l, g) in todo.iter().zip(sums) {
            self.grad.set(lat.coords(l), g);
        }
    }

    /// Brings the gradients up to date with `lat`.
    pub fn update(&mut self, lat: &Lattice) {
        match self.watch.changes(lat) {
            None => self.grad = BrickMap::new(lat.dims, IVec3::new(UNSET, 0, 0)),
            Some(changes) => {
                for (l, now) in changes {
                    self.spread(lat.coords(l), if now { 1 } else { -1 });
                }
            }
        }
    }

    /// Adds `sign` times cell `b`'s contribution to the gradients of the cells around it.
    fn spread(&mut self, b: IVec3, sign: i32) {
        for (d, w) in block() {
            if let Some(g) = self.grad.get_mut(b - d) {
                if g.x != UNSET {
                    *g += d * (sign * w);
                }
            }
        }
    }

    /// [`staircase_factor`] at `c` (a cell of the lattice last passed to `update`).
    pub fn factor(&self, c: IVec3) -> f64 {
        let g = self.grad.get(c);
        debug_assert!(g.x != UNSET, "StaircaseNormals::prepare the cell first");
        factor_of(g)
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.grad.bytes()
    }
}

/// Re-classifies the ice particles next to the cells `removed` (their particles are leaving,
/// `gone` is true for them), writing their (open, air) faces into `open` and `air`.
pub fn reclassify_around(
    lat: &Lattice,
    removed: &[IVec3],
    planes: &[Plane],
    gone: impl Fn(u32) -> bool,
    open: &mut [u32],
    air: &mut [u32],
) {
    for &c in removed {
        for d in FACES {
            if let Some(q) = lat.at(c + d).filter(|&q| !gone(q)) {
                (open[q as usize], air[q as usize]) = classify(lat, c + d, planes, &gone);
            }
        }
    }
}
