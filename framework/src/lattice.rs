//! The voxel lattice: lattice index (i, j, k) <-> particle index, with O(1) neighbour queries.

use glam::{IVec3, Vec3};
use serde::{Deserialize, Serialize};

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

/// A regular grid of cubic cells, each holding at most one particle.
///
/// Cell (i, j, k) covers `origin + spacing * [i, i+1) x [j, j+1) x [k, k+1)`; +y is up.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Lattice {
    /// Number of cells along x, y, z.
    pub dims: [u32; 3],
    /// Position of the minimum corner of cell (0, 0, 0), m.
    pub origin: Vec3,
    /// Cell edge length, m.
    pub spacing: f32,
    /// Particle index per cell (linear index), or [`NONE`].
    cells: Vec<u32>,
    /// Cells that hold a particle.
    occupied: usize,
}

impl Lattice {
    /// An empty lattice.
    pub fn new(dims: [u32; 3], origin: Vec3, spacing: f32) -> Self {
        let n = dims.iter().map(|&d| d as usize).product();
        Lattice {
            dims,
            origin,
            spacing,
            cells: vec![NONE; n],
            occupied: 0,
        }
    }

    /// Number of cells.
    pub fn cell_count(&self) -> usize {
        self.cells.len()
    }

    /// Volume of one cell, m^3.
    pub fn cell_volume(&self) -> f32 {
        self.spacing * self.spacing * self.spacing
    }

    /// Linear index of (i, j, k), or `None` outside the lattice.
    #[inline]
    pub fn linear(&self, c: IVec3) -> Option<u32> {
        let [nx, ny, nz] = self.dims;
        if c.x < 0 || c.y < 0 || c.z < 0 || c.x as u32 >= nx || c.y as u32 >= ny || c.z as u32 >= nz
        {
            return None;
        }
        Some((c.x as u32) + nx * ((c.y as u32) + ny * (c.z as u32)))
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

    /// Particle at (i, j, k), if any.
    #[inline]
    pub fn at(&self, c: IVec3) -> Option<u32> {
        self.linear(c)
            .map(|l| self.cells[l as usize])
            .filter(|&p| p != NONE)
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

    /// Particle index stored in a linear cell (or [`NONE`]).
    #[inline]
    pub fn get_linear(&self, linear: u32) -> u32 {
        self.cells[linear as usize]
    }

    pub(crate) fn set_linear(&mut self, linear: u32, particle: u32) {
        let cell = &mut self.cells[linear as usize];
        match (*cell == NONE, particle == NONE) {
            (true, false) => self.occupied += 1,
            (false, true) => self.occupied -= 1,
            _ => {}
        }
        *cell = particle;
    }

    /// The whole map: particle index per linear cell, or [`NONE`] (what the device mirror of
    /// the lattice holds).
    pub fn map(&self) -> &[u32] {
        &self.cells
    }

    /// Number of occupied cells.
    pub fn occupied_count(&self) -> usize {
        self.occupied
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
