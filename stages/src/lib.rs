//! # icemelt-stages
//!
//! The built-in stages: the method of Lii & Wong, *Ice melting simulation with water flow
//! handling* (The Visual Computer 30(5), 2014), one module per concept of the paper, with the
//! paper's equation numbers in their doc comments. Adding a stage is one file plus one line in
//! [`register`].

pub mod baseline;
pub mod heat;
pub mod measure;
pub mod mpm;
pub mod phase;
pub mod render;
pub mod setup;
pub mod support;
pub mod surface;
pub mod water;

use icemelt_framework::registry::{Origin, Registry, RegistryError};

/// Registers every built-in stage.
pub fn register(r: &mut Registry) -> Result<(), RegistryError> {
    r.register::<setup::voxelize::Voxelize>(Origin::Builtin)?;
    r.register::<setup::water_block::WaterBlock>(Origin::Builtin)?;
    r.register::<heat::air_heat::AirHeat>(Origin::Builtin)?;
    r.register::<heat::radiation::PanelRadiation>(Origin::Builtin)?;
    r.register::<heat::radiation::PointRadiation>(Origin::Builtin)?;
    r.register::<heat::conduction::Conduction>(Origin::Builtin)?;
    r.register::<heat::contact_heat::ContactHeat>(Origin::Builtin)?;
    r.register::<heat::ice_water_conduction::IceWaterConduction>(Origin::Builtin)?;

    r.register::<phase::phase_transition::PhaseTransition>(Origin::Builtin)?;
    r.register::<phase::virtual_water_transfer::VirtualWaterTransfer>(Origin::Builtin)?;
    r.register::<baseline::direct_conversion::DirectConversion>(Origin::Builtin)?;
    r.register::<phase::ice_settling::IceSettling>(Origin::Builtin)?;

    r.register::<phase::water_emission::WaterEmission>(Origin::Builtin)?;
    r.register::<baseline::ice_water_attraction::IceWaterAttraction>(Origin::Builtin)?;
    r.register::<water::sph::SphFluid>(Origin::Builtin)?;
    r.register::<phase::water_absorption::WaterAbsorption>(Origin::Builtin)?;
    r.register::<surface::density_field::DensityField>(Origin::Builtin)?;
    r.register::<surface::marching_cubes::MarchingCubes>(Origin::Builtin)?;
    r.register::<surface::particle_surface::ParticleSurface>(Origin::Builtin)?;
    r.register::<measure::diagnostics::Diagnostics>(Origin::Builtin)?;
    r.register::<measure::water_probe::WaterProbe>(Origin::Builtin)?;
    r.register::<render::povray_export::PovrayExport>(Origin::Builtin)?;
    r.register::<render::ray_tracer::RayTracer>(Origin::Builtin)?;

    r.register::<mpm::seed::MpmSeed>(Origin::Builtin)?;
    r.register::<mpm::motion::MpmMotion>(Origin::Builtin)?;
    r.register::<mpm::heat::MpmHeat>(Origin::Builtin)?;

    Ok(())
}

/// A registry with the framework's and the built-in stages.
pub fn registry() -> Registry {
    let mut r = Registry::with_framework_stages();
    register(&mut r).expect("built-in stage names are unique");
    r
}
