//! VTK exporters (vtkio, XML PolyData `.vtp`): particles with every field as point data, and
//! triangle meshes; each with a ParaView collection (`.pvd`) so a run opens as one time series.
//! Every file is written atomically. Binary PLY for the DCC tools is in [`ply`].

pub mod ply;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use vtkio::model::{
    Attribute, Attributes, ByteOrder, DataArray, DataSet, ElementType, IOBuffer, PolyDataPiece,
    Version, VertexNumbers, Vtk,
};

use crate::atomic::write_atomic;
use crate::context::{Paths, StageCtx};
use crate::error::StageError;
use crate::field::ColumnData;
use crate::mesh::{TriangleMesh, SURFACE_MESH};
use crate::registry::{Origin, Registry, RegistryError};
use crate::report::OUTPUT_GROUP;
use crate::stage::{Activity, Key, ParamDoc, Stage, StageInfo, StageType};

impl Registry {
    /// A registry holding the framework's own stages (these exporters).
    pub fn with_framework_stages() -> Self {
        let mut r = Registry::new();
        register(&mut r).expect("framework stage names are unique");
        r
    }
}

/// Registers the framework's stages.
pub fn register(r: &mut Registry) -> Result<(), RegistryError> {
    r.register::<VtkParticles>(Origin::Framework)?;
    r.register::<VtkSurface>(Origin::Framework)?;
    r.register::<ObjSurface>(Origin::Framework)?;
    r.register::<SurfaceStats>(Origin::Framework)?;
    r.register::<ply::PlyParticles>(Origin::Framework)?;
    r.register::<ply::PlySurface>(Origin::Framework)?;
    Ok(())
}

/// A ParaView collection file listing one dataset per frame.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Collection {
    entries: Vec<(f64, String)>,
}

impl Collection {
    /// Adds a dataset (path relative to the `.pvd`) at a time, s, and rewrites the file.
    pub fn add(
        &mut self,
        paths: &Paths,
        pvd: &Path,
        time: f64,
        file: String,
    ) -> Result<(), StageError> {
        self.entries.push((time, file));
        let mut s = String::from(
            "<?xml version=\"1.0\"?>\n<VTKFile type=\"Collection\" version=\"0.1\" byte_order=\"LittleEndian\">\n  <Collection>\n",
        );
        for (t, f) in &self.entries {
            s.push_str(&format!(
                "    <DataSet timestep=\"{t}\" group=\"\" part=\"0\" file=\"{f}\"/>\n"
            ));
        }
        s.push_str("  </Collection>\n</VTKFile>\n");
        paths.write_output(pvd, s.as_bytes())
    }
}

/// The points of a PolyData file (`.vtp`, as [`VtkParticles`] writes them) and its
/// one-component point arrays, by name, as f64.
#[derive(Clone, Debug, Default)]
pub struct VtpPoints {
    /// Point positions.
    pub positions: Vec<glam::Vec3>,
    /// Scalar point arrays by name (vectors are left out).
    pub scalars: std::collections::BTreeMap<String, Vec<f64>>,
}

/// Reads a `.vtp` file's first piece: its points and scalar point arrays. The message of an
/// error names the file and what is wrong.
pub fn read_vtp(path: &Path) -> Result<VtpPoints, String> {
    let what = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let vtk = Vtk::import(path).map_err(|e| what(&e))?;
    let DataSet::PolyData { pieces, .. } = vtk.data else {
        return Err(what(&"not a PolyData file (.vtp)"));
    };
    let piece = pieces
        .into_iter()
        .next()
        .ok_or_else(|| what(&"no piece"))?
        .into_loaded_piece_data(Some(path))
        .map_err(|e| what(&e))?;
    let xyz: Vec<f64> = piece
        .points
        .cast_into::<f64>()
        .ok_or_else(|| what(&"the points are not numbers"))?;
    let positions = xyz
        .chunks_exact(3)
        .map(|p| glam::Vec3::new(p[0] as f32, p[1] as f32, p[2] as f32))
        .collect::<Vec<_>>();
    let mut scalars = std::collections::BTreeMap::new();
    for a in piece.data.point {
        // One value per point: a scalar (however the file tags its element type).
        if let Attribute::DataArray(DataArray { name, data, .. }) = a {
            if let Some(v) = data.cast_into::<f64>() {
                if v.len() == positions.len() {
                    scalars.insert(name, v);
                }
            }
        }
    }
    Ok(VtpPoints { positions, scalars })
}

fn encode_vtp(path: &Path, piece: PolyDataPiece) -> Result<Vec<u8>, StageError> {
    let vtk = Vtk {
        version: Version::new_xml(1, 0),
        title: String::new(),
        byte_order: ByteOrder::LittleEndian,
        file_path: None,
        data: DataSet::inline(piece),
    };
    let mut buf = Vec::new();
    vtk.write_xml(&mut buf)
        .map_err(|e| StageError::Other(format!("{}: VTK encoding failed: {e}", path.display())))?;
    Ok(with_piece_counts(buf))
}

/// vtkio leaves out a piece's `NumberOf...` attributes when they are zero, and VTK's reader
/// refuses a piece without `NumberOfPoints` ("Piece 0 is missing its NumberOfPoints
/// attribute"): a fully melted surface or a frame without particles would be unreadable.
/// Adds each missing count as `"0"` to the `<Piece` tag.
fn with_piece_counts(xml: Vec<u8>) -> Vec<u8> {
    let Some(at) = xml
        .windows(7)
        .position(|w| w == b"<Piece ".as_slice() || w == b"<Piece>".as_slice())
    else {
        return xml;
    };
    let end = xml[at..]
        .iter()
        .position(|&b| b == b'>')
        .map_or(xml.len(), |e| at + e);
    let tag = String::from_utf8_lossy(&xml[at..end]).into_owned();
    let missing: String = [
        "NumberOfPoints",
        "NumberOfVerts",
        "NumberOfLines",
        "NumberOfStrips",
        "NumberOfPolys",
    ]
    .iter()
    .filter(|a| !tag.contains(&format!("{a}=")))
    .map(|a| format!(" {a}=\"0\""))
    .collect();
    let mut out = Vec::with_capacity(xml.len() + missing.len());
    out.extend_from_slice(&xml[..at + 6]);
    out.extend_from_slice(missing.as_bytes());
    out.extend_from_slice(&xml[at + 6..]);
    out
}

fn attribute(name: &str, data: &ColumnData) -> Attribute {
    match data {
        ColumnData::F32(v) => Attribute::DataArray(DataArray {
            name: name.into(),
            elem: ElementType::Scalars {
                num_comp: 1,
                lookup_table: None,
            },
            data: IOBuffer::F32(v.clone()),
        }),
        ColumnData::U32(v) => Attribute::DataArray(DataArray {
            name: name.into(),
            elem: ElementType::Scalars {
                num_comp: 1,
                lookup_table: None,
            },
            data: IOBuffer::U32(v.clone()),
        }),
        ColumnData::Vec3(v) => Attribute::DataArray(DataArray {
            name: name.into(),
            elem: ElementType::Vectors,
            data: IOBuffer::F32(v.iter().flat_map(|p| p.to_array()).collect()),
        }),
    }
}

fn frame_file(dir: &str, stem: &str, frame: u32) -> String {
    format!("{dir}/{stem}_{frame:05}.vtp")
}

/// Writes every particle with all its fields (and its stable id) as point data, one `.vtp` per
/// output frame under `particles/`, listed in `particles.pvd`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VtkParticles {
    /// Field used as the point coordinates (default `"position"`).
    pub position_field: String,
    #[serde(skip)]
    collection: Collection,
}

impl Default for VtkParticles {
    fn default() -> Self {
        VtkParticles {
            position_field: "position".into(),
            collection: Collection::default(),
        }
    }
}

impl StageType for VtkParticles {
    const NAME: &'static str = "VtkParticles";
    const SUMMARY: &'static str =
        "VTK PolyData of all particles with every field as point data, plus a .pvd time series";
    const PARAMS: &'static [ParamDoc] = &[ParamDoc::new(
        "position_field",
        "-",
        "Vec3 field used as point coordinates",
    )];
}

#[typetag::serde]
impl Stage for VtkParticles {
    fn info(&self) -> StageInfo {
        StageInfo::new(OUTPUT_GROUP)
            .read_key(Key::AllFields)
            .read_key(Key::Particles)
            .output("particles_vtk")
    }

    fn save_state(&self) -> Result<Vec<u8>, StageError> {
        crate::checkpoint::encode(&self.collection)
    }

    fn load_state(&mut self, state: &[u8]) -> Result<(), StageError> {
        self.collection = crate::checkpoint::decode(state)?;
        Ok(())
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let store = ctx.store()?;
        let frame = ctx.time().frame;
        let mut attrs = vec![];
        let mut points = None;
        let mut bad_kind = false;
        store.for_each_column(|c| {
            if c.spec.name == self.position_field {
                match &c.data {
                    ColumnData::Vec3(v) => {
                        points = Some(v.iter().flat_map(|p| p.to_array()).collect::<Vec<f32>>())
                    }
                    _ => bad_kind = true,
                }
            }
            attrs.push(attribute(c.spec.name, &c.data));
        });
        if bad_kind {
            return Err(StageError::input(format!(
                "VtkParticles.position_field '{}' is not a Vec3 field",
                self.position_field
            )));
        }
        let points = points.ok_or_else(|| {
            StageError::input(format!(
                "VtkParticles.position_field '{}' is not a registered field",
                self.position_field
            ))
        })?;
        attrs.push(Attribute::DataArray(DataArray {
            name: "id".into(),
            elem: ElementType::Scalars {
                num_comp: 1,
                lookup_table: None,
            },
            data: IOBuffer::U64(store.ids().to_vec()),
        }));
        let n = store.len() as u64;
        let piece = PolyDataPiece {
            points: IOBuffer::F32(points),
            verts: Some(VertexNumbers::XML {
                connectivity: (0..n).collect(),
                offsets: (1..=n).collect(),
            }),
            lines: None,
            polys: None,
            strips: None,
            data: Attributes {
                point: attrs,
                cell: vec![],
            },
        };
        write_frame(
            ctx.paths(),
            "particles",
            frame,
            ctx.time().t,
            piece,
            &mut self.collection,
        )
    }
}

fn write_frame(
    paths: &Paths,
    stem: &str,
    frame: u32,
    t: f64,
    piece: PolyDataPiece,
    collection: &mut Collection,
) -> Result<(), StageError> {
    let out = &paths.out_dir;
    let dir: PathBuf = out.join(stem);
    paths.create_output_dir(&dir)?;
    let rel = frame_file(stem, stem, frame);
    let path = out.join(&rel);
    paths.write_output(&path, &encode_vtp(&path, piece)?)?;
    let pvd = out.join(format!("{stem}.pvd"));
    collection.add(paths, &pvd, t, rel)
}

/// Writes the surface mesh resource (with normals when present), one `.vtp` per output frame
/// under `surface/`, listed in `surface.pvd`.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VtkSurface {
    #[serde(skip)]
    collection: Collection,
}

impl StageType for VtkSurface {
    const NAME: &'static str = "VtkSurface";
    const SUMMARY: &'static str =
        "VTK PolyData of the surface mesh (triangles, normals), plus a .pvd time series";
    const PARAMS: &'static [ParamDoc] = &[];
}

/// Writes a triangle mesh as a `.vtp` file (atomically).
pub fn write_mesh_vtp(path: &Path, mesh: &TriangleMesh) -> Result<(), StageError> {
    let bytes = encode_vtp(path, mesh_piece(mesh))?;
    write_atomic(path, &bytes).map_err(|e| StageError::io(path, e))
}

/// Converts a mesh to a VTK piece.
pub fn mesh_piece(m: &TriangleMesh) -> PolyDataPiece {
    let n = m.triangles.len() as u64;
    let mut point = vec![];
    if m.normals.len() == m.positions.len() && !m.normals.is_empty() {
        point.push(Attribute::DataArray(DataArray {
            name: "normal".into(),
            elem: ElementType::Normals,
            data: IOBuffer::F32(m.normals.iter().flat_map(|p| p.to_array()).collect()),
        }));
    }
    PolyDataPiece {
        points: IOBuffer::F32(m.positions.iter().flat_map(|p| p.to_array()).collect()),
        verts: None,
        lines: None,
        polys: Some(VertexNumbers::XML {
            connectivity: m.triangles.iter().flat_map(|t| t.map(u64::from)).collect(),
            offsets: (1..=n).map(|i| 3 * i).collect(),
        }),
        strips: None,
        data: Attributes {
            point,
            cell: vec![],
        },
    }
}

#[typetag::serde]
impl Stage for VtkSurface {
    fn info(&self) -> StageInfo {
        StageInfo::new(OUTPUT_GROUP)
            .read_key(Key::resource(SURFACE_MESH))
            .output("surface_vtk")
    }

    fn save_state(&self) -> Result<Vec<u8>, StageError> {
        crate::checkpoint::encode(&self.collection)
    }

    fn load_state(&mut self, state: &[u8]) -> Result<(), StageError> {
        self.collection = crate::checkpoint::decode(state)?;
        Ok(())
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        surface_mesh_ready(ctx)
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let piece = mesh_piece(&*ctx.resource::<TriangleMesh>(SURFACE_MESH)?);
        let (frame, t) = (ctx.time().frame, ctx.time().t);
        write_frame(
            ctx.paths(),
            "surface",
            frame,
            t,
            piece,
            &mut self.collection,
        )
    }
}

/// Skips an exporter until a surface mesh exists (the first output frame runs before it).
pub fn surface_mesh_ready(ctx: &StageCtx<'_>) -> Activity {
    if ctx.has_resource(SURFACE_MESH) {
        Activity::Run
    } else {
        Activity::Skip("no surface mesh produced yet")
    }
}

/// `<run dir>/<dir>/<stem>_<frame:05>.<ext>`, creating the directory: where a per-frame
/// output file goes.
pub fn frame_path(
    ctx: &StageCtx<'_>,
    dir: &str,
    stem: &str,
    ext: &str,
) -> Result<PathBuf, StageError> {
    let d = ctx.paths().out_dir.join(dir);
    ctx.paths().create_output_dir(&d)?;
    Ok(d.join(format!("{stem}_{:05}.{ext}", ctx.time().frame)))
}

/// Writes the surface mesh resource as Wavefront OBJ (positions, normals, triangles), one file
/// per output frame under `surface_obj/`.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObjSurface {}

impl StageType for ObjSurface {
    const NAME: &'static str = "ObjSurface";
    const SUMMARY: &'static str =
        "Wavefront OBJ of the surface mesh (positions, normals, triangles)";
    const PARAMS: &'static [ParamDoc] = &[];
}

/// The OBJ text of a mesh (1-based indices; `f a//a ...` when normals are present).
pub fn mesh_obj(m: &TriangleMesh) -> String {
    use std::fmt::Write as _;
    let mut s = String::from("# icemelt surface mesh, m\n");
    for p in &m.positions {
        let _ = writeln!(s, "v {} {} {}", p.x, p.y, p.z);
    }
    let with_normals = m.normals.len() == m.positions.len() && !m.normals.is_empty();
    if with_normals {
        for n in &m.normals {
            let _ = writeln!(s, "vn {} {} {}", n.x, n.y, n.z);
        }
    }
    for t in &m.triangles {
        let [a, b, c] = t.map(|i| i + 1);
        if with_normals {
            let _ = writeln!(s, "f {a}//{a} {b}//{b} {c}//{c}");
        } else {
            let _ = writeln!(s, "f {a} {b} {c}");
        }
    }
    s
}

#[typetag::serde]
impl Stage for ObjSurface {
    fn info(&self) -> StageInfo {
        StageInfo::new(OUTPUT_GROUP)
            .read_key(Key::resource(SURFACE_MESH))
            .output("surface_obj")
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        surface_mesh_ready(ctx)
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let text = mesh_obj(&*ctx.resource::<TriangleMesh>(SURFACE_MESH)?);
        let path = frame_path(ctx, "surface_obj", "surface", "obj")?;
        ctx.paths().write_output(&path, text.as_bytes())
    }
}

/// The surface's area in the report (`surface_area_m2`) and no file: asks for the surface on
/// every output frame without writing it (what `icemelt bench` times).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SurfaceStats {}

impl StageType for SurfaceStats {
    const NAME: &'static str = "SurfaceStats";
    const SUMMARY: &'static str =
        "the surface's area in the report, no file (output \"surface_stats\")";
    const PARAMS: &'static [ParamDoc] = &[];
}

#[typetag::serde]
impl Stage for SurfaceStats {
    fn info(&self) -> StageInfo {
        StageInfo::new(OUTPUT_GROUP)
            .read_key(Key::resource(SURFACE_MESH))
            .output("surface_stats")
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        surface_mesh_ready(ctx)
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let area = ctx.resource::<TriangleMesh>(SURFACE_MESH)?.area();
        ctx.record("surface_area_m2", area);
        Ok(())
    }
}
