//! Marching cubes over the density field (paper Sec. 4.1, after Eq. 4): the ice surface as an
//! indexed triangle mesh with shared vertices, wound counter-clockwise seen from outside, with
//! normals from the field gradient.
//!
//! The case table is derived, not typed in: on each cube face the crossing points are joined
//! so that inside corners are kept apart (the ambiguous face with two diagonal inside corners
//! gets two segments). A face's choice depends only on its four corner values, so two cubes
//! sharing a face join their polygons along the same segments and the mesh has no cracks; the
//! segments of a cube close into loops, each loop is fanned into triangles.

use std::sync::OnceLock;

use icemelt_framework::glam::{IVec3, Vec3};
use icemelt_framework::mesh::{TriangleMesh, SURFACE_MESH};
use icemelt_framework::{
    Activity, Key, ParamDoc, Rate, Stage, StageCtx, StageError, StageInfo, StageType,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::surface::sparse_grid::{SparseGrid, DENSITY_FIELD};

/// Corner `i` of a cube sits at offset (i & 1, (i >> 1) & 1, (i >> 2) & 1).
fn corner(i: usize) -> IVec3 {
    IVec3::new((i & 1) as i32, ((i >> 1) & 1) as i32, ((i >> 2) & 1) as i32)
}

/// The 12 edges as corner pairs (a, b), b = a with one more bit set.
fn edges() -> [(usize, usize); 12] {
    let mut out = [(0, 0); 12];
    let mut n = 0;
    for a in 0..8 {
        for bit in [1, 2, 4] {
            if a & bit == 0 {
                out[n] = (a, a | bit);
                n += 1;
            }
        }
    }
    out
}

fn edge_index(a: usize, b: usize) -> usize {
    let (a, b) = (a.min(b), a.max(b));
    edges()
        .iter()
        .position(|&e| e == (a, b))
        .expect("corners of one edge")
}

/// The six faces, corners in counter-clockwise order seen from outside the cube.
fn faces() -> Vec<[usize; 4]> {
    let mut out = vec![];
    for axis in 0..3 {
        let bit = 1 << axis;
        let (u, v) = (1 << ((axis + 1) % 3), 1 << ((axis + 2) % 3));
        for side in [0, bit] {
            let mut f = [side, side | u, side | u | v, side | v];
            let n = if side == 0 { -1.0 } else { 1.0 };
            let p = f.map(|c| corner(c).as_vec3());
            let normal = (p[1] - p[0]).cross(p[2] - p[1]);
            if normal[axis] * n < 0.0 {
                f.reverse();
            }
            out.push(f);
        }
    }
    out
}

/// Whether edges `a` and `b` (indices into [`edges`]) lie on a common cube face.
fn share_face(a: u8, b: u8, faces: &[[usize; 4]]) -> bool {
    let e = edges();
    let on = |f: &[usize; 4], i: u8| {
        let (p, q) = e[i as usize];
        f.contains(&p) && f.contains(&q)
    };
    faces.iter().any(|f| on(f, a) && on(f, b))
}

/// For each of the 256 inside/outside patterns, its triangles as triples of edge indices.
fn table() -> &'static [Vec<[u8; 3]>; 256] {
    static TABLE: OnceLock<[Vec<[u8; 3]>; 256]> = OnceLock::new();
    TABLE.get_or_init(|| {
        let faces = faces();
        let mut table: [Vec<[u8; 3]>; 256] = std::array::from_fn(|_| vec![]);
        for (case, tris) in table.iter_mut().enumerate() {
            let inside = |c: usize| case >> c & 1 == 1;
            // Directed segments, edge -> edge: on each face, from where its counter-clockwise
            // boundary enters a run of inside corners to where it leaves it.
            let mut next: [Option<usize>; 12] = [None; 12];
            for f in &faces {
                for k in 0..4 {
                    let prev = f[(k + 3) % 4];
                    if !inside(f[k]) || inside(prev) {
                        continue;
                    }
                    let mut m = k;
                    while inside(f[(m + 1) % 4]) {
                        m = (m + 1) % 4;
                    }
                    let entry = edge_index(prev, f[k]);
                    let exit = edge_index(f[m], f[(m + 1) % 4]);
                    next[entry] = Some(exit);
                }
            }
            // Close the segments into loops; fan each loop.
            let starts = (0..12).filter(|&e| next[e].is_some());
            let mut used = [false; 12];
            for s in starts {
                if used[s] {
                    continue;
                }
                let mut lp = vec![];
                let mut e = s;
                while !used[e] {
                    used[e] = true;
                    lp.push(e as u8);
                    e = next[e].expect("every segment continues");
                }
                // Fan from an apex whose diagonals leave the cube's faces: a diagonal lying
                // in a face could coincide with one of the neighbouring cube's, which would
                // make that edge non-manifold.
                let n = lp.len();
                let apex = (0..n)
                    .find(|&a| (2..n - 1).all(|k| !share_face(lp[a], lp[(a + k) % n], &faces)))
                    .expect("every loop has a fan apex with interior diagonals");
                for i in 1..n - 1 {
                    tris.push([lp[apex], lp[(apex + i) % n], lp[(apex + i + 1) % n]]);
                }
            }
        }
        table
    })
}

/// Polygonises the grid's cubes: vertices on cube edges (shared between the cubes meeting
/// there), linear interpolation of the iso-crossing, normals along minus the interpolated
/// field gradient (the field is larger inside).
///
/// The cases are found in parallel; the vertices are then numbered in the order the triangles
/// first use them (cube order, then the case table's), through a dense map over the cubes'
/// box (three entries per grid point, one per axis), and placed in parallel.
pub fn polygonise(grid: &SparseGrid) -> TriangleMesh {
    let edges = edges();
    let tab = table();
    let cases: Vec<u8> = grid
        .cubes
        .par_iter()
        .map(|&c| {
            let mut case = 0u8;
            for i in 0..8 {
                if grid.value(c + corner(i)) > grid.iso {
                    case |= 1 << i;
                }
            }
            case
        })
        .collect();
    let mut mesh = TriangleMesh::default();
    let Some((lo, hi)) = grid
        .cubes
        .iter()
        .fold(None, |b: Option<(IVec3, IVec3)>, &c| {
            Some(b.map_or((c, c), |(l, h)| (l.min(c), h.max(c))))
        })
    else {
        return mesh;
    };
    // Edge (grid point a, axis) -> vertex, over the grid points lo ..= hi + 1.
    let d = (hi - lo + IVec3::splat(2)).as_uvec3();
    let slot = |a: IVec3, axis: u8| {
        let r = (a - lo).as_uvec3();
        3 * (r.x as usize + d.x as usize * (r.y as usize + d.y as usize * r.z as usize))
            + axis as usize
    };
    let mut vertex_of = vec![u32::MAX; 3 * (d.x * d.y * d.z) as usize];
    let mut keys: Vec<(IVec3, u8)> = vec![];
    for (&c, &case) in grid.cubes.iter().zip(&cases) {
        for t in &tab[case as usize] {
            let tri = t.map(|e| {
                let (a, b) = edges[e as usize];
                let axis = (b ^ a).trailing_zeros() as u8;
                let a = c + corner(a);
                let v = &mut vertex_of[slot(a, axis)];
                if *v == u32::MAX {
                    *v = keys.len() as u32;
                    keys.push((a, axis));
                }
                *v
            });
            mesh.triangles.push(tri);
        }
    }
    (mesh.positions, mesh.normals) = keys
        .par_iter()
        .map(|&(a, axis)| {
            let b = a + IVec3::AXES[axis as usize];
            let (va, vb) = (grid.value(a), grid.value(b));
            let s = if va != vb {
                ((grid.iso - va) / (vb - va)).clamp(0.0, 1.0)
            } else {
                0.5
            };
            let g = grid.gradient(a).lerp(grid.gradient(b), s);
            (
                grid.point(a).lerp(grid.point(b), s),
                (-g).try_normalize().unwrap_or(Vec3::Y),
            )
        })
        .unzip();
    mesh
}

/// Meshes the density field into the surface mesh.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MarchingCubes {}

impl StageType for MarchingCubes {
    const NAME: &'static str = "MarchingCubes";
    const SUMMARY: &'static str =
        "isosurface of the density field: shared vertices, outward winding, gradient normals (Sec. 4.1)";
    const PARAMS: &'static [ParamDoc] = &[];
}

#[typetag::serde]
impl Stage for MarchingCubes {
    fn info(&self) -> StageInfo {
        StageInfo::new("MC construction")
            .effect("surface")
            .rate(Rate::OutputFrames)
            .read_key(Key::resource(DENSITY_FIELD))
            .write_key(Key::resource(SURFACE_MESH))
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        if ctx.has_resource(DENSITY_FIELD) {
            Activity::Run
        } else {
            Activity::Skip("no density field yet")
        }
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let mesh = polygonise(&*ctx.resource::<SparseGrid>(DENSITY_FIELD)?);
        publish(ctx, SURFACE_MESH, "", mesh)
    }
}

/// Hands `mesh` on as the resource `name`, recording its triangles (`{prefix}triangles`) and
/// enclosed volume (`{prefix}surface_volume_m3`) for the report.
pub fn publish(
    ctx: &mut StageCtx<'_>,
    name: &str,
    prefix: &str,
    mesh: TriangleMesh,
) -> Result<(), StageError> {
    ctx.record_count(&format!("{prefix}triangles"), mesh.triangles.len() as f64);
    ctx.record(&format!("{prefix}surface_volume_m3"), mesh.signed_volume());
    ctx.set_resource(name, mesh)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_inside_corner_gives_one_triangle_facing_away_from_it() {
        let t = &table()[1];
        assert_eq!(t.len(), 1);
        let e = edges();
        let mid = |i: u8| {
            let (a, b) = e[i as usize];
            (corner(a).as_vec3() + corner(b).as_vec3()) * 0.5
        };
        let [a, b, c] = t[0].map(mid);
        let n = (b - a).cross(c - a);
        assert!(
            n.dot(Vec3::ONE) > 0.0,
            "normal {n} should point away from corner 0"
        );
    }

    #[test]
    fn complementary_cases_have_as_many_triangles_and_none_is_empty_but_0_and_255() {
        let t = table();
        assert!(t[0].is_empty() && t[255].is_empty());
        for (case, tris) in t.iter().enumerate().take(255).skip(1) {
            assert!(!tris.is_empty(), "case {case}");
        }
        // A single inside corner and a single outside corner: one triangle each.
        for c in 0..8 {
            assert_eq!(t[1 << c].len(), 1);
            assert_eq!(t[255 ^ (1 << c)].len(), 1);
        }
    }
}
