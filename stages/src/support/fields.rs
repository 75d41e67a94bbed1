//! The particle fields of the paper's model (Sec. 3), with their SI units.

use icemelt_framework::glam::Vec3;
use icemelt_framework::{Activity, Field, StageCtx};

/// Particle centre, m.
pub const POSITION: Field<Vec3> = Field::vec3("position", "m", "particle centre");
/// Velocity, m/s (water particles; ice is static, as in the paper).
pub const VELOCITY: Field<Vec3> = Field::vec3("velocity", "m/s", "velocity");
/// Mass, kg. For ice it follows the ice volume: m = rho_ice V.
pub const MASS: Field<f32> = Field::f32("mass", "kg", "mass (ice: rho_ice * ice_volume)", 0.0);
/// Temperature, K.
pub const TEMPERATURE: Field<f32> = Field::f32("temperature", "K", "temperature", 273.15);
/// Latent heat absorbed at the melting point and not yet turned into water, J (E_a, Sec. 4).
pub const LATENT_HEAT: Field<f32> = Field::f32(
    "latent_heat",
    "J",
    "latent heat absorbed at the melting point, not yet converted (E_a)",
    0.0,
);
/// Ice volume V of an ice particle, m^3 (V_init = voxel volume).
pub const ICE_VOLUME: Field<f32> = Field::f32("ice_volume", "m^3", "ice volume V (Eq. 3)", 0.0);
/// Virtual water Z of an ice particle, m^3 of water (Sec. 3).
pub const VIRTUAL_WATER: Field<f32> = Field::f32(
    "virtual_water",
    "m^3",
    "virtual water volume Z (Sec. 3)",
    0.0,
);
/// Phase: [`ICE`] or [`WATER`].
pub const PHASE: Field<u32> = Field::u32("phase", "-", "0 = ice particle, 1 = water particle", ICE);
/// Index of the scene object an ice particle came from (its material).
pub const OBJECT: Field<u32> = Field::u32(
    "object",
    "-",
    "index of the scene object (material) of an ice particle",
    0,
);
/// Faces of an ice particle's voxel not touching ice (6 - ice face neighbours); > 0 = external.
pub const OPEN_FACES: Field<u32> = Field::u32(
    "open_faces",
    "-",
    "voxel faces not touching ice; > 0 means external (Sec. 3)",
    0,
);
/// Open faces that touch air (not resting on a floor, table or ceiling).
pub const AIR_FACES: Field<u32> = Field::u32("air_faces", "-", "voxel faces exposed to air", 0);

/// `phase` value of ice particles.
pub const ICE: u32 = 0;
/// `phase` value of water particles.
pub const WATER: u32 = 1;

/// Indices of the water particles, in store order.
pub fn water_indices(phase: &[u32]) -> Vec<u32> {
    (0..phase.len() as u32)
        .filter(|&i| phase[i as usize] == WATER)
        .collect()
}

/// The water particles' spacing, m: the edge of the cube the largest of `masses` (kg) fills
/// at the rest density of water (0 without water). The fluid solvers size their kernels by it.
pub fn water_spacing(masses: impl IntoIterator<Item = f32>) -> f32 {
    let big = masses.into_iter().fold(0.0f32, f32::max);
    (big as f64 / crate::support::constants::RHO_WATER).cbrt() as f32
}

/// Low part of the ice volume (compensated f32 pair: V = ice_volume + ice_volume_lo), m^3.
pub const ICE_VOLUME_LO: Field<f32> = Field::f32(
    "ice_volume_lo",
    "m^3",
    "rounding carry of ice_volume (V = hi + lo, keeps mass exact in f32)",
    0.0,
);
/// Low part of the virtual water (Z = virtual_water + virtual_water_lo), m^3.
pub const VIRTUAL_WATER_LO: Field<f32> = Field::f32(
    "virtual_water_lo",
    "m^3",
    "rounding carry of virtual_water (Z = hi + lo)",
    0.0,
);
/// Low part of the temperature (T = temperature + temperature_lo), K: small heat increments
/// near the melting point are below an f32 ulp of T and would otherwise be rounded away.
pub const TEMPERATURE_LO: Field<f32> = Field::f32(
    "temperature_lo",
    "K",
    "rounding carry of temperature (T = hi + lo)",
    0.0,
);
/// Time since a water particle was created, s.
pub const AGE: Field<f32> = Field::f32("age", "s", "time since a water particle was created", 0.0);
/// Acceleration from interaction stages (ice-water attraction, ...), applied by the fluid
/// solver in its substeps, m/s^2.
pub const EXTERNAL_ACCEL: Field<Vec3> = Field::vec3(
    "external_acceleration",
    "m/s^2",
    "acceleration from interaction stages, applied by the fluid solver",
);
/// SPH density of a water particle, kg/m^3.
pub const DENSITY: Field<f32> = Field::f32(
    "density",
    "kg/m^3",
    "SPH density of a water particle",
    1000.0,
);
/// Pressure of a water particle, Pa (gauge: 0 at the free surface): the state law's
/// `c_s^2 (rho - rho_0)` of the weakly compressible model, or the constant-density solve's
/// `rho_0 kappa / dt^2` of the divergence-free one.
pub const PRESSURE: Field<f32> = Field::f32("pressure", "Pa", "pressure of a water particle", 0.0);

/// A water stage's activity: `Skip("no water particles")` when the store holds none (it must
/// declare a read of [`PHASE`]).
pub fn when_water(ctx: &StageCtx<'_>) -> Activity {
    match ctx.read(&PHASE) {
        Ok(ph) if !ph.contains(&WATER) => Activity::Skip("no water particles"),
        _ => Activity::Run,
    }
}
