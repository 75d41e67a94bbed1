//! Interior / external classification of ice particles (Sec. 3): a particle is interior when
//! ice touches all six faces of its voxel. Open faces resting on a floor, table or ceiling
//! touch that plane, not air.

use icemelt_framework::glam::{IVec3, Vec3};
use icemelt_framework::lattice::FACES;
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
/// occupancy of the 26 neighbours; with no estimate (an isolated voxel) the factor is 1.
pub fn staircase_factor(lat: &Lattice, c: IVec3) -> f64 {
    let mut g = Vec3::ZERO;
    for dz in -1..=1 {
        for dy in -1..=1 {
            for dx in -1..=1 {
                let d = IVec3::new(dx, dy, dz);
                if d != IVec3::ZERO && lat.occupied(c + d) {
                    g += d.as_vec3() / d.as_vec3().length();
                }
            }
        }
    }
    let len = g.length();
    if len < 1e-3 {
        return 1.0;
    }
    let n = g / len;
    1.0 / (n.x.abs() + n.y.abs() + n.z.abs()) as f64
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
