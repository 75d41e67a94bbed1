//! Where an object's true surface crosses between an exposed particle's centre and its open
//! neighbour's: the ghost-fluid distance of a Dirichlet or Robin boundary on a curved surface
//! (Gibou, Fedkiw, Cheng & Kang 2002, "A second-order-accurate symmetric discretization of the
//! Poisson equation on irregular domains"). A face open to the air conducts through
//! `theta dx` of ice rather than half a cell, `theta` the fraction of the centre-to-centre
//! segment inside the object; the sum over a voxel's axis faces then approximates the flux
//! through the smooth surface to second order, where the half cell (`theta = 1/2`) places
//! the surface on the staircase.

use icemelt_framework::glam::{IVec3, Vec3};
use icemelt_framework::lattice::{BrickMap, Lattice, FACES};
use icemelt_framework::scene::Shape;
use icemelt_framework::world::Object;
use rayon::prelude::*;

use crate::setup::solid::inside_shape;

/// The fraction theta is not known here: the face of the voxel (a mesh, ice that melted
/// inwards or settled, a face between two objects).
pub const FACE: f32 = 0.5;

/// The fraction below which the surface is taken to lie at the centre (the conductance is
/// bounded: `k dx / (theta dx)` stays finite).
const THETA_MIN: f32 = 1e-3;

/// Per lattice cell and face direction ([`FACES`] order): `theta`, or NaN until asked for.
/// Depends only on the objects' shapes as placed, so it is kept for the run (reset when the
/// lattice's geometry changes). Not part of any configuration: equal whatever it holds.
#[derive(Clone, Debug, Default)]
pub struct SurfaceDistances {
    key: Option<([u32; 3], Vec3, f32)>,
    theta: BrickMap<[f32; 6]>,
}

impl PartialEq for SurfaceDistances {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl SurfaceDistances {
    /// Forms theta for the open faces of the cells `asked` (cell, its object), in parallel.
    pub fn prepare(&mut self, lat: &Lattice, objects: &[Object], asked: &[(IVec3, usize)]) {
        let key = (lat.dims, lat.origin, lat.spacing);
        if self.key != Some(key) {
            self.key = Some(key);
            self.theta = BrickMap::new(lat.dims, [f32::NAN; 6]);
        }
        let todo: Vec<(IVec3, usize)> = asked
            .iter()
            .copied()
            .filter(|&(c, _)| self.theta.get(c)[0].is_nan())
            .collect();
        let formed: Vec<[f32; 6]> = todo
            .par_iter()
            .map(|&(c, o)| {
                let obj = &objects[o];
                let x = lat.centre(c) - obj.center;
                FACES.map(|d| fraction(&obj.shape, x, x + d.as_vec3() * lat.spacing))
            })
            .collect();
        for (&(c, _), t) in todo.iter().zip(formed) {
            self.theta.set(c, t);
        }
    }

    /// Theta of cell `c`'s face in direction `FACES[i]` (after [`SurfaceDistances::prepare`]).
    pub fn theta(&self, c: IVec3, i: usize) -> f32 {
        let t = self.theta.get(c)[i];
        if t.is_nan() {
            FACE
        } else {
            t
        }
    }
}

/// The fraction of the segment from `inside` to `outside` (relative to the shape's centre)
/// that lies inside the shape, by bisection; [`FACE`] where the shape is a mesh or the segment
/// does not cross its surface from inside to outside.
pub fn fraction(shape: &Shape, inside: Vec3, outside: Vec3) -> f32 {
    if matches!(shape, Shape::Mesh { .. })
        || !inside_shape(shape, inside)
        || inside_shape(shape, outside)
    {
        return FACE;
    }
    let (mut lo, mut hi) = (0.0f32, 1.0f32);
    for _ in 0..30 {
        let mid = 0.5 * (lo + hi);
        if inside_shape(shape, inside.lerp(outside, mid)) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    (0.5 * (lo + hi)).max(THETA_MIN)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fraction_finds_a_sphere_and_a_box_and_falls_back_to_the_face() {
        let sphere = Shape::Sphere { radius: 1.0 };
        // From 0.9 to 1.1 along x: the surface at 1.0, half way.
        let t = fraction(&sphere, Vec3::new(0.9, 0.0, 0.0), Vec3::new(1.1, 0.0, 0.0));
        assert!((t - 0.5).abs() < 1e-5, "{t}");
        // Off axis: x^2 + 0.6^2 = 1 at x = 0.8, from 0.75 to 0.85.
        let t = fraction(
            &sphere,
            Vec3::new(0.75, 0.6, 0.0),
            Vec3::new(0.85, 0.6, 0.0),
        );
        assert!((t - 0.5).abs() < 1e-4, "{t}");
        let cube = Shape::Box {
            size: Vec3::splat(2.0),
        };
        let t = fraction(&cube, Vec3::new(0.95, 0.0, 0.0), Vec3::new(1.05, 0.0, 0.0));
        assert!((t - 0.5).abs() < 1e-4, "{t}");
        let t = fraction(&cube, Vec3::new(0.97, 0.0, 0.0), Vec3::new(1.07, 0.0, 0.0));
        assert!((t - 0.3).abs() < 1e-4, "{t}");
        // Both ends inside (ice melted inwards), or the start outside (ice that settled).
        assert_eq!(fraction(&cube, Vec3::ZERO, Vec3::X * 0.5), FACE);
        assert_eq!(fraction(&cube, Vec3::X * 2.0, Vec3::X * 3.0), FACE);
    }
}
