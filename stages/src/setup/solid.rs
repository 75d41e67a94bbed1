//! Inside/outside classification of voxel centres for the scene's object shapes: analytic for
//! the procedural shapes, ray parity with a majority vote for triangle meshes [NT03].

use std::path::Path;

use icemelt_framework::glam::{DVec3, Vec3};
use icemelt_framework::scene::{Fit, Shape};

/// A triangle soup in scene coordinates (m).
#[derive(Clone, Debug, Default)]
pub struct TriMesh {
    /// Vertices.
    pub vertices: Vec<Vec3>,
    /// Vertex indices.
    pub triangles: Vec<[u32; 3]>,
}

impl TriMesh {
    /// Axis-aligned bounds (min, max).
    pub fn bounds(&self) -> (Vec3, Vec3) {
        let mut lo = Vec3::splat(f32::INFINITY);
        let mut hi = Vec3::splat(f32::NEG_INFINITY);
        for t in &self.triangles {
            for &i in t {
                lo = lo.min(self.vertices[i as usize]);
                hi = hi.max(self.vertices[i as usize]);
            }
        }
        (lo, hi)
    }

    /// Enclosed signed volume, m^3.
    pub fn signed_volume(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| self.vertices[i as usize].as_dvec3());
                a.dot(b.cross(c)) / 6.0
            })
            .sum()
    }
}

/// Loads an OBJ file (any polygon faces, triangulated). Errors name the file and the problem.
pub fn load_obj(path: &Path) -> Result<TriMesh, String> {
    let opts = tobj::LoadOptions {
        triangulate: true,
        single_index: false,
        ..Default::default()
    };
    let (models, _) = tobj::load_obj(path, &opts)
        .map_err(|e| format!("{}: not a readable OBJ mesh: {e}", path.display()))?;
    let mut mesh = TriMesh::default();
    for m in models {
        let base = mesh.vertices.len() as u32;
        let p = &m.mesh.positions;
        if p.len() % 3 != 0 {
            return Err(format!("{}: malformed vertex list", path.display()));
        }
        mesh.vertices
            .extend(p.chunks_exact(3).map(|c| Vec3::new(c[0], c[1], c[2])));
        let nv = (p.len() / 3) as u32;
        for t in m.mesh.indices.chunks_exact(3) {
            if t.iter().any(|&i| i >= nv) {
                return Err(format!(
                    "{}: a face refers to a vertex that does not exist",
                    path.display()
                ));
            }
            mesh.triangles.push([base + t[0], base + t[1], base + t[2]]);
        }
    }
    if mesh.triangles.is_empty() {
        return Err(format!(
            "{}: holds no triangles (an OBJ mesh needs `v` and `f` lines)",
            path.display()
        ));
    }
    if mesh.vertices.iter().any(|v| !v.is_finite()) {
        return Err(format!(
            "{}: has a vertex that is not a finite number",
            path.display()
        ));
    }
    Ok(mesh)
}

/// Scales a mesh by `fit` and moves its bounding-box centre to `center`.
pub fn place(mut mesh: TriMesh, fit: &Fit, center: Vec3, path: &str) -> Result<TriMesh, String> {
    let (lo, hi) = mesh.bounds();
    let ext = hi - lo;
    let s = match fit {
        Fit::Scale(s) => *s,
        Fit::Height(h) => h / ext.y,
        Fit::Longest(l) => l / ext.max_element(),
    };
    if !s.is_finite() || s <= 0.0 || ext.max_element() <= 0.0 {
        return Err(format!(
            "{path}: the mesh is flat or degenerate (extent {ext}); it encloses no volume"
        ));
    }
    let mid = 0.5 * (lo + hi);
    for v in &mut mesh.vertices {
        *v = (*v - mid) * s + center;
    }
    Ok(mesh)
}

/// Whether point `p` (relative to the shape's centre) is inside a procedural shape.
pub fn inside_shape(shape: &Shape, p: Vec3) -> bool {
    match shape {
        Shape::Box { size } => (p.abs() * 2.0).cmple(*size).all(),
        Shape::Sphere { radius } => p.length_squared() <= radius * radius,
        Shape::Cylinder { radius, height } => {
            p.x * p.x + p.z * p.z <= radius * radius && p.y.abs() * 2.0 <= *height
        }
        Shape::Icicle { radius, length } => {
            let from_tip = p.y + 0.5 * length;
            if from_tip < 0.0 || from_tip > *length {
                return false;
            }
            let r = radius * from_tip / length;
            p.x * p.x + p.z * p.z <= r * r
        }
        Shape::Mesh { .. } => unreachable!("meshes use MeshVoter"),
    }
}

/// Grid of voxel centres: `origin + (i + 0.5) * h` for i in 0..n per axis.
#[derive(Clone, Copy, Debug)]
pub struct Grid {
    /// Minimum corner, m.
    pub origin: DVec3,
    /// Cell size, m.
    pub h: f64,
    /// Cells per axis.
    pub n: [usize; 3],
}

/// Classifies the centres of `grid` against a mesh by ray parity along x, y and z [NT03].
///
/// Each axis-aligned line of centres collects its crossings with the mesh. On a line with an
/// even count, parity counted from either end agrees and votes; on a line with an odd count
/// (it passed through a hole), a centre votes only where parity from both ends agrees. A
/// centre is inside when more axes vote inside than outside, so a few holes (the bunny has five
/// in its base) or small self-intersections do not flip it.
pub fn mesh_inside(mesh: &TriMesh, grid: Grid) -> Vec<bool> {
    let [nx, ny, nz] = grid.n;
    let mut votes = vec![0i8; nx * ny * nz];
    for axis in 0..3 {
        let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
        let (nu, nv, na) = (grid.n[u], grid.n[v], grid.n[axis]);
        let mut hits: Vec<Vec<f64>> = vec![Vec::new(); nu * nv];
        // A tiny shift of the sample lines keeps them off vertices and edges.
        let shift = [1.234_567e-5 * grid.h, 2.345_678e-5 * grid.h];
        for t in &mesh.triangles {
            let [a, b, c] = t.map(|i| mesh.vertices[i as usize].as_dvec3() - grid.origin);
            let lo_u = a[u].min(b[u]).min(c[u]);
            let hi_u = a[u].max(b[u]).max(c[u]);
            let lo_v = a[v].min(b[v]).min(c[v]);
            let hi_v = a[v].max(b[v]).max(c[v]);
            let iu0 = ((lo_u - shift[0]) / grid.h - 0.5).ceil().max(0.0) as usize;
            let iu1 = (((hi_u - shift[0]) / grid.h - 0.5).floor()).min(nu as f64 - 1.0);
            let iv0 = ((lo_v - shift[1]) / grid.h - 0.5).ceil().max(0.0) as usize;
            let iv1 = (((hi_v - shift[1]) / grid.h - 0.5).floor()).min(nv as f64 - 1.0);
            if iu1 < 0.0 || iv1 < 0.0 {
                continue;
            }
            let n = (b - a).cross(c - a);
            if n[axis].abs() < 1e-300 {
                continue; // parallel to the lines
            }
            for iu in iu0..=iu1 as usize {
                let qu = (iu as f64 + 0.5) * grid.h + shift[0];
                for iv in iv0..=iv1 as usize {
                    let qv = (iv as f64 + 0.5) * grid.h + shift[1];
                    let e = |p: DVec3, q: DVec3| {
                        (q[u] - p[u]) * (qv - p[v]) - (q[v] - p[v]) * (qu - p[u])
                    };
                    let (w0, w1, w2) = (e(a, b), e(b, c), e(c, a));
                    let inside =
                        (w0 > 0.0 && w1 > 0.0 && w2 > 0.0) || (w0 < 0.0 && w1 < 0.0 && w2 < 0.0);
                    if inside {
                        // Plane: n . (x - a) = 0, solved for the axis coordinate.
                        let t_axis = a[axis] - (n[u] * (qu - a[u]) + n[v] * (qv - a[v])) / n[axis];
                        hits[iu + nu * iv].push(t_axis);
                    }
                }
            }
        }
        for iv in 0..nv {
            for iu in 0..nu {
                let line = &mut hits[iu + nu * iv];
                if line.is_empty() {
                    // No crossing: every centre on the line votes outside.
                    for ia in 0..na {
                        votes[cell_index(axis, u, v, ia, iu, iv, grid.n)] -= 1;
                    }
                    continue;
                }
                line.sort_by(f64::total_cmp);
                let total = line.len();
                let mut k = 0; // crossings below the current centre
                for ia in 0..na {
                    let c = (ia as f64 + 0.5) * grid.h;
                    while k < total && line[k] < c {
                        k += 1;
                    }
                    let from_start = k % 2 == 1;
                    let from_end = (total - k) % 2 == 1;
                    if from_start == from_end {
                        votes[cell_index(axis, u, v, ia, iu, iv, grid.n)] +=
                            if from_start { 1 } else { -1 };
                    }
                }
            }
        }
    }
    votes.into_iter().map(|v| v > 0).collect()
}

fn cell_index(
    axis: usize,
    u: usize,
    v: usize,
    ia: usize,
    iu: usize,
    iv: usize,
    n: [usize; 3],
) -> usize {
    let mut c = [0usize; 3];
    c[axis] = ia;
    c[u] = iu;
    c[v] = iv;
    c[0] + n[0] * (c[1] + n[1] * c[2])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube_mesh(lo: f32, hi: f32) -> TriMesh {
        let v = |x: f32, y: f32, z: f32| {
            Vec3::new(
                if x > 0.0 { hi } else { lo },
                if y > 0.0 { hi } else { lo },
                if z > 0.0 { hi } else { lo },
            )
        };
        let vertices = vec![
            v(0., 0., 0.),
            v(1., 0., 0.),
            v(1., 1., 0.),
            v(0., 1., 0.),
            v(0., 0., 1.),
            v(1., 0., 1.),
            v(1., 1., 1.),
            v(0., 1., 1.),
        ];
        let triangles = vec![
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [2, 3, 7],
            [2, 7, 6],
            [1, 2, 6],
            [1, 6, 5],
            [0, 4, 7],
            [0, 7, 3],
        ];
        TriMesh {
            vertices,
            triangles,
        }
    }

    #[test]
    fn closed_cube_mesh_matches_analytic_box() {
        let m = cube_mesh(0.21, 0.79);
        assert!((m.signed_volume() - 0.58f64.powi(3)).abs() < 1e-6);
        let grid = Grid {
            origin: DVec3::ZERO,
            h: 0.1,
            n: [10, 10, 10],
        };
        let inside = mesh_inside(&m, grid);
        // Centres 0.25 .. 0.75 are inside: 6 per axis.
        assert_eq!(inside.iter().filter(|&&b| b).count(), 216);
    }

    #[test]
    fn a_hole_does_not_flip_the_vote() {
        let mut m = cube_mesh(0.21, 0.79);
        m.triangles.remove(0); // open one half of the bottom face
        let grid = Grid {
            origin: DVec3::ZERO,
            h: 0.1,
            n: [10, 10, 10],
        };
        let inside = mesh_inside(&m, grid);
        assert_eq!(inside.iter().filter(|&&b| b).count(), 216);
    }
}
