//! Triangle meshes passed between stages (a surface from marching cubes, ...).

use glam::{DVec3, Vec3};
use rayon::prelude::*;

/// Name of the resource holding the current ice surface, read by the surface exporters.
pub const SURFACE_MESH: &str = "surface_mesh";

/// An indexed triangle mesh with per-vertex normals; counter-clockwise seen from outside.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriangleMesh {
    /// Vertex positions, m.
    pub positions: Vec<Vec3>,
    /// Unit normals per vertex (may be empty).
    pub normals: Vec<Vec3>,
    /// Vertex indices of each triangle.
    pub triangles: Vec<[u32; 3]>,
}

impl TriangleMesh {
    /// Total triangle area, m^2.
    pub fn area(&self) -> f64 {
        self.sum_over_triangles(|[a, b, c]| 0.5 * (b - a).cross(c - a).length())
    }

    /// Enclosed volume by the divergence theorem, m^3 (positive for outward winding).
    pub fn signed_volume(&self) -> f64 {
        self.sum_over_triangles(|[a, b, c]| a.dot(b.cross(c)) / 6.0)
    }

    /// The sum of `f` over the triangles (corners in f64), in parallel: fixed runs of
    /// triangles are summed in order and the runs' sums added in order, so the result does
    /// not depend on the thread count.
    fn sum_over_triangles(&self, f: impl Fn([DVec3; 3]) -> f64 + Sync) -> f64 {
        const RUN: usize = 4096;
        let runs: Vec<f64> = self
            .triangles
            .par_chunks(RUN)
            .map(|run| {
                run.iter()
                    .map(|t| f(t.map(|i| self.positions[i as usize].as_dvec3())))
                    .sum()
            })
            .collect();
        runs.into_iter().sum()
    }
}
