//! Voxelisation [NT03] (paper Sec. 3): one ice particle at the centre of every voxel inside an
//! object, on one lattice over the domain; V_init = voxel volume, m = rho_ice V.

use icemelt_framework::glam::{IVec3, Vec3};
use icemelt_framework::lattice::{Lattice, BRICK, BRICK_CELLS};
use icemelt_framework::scene::Shape;
use icemelt_framework::SetupPlan;
use icemelt_framework::{
    Checks, Key, ParamDoc, ParamError, Rate, SetupCtx, Stage, StageCtx, StageError, StageInfo,
    StageType, Value,
};
use serde::{Deserialize, Serialize};

use crate::setup::exposure::classify;
use crate::setup::solid::{inside_shape, load_obj, mesh_inside, place, Grid};
use crate::support::fields::*;

/// Size of the lattice cells.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum CellSize {
    /// Cell edge, m.
    Size(f32),
    /// Number of cells along the domain's longest side (the paper's "grid resolution").
    Cells(u32),
}

/// Builds the ice lattice and its particles from the scene's objects.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Voxelize {
    /// Lattice cell size (default `Cells(32)`).
    pub cell: CellSize,
}

impl Default for Voxelize {
    fn default() -> Self {
        Voxelize {
            cell: CellSize::Cells(32),
        }
    }
}

impl StageType for Voxelize {
    const NAME: &'static str = "Voxelize";
    const SUMMARY: &'static str =
        "mesh or shape -> one ice particle per inside voxel centre, ray parity with a majority vote [NT03] (Sec. 3)";
    const PARAMS: &'static [ParamDoc] = &[
        ParamDoc::new(
            "cell",
            "-",
            "Size(edge in m) or Cells(n along the domain's longest side)",
        ),
        ParamDoc::new("cell.Size", "m", "the cells' edge").above(0.0),
        ParamDoc::new(
            "cell.Cells",
            "cells",
            "cells along the domain's longest side",
        )
        .range(2.0, MAX_CELLS),
    ];
}

/// The capability Voxelize offers: the ice lattice. Stages that need the lattice require it,
/// so a scene without Voxelize is refused when it is planned (`icemelt check` too), not when
/// it runs.
pub const LATTICE: &str = "lattice";
/// What to do when no stage offers [`LATTICE`].
pub const LATTICE_HINT: &str =
    "add (type: \"Voxelize\") as the first stage: it lays down the ice lattice";

/// Largest lattice accepted (cells along one axis).
const MAX_CELLS: f64 = 1024.0;

impl Voxelize {
    fn spacing(&self, extent: Vec3) -> f32 {
        match self.cell {
            CellSize::Size(s) => s,
            CellSize::Cells(n) => extent.max_element() / n as f32,
        }
    }
}

#[typetag::serde]
impl Stage for Voxelize {
    fn info(&self) -> StageInfo {
        StageInfo::new("setup")
            .provides(LATTICE)
            .rate(Rate::Setup)
            .fields(&[
                &POSITION,
                &VELOCITY,
                &MASS,
                &TEMPERATURE,
                &TEMPERATURE_LO,
                &LATENT_HEAT,
                &ICE_VOLUME,
                &ICE_VOLUME_LO,
                &VIRTUAL_WATER,
                &VIRTUAL_WATER_LO,
                &PHASE,
                &OBJECT,
                &OPEN_FACES,
                &AIR_FACES,
            ])
            .write_key(Key::Particles)
            .writes(&[
                &POSITION,
                &MASS,
                &TEMPERATURE,
                &ICE_VOLUME,
                &PHASE,
                &OBJECT,
                &OPEN_FACES,
                &AIR_FACES,
            ])
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        match self.cell {
            CellSize::Size(s) => c.param(Self::PARAMS, "cell.Size", s as f64),
            CellSize::Cells(n) => c.param(Self::PARAMS, "cell.Cells", n as f64),
        };
        c.finish()
    }

    fn setup_plan(&self, scene: &icemelt_framework::world::World) -> Option<SetupPlan> {
        use icemelt_framework::scene::Fit;
        let extent = scene.domain.max - scene.domain.min;
        let h = self.spacing(extent);
        if !(h > 0.0 && h.is_finite()) {
            return None;
        }
        let dims = (extent / h).ceil().max(Vec3::ONE);
        let dims =
            [dims.x as f64, dims.y as f64, dims.z as f64].map(|d| d.min(u32::MAX as f64) as u64);
        let cells: u64 = dims.iter().product();
        // Each object's bounding box in cells (the whole lattice where the file's size is not
        // known before it is read), and in cells of the bricks that can meet it.
        let bricks = dims.map(|d| d.div_ceil(BRICK as u64));
        let boxed = |size: Vec3| -> (u64, u64) {
            let n = (size / h).ceil() + Vec3::ONE;
            let n = [n.x as f64, n.y as f64, n.z as f64];
            let cells = n
                .iter()
                .zip(dims)
                .map(|(&a, d)| (a as u64).min(d))
                .product();
            let brick_cells = n
                .iter()
                .zip(bricks)
                .map(|(&a, b)| ((a as u64).div_ceil(BRICK as u64) + 1).min(b) * BRICK as u64)
                .product();
            (cells, brick_cells)
        };
        let whole = (cells, bricks.iter().product::<u64>() * BRICK_CELLS as u64);
        let (particles, brick_cells) = scene
            .objects
            .iter()
            .map(|o| match &o.shape {
                Shape::Box { size } => boxed(*size),
                Shape::Sphere { radius } => boxed(Vec3::splat(2.0 * radius)),
                Shape::Cylinder { radius, height } => {
                    boxed(Vec3::new(2.0 * radius, *height, 2.0 * radius))
                }
                Shape::Icicle { radius, length } => {
                    boxed(Vec3::new(2.0 * radius, *length, 2.0 * radius))
                }
                Shape::Mesh {
                    fit: Fit::Longest(l),
                    ..
                } => boxed(Vec3::splat(*l)),
                Shape::Mesh { .. } => whole,
            })
            .fold((0u64, 0u64), |a, b| {
                (a.0.saturating_add(b.0), a.1.saturating_add(b.1))
            });
        Some(SetupPlan {
            lattice: dims,
            particles_max: particles.min(whole.0),
            brick_cells: brick_cells.min(whole.1),
            scratch_bytes: 0,
        })
    }

    fn init(&mut self, setup: &mut SetupCtx<'_>) -> Result<(), StageError> {
        let scene = setup.world;
        let domain = &scene.domain;
        let extent = domain.max - domain.min;
        let h = self.spacing(extent);
        let dims_f = (extent / h).ceil();
        if dims_f.max_element() as f64 > MAX_CELLS {
            return Err(StageError::input(format!(
                "Voxelize.cell: a cell of {h} m gives {dims_f} cells over the domain; at most {MAX_CELLS} per axis are accepted"
            )));
        }
        let dims = [dims_f.x as u32, dims_f.y as u32, dims_f.z as u32];
        let lattice = Lattice::new(dims, domain.min, h);
        setup.store.set_lattice(lattice.clone());
        let volume = lattice.cell_volume();
        for (oi, obj) in scene.objects.iter().enumerate() {
            let label = if obj.name.is_empty() {
                format!("objects[{oi}]")
            } else {
                format!("objects[{oi}] '{}'", obj.name)
            };
            let cells = object_cells(&lattice, obj, setup.paths, &label)?;
            if cells.is_empty() {
                return Err(StageError::input(format!(
                    "{label}: voxelises to no particle with {h} m cells (the object is thinner than a cell or has no volume); use smaller cells"
                )));
            }
            let rho = obj.material.density;
            for c in cells {
                if setup.store.lattice().and_then(|l| l.at(c)).is_some() {
                    continue; // overlapping objects: the first one keeps the cell
                }
                setup.store.push(
                    &[
                        (POSITION.name, Value::Vec3(lattice.centre(c))),
                        (MASS.name, Value::F32(rho * volume)),
                        (TEMPERATURE.name, Value::F32(obj.temperature)),
                        (ICE_VOLUME.name, Value::F32(volume)),
                        (PHASE.name, Value::U32(ICE)),
                        (OBJECT.name, Value::U32(oi as u32)),
                    ],
                    Some(c),
                )?;
            }
        }
        // Interior / external classification.
        let store = &*setup.store;
        let lat = store.lattice().expect("set above");
        let mut open = store.write::<u32>(OPEN_FACES.name)?;
        let mut air = store.write::<u32>(AIR_FACES.name)?;
        for p in 0..store.len() {
            if let Some(c) = store.cell_of(p) {
                (open[p], air[p]) = classify(lat, c, &scene.planes, |_| false);
            }
        }
        Ok(())
    }

    fn run(&mut self, _ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        Ok(())
    }
}

/// Lattice cells whose centres lie inside an object.
pub(crate) fn object_cells(
    lat: &Lattice,
    obj: &icemelt_framework::scene::Object,
    paths: &icemelt_framework::Paths,
    label: &str,
) -> Result<Vec<IVec3>, StageError> {
    let domain_lo = lat.origin;
    let domain_hi = lat.origin
        + Vec3::new(lat.dims[0] as f32, lat.dims[1] as f32, lat.dims[2] as f32) * lat.spacing;
    let (lo, hi, mesh) = match &obj.shape {
        Shape::Mesh { path, fit } => {
            let file = paths
                .resolve_input(path)
                .map_err(|e| StageError::input(format!("{label}.shape.path: {e}")))?;
            let m = load_obj(&file).map_err(|e| StageError::input(format!("{label}: {e}")))?;
            let m = place(m, fit, obj.center, path)
                .map_err(|e| StageError::input(format!("{label}: {e}")))?;
            if m.signed_volume().abs()
                < 1e-12 * (m.bounds().1 - m.bounds().0).max_element().powi(3) as f64
            {
                return Err(StageError::input(format!(
                    "{label}: the mesh in '{path}' encloses no volume"
                )));
            }
            let (lo, hi) = m.bounds();
            (lo, hi, Some(m))
        }
        s => {
            let half = s.half_extent().expect("procedural");
            (obj.center - half, obj.center + half, None)
        }
    };
    if lo.cmplt(domain_lo).any() || hi.cmpgt(domain_hi).any() {
        return Err(StageError::input(format!(
            "{label}: spans {lo} .. {hi}, outside the domain {domain_lo} .. {domain_hi}; move it or enlarge the domain"
        )));
    }
    let c0 = lat.cell_of_point(lo).max(IVec3::ZERO);
    let c1 = lat.cell_of_point(hi).min(IVec3::new(
        lat.dims[0] as i32 - 1,
        lat.dims[1] as i32 - 1,
        lat.dims[2] as i32 - 1,
    ));
    let n = (c1 - c0 + IVec3::ONE).max(IVec3::ZERO);
    let mut cells = Vec::new();
    match mesh {
        Some(m) => {
            let origin = lat.origin.as_dvec3() + c0.as_dvec3() * lat.spacing as f64;
            let grid = Grid {
                origin,
                h: lat.spacing as f64,
                n: [n.x as usize, n.y as usize, n.z as usize],
            };
            let inside = mesh_inside(&m, grid);
            for k in 0..n.z {
                for j in 0..n.y {
                    for i in 0..n.x {
                        let l = (i + n.x * (j + n.y * k)) as usize;
                        if inside[l] {
                            cells.push(c0 + IVec3::new(i, j, k));
                        }
                    }
                }
            }
        }
        None => {
            for k in 0..n.z {
                for j in 0..n.y {
                    for i in 0..n.x {
                        let c = c0 + IVec3::new(i, j, k);
                        if inside_shape(&obj.shape, lat.centre(c) - obj.center) {
                            cells.push(c);
                        }
                    }
                }
            }
        }
    }
    Ok(cells)
}
