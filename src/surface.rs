//! `icemelt surface`: the particle surface of one phase of a particle file (`.vtp`, as a
//! run writes them), timed, with the same particles as binary XYZ for splashsurf, so that the
//! two reconstruct the same surface from the same input (docs/surfaces.md).

use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::framework::atomic::write_atomic;
use crate::framework::error::{Error as SimError, SceneError};
use crate::framework::exporters::{mesh_obj, read_vtp};
use crate::framework::glam::Vec3;
use crate::stages::support::constants::RHO_WATER;
use crate::stages::surface::particle_surface::{ParticleSurface, Reconstruction, RHO_ICE_DEFAULT};

/// What to reconstruct and how.
#[derive(Clone, Debug)]
pub struct SurfaceJob {
    /// The particle file.
    pub particles: PathBuf,
    /// The phase's value in the file's `phase` array (0 ice, 1 water).
    pub phase: u32,
    /// The stage's parameters (its particle radius 0: from the particles' masses).
    pub stage: ParticleSurface,
    /// Reconstructions to time.
    pub repeat: usize,
    /// Write the mesh here (Wavefront OBJ).
    pub out: Option<PathBuf>,
    /// Write the phase's positions here as binary little-endian f32 XYZ (splashsurf's input).
    pub xyz: Option<PathBuf>,
}

/// What a reconstruction gave.
#[derive(Clone, Debug)]
pub struct SurfaceResult {
    /// Particles of the phase.
    pub particles: usize,
    /// The parameters used (the radius resolved).
    pub reconstruction: Reconstruction,
    /// Triangles and vertices of the mesh.
    pub triangles: usize,
    /// Vertices.
    pub vertices: usize,
    /// Enclosed volume, m^3.
    pub volume: f64,
    /// Wall time of each reconstruction (field and marching cubes), ms.
    pub ms: Vec<f64>,
}

impl SurfaceResult {
    /// The median of [`SurfaceResult::ms`].
    pub fn median_ms(&self) -> f64 {
        let mut v = self.ms.clone();
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    }
}

fn bad(file: &Path, field: &str, message: String) -> SimError {
    SimError::from(SceneError::Value {
        file: file.display().to_string(),
        field: field.into(),
        message,
    })
}

/// Refuses to replace a file that exists (a run writes only files it made).
fn fresh(path: &Path, flag: &str) -> Result<(), SimError> {
    if path.exists() {
        return Err(bad(
            path,
            flag,
            "exists; remove it or name another file (icemelt surface does not replace files)"
                .into(),
        ));
    }
    Ok(())
}

/// Reads the particles, reconstructs `repeat` times, writes what was asked.
pub fn run(job: &SurfaceJob) -> Result<SurfaceResult, SimError> {
    for (p, flag) in [(&job.out, "--out"), (&job.xyz, "--xyz")] {
        if let Some(p) = p {
            fresh(p, flag)?;
        }
    }
    let file = read_vtp(&job.particles).map_err(|m| bad(&job.particles, "particles", m))?;
    let column = |name: &str| {
        file.scalars.get(name).ok_or_else(|| {
            bad(
                &job.particles,
                name,
                format!(
                    "no point array '{name}' (the file has: {})",
                    file.scalars.keys().cloned().collect::<Vec<_>>().join(", ")
                ),
            )
        })
    };
    let (phase, mass) = (column("phase")?, column("mass")?);
    let (x, m): (Vec<Vec3>, Vec<f32>) = (0..file.positions.len())
        .filter(|&i| phase[i] as u32 == job.phase && mass[i] > 0.0)
        .map(|i| (file.positions[i], mass[i] as f32))
        .unzip();
    if x.is_empty() {
        return Err(bad(
            &job.particles,
            "--phase",
            format!("no particles of phase {} in the file", job.phase),
        ));
    }
    let rho = if job.phase == 0 {
        RHO_ICE_DEFAULT
    } else {
        RHO_WATER
    };
    let r = job.stage.reconstruction(&m, rho);
    let mut ms = vec![];
    let mut mesh = None;
    for _ in 0..job.repeat.max(1) {
        let t0 = Instant::now();
        let got = r
            .mesh(&x, &m)
            .map_err(|e| bad(&job.particles, "--cube-size", e.to_string()))?;
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
        mesh = Some(got);
    }
    let mesh = mesh.unwrap_or_default();
    if let Some(p) = &job.out {
        write_atomic(p, mesh_obj(&mesh).as_bytes()).map_err(|e| bad(p, "--out", e.to_string()))?;
    }
    if let Some(p) = &job.xyz {
        let bytes: Vec<u8> = x
            .iter()
            .flat_map(|p| p.to_array())
            .flat_map(f32::to_le_bytes)
            .collect();
        write_atomic(p, &bytes).map_err(|e| bad(p, "--xyz", e.to_string()))?;
    }
    Ok(SurfaceResult {
        particles: x.len(),
        reconstruction: r,
        triangles: mesh.triangles.len(),
        vertices: mesh.positions.len(),
        volume: mesh.signed_volume(),
        ms,
    })
}
