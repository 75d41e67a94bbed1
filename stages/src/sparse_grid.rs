//! A scalar field sampled on the corners of a sparse set of grid cubes: what the density
//! field stage hands to marching cubes. Only cubes near the ice are stored (a narrow band), so
//! the cost follows the surface, not the domain.

use rustc_hash::FxHashMap;

use icemelt_framework::glam::{IVec3, Vec3};

/// Name of the resource holding the ice's density field (Eq. 4).
pub const DENSITY_FIELD: &str = "density_field";

/// Field values by grid point (a fast, deterministic hash: marching cubes looks up every
/// corner).
pub type Values = FxHashMap<IVec3, f32>;

/// Field values at grid points `origin + spacing * (i, j, k)`.
#[derive(Clone, Debug, Default)]
pub struct SparseGrid {
    /// Position of grid point (0, 0, 0), m.
    pub origin: Vec3,
    /// Grid spacing, m.
    pub spacing: f32,
    /// Iso-level of the surface (inside where the value is above it).
    pub iso: f32,
    /// The cubes to polygonise, by their lowest corner, sorted by (z, y, x).
    pub cubes: Vec<IVec3>,
    /// Values at the corners of those cubes.
    pub values: Values,
}

impl SparseGrid {
    /// Position of grid point `g`, m.
    pub fn point(&self, g: IVec3) -> Vec3 {
        self.origin + g.as_vec3() * self.spacing
    }

    /// The value at grid point `g` (0 where it was not sampled: no particle near).
    pub fn value(&self, g: IVec3) -> f32 {
        self.values.get(&g).copied().unwrap_or(0.0)
    }

    /// Gradient at grid point `g` by central differences (one-sided where a neighbour is
    /// missing), per m.
    pub fn gradient(&self, g: IVec3) -> Vec3 {
        let mut out = Vec3::ZERO;
        for axis in 0..3 {
            let e = IVec3::AXES[axis];
            let (lo, hi) = (self.values.get(&(g - e)), self.values.get(&(g + e)));
            let here = self.value(g);
            out[axis] = match (lo, hi) {
                (Some(a), Some(b)) => (b - a) / (2.0 * self.spacing),
                (None, Some(b)) => (b - here) / self.spacing,
                (Some(a), None) => (here - a) / self.spacing,
                (None, None) => 0.0,
            };
        }
        out
    }
}
