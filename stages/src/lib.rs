//! # icemelt-stages
//!
//! The built-in stages: the method of Lii & Wong, *Ice melting simulation with water flow
//! handling* (The Visual Computer 30(5), 2014), one module per concept of the paper, with the
//! paper's equation numbers in their doc comments. Adding a stage is one file plus one line in
//! [`register`].

pub mod air_heat;
pub mod births;
pub mod bvh;
pub mod compensated;
pub mod conduction;
pub mod constants;
pub mod contact_heat;
pub mod density_field;
pub mod device_tables;
pub mod dfsph;
pub mod dfsph_device;
pub mod diagnostics;
pub mod direct_conversion;
pub mod exposure;
pub mod fields;
pub mod heat;
pub mod ice_settling;
pub mod ice_water_attraction;
pub mod ice_water_conduction;
pub mod marching_cubes;
pub mod metaballs;
pub mod neighbours;
pub mod phase_transition;
pub mod photons;
pub mod povray_export;
pub mod radiation;
pub mod ray_tracer;
pub mod solid;
pub mod sparse_grid;
pub mod sph_fluid;
pub mod virtual_water_transfer;
pub mod voxelize;
pub mod water_absorption;
pub mod water_block;
pub mod water_emission;
pub mod water_probe;

use icemelt_framework::registry::{Origin, Registry, RegistryError};

/// Registers every built-in stage.
pub fn register(r: &mut Registry) -> Result<(), RegistryError> {
    r.register::<voxelize::Voxelize>(Origin::Builtin)?;
    r.register::<water_block::WaterBlock>(Origin::Builtin)?;
    r.register::<air_heat::AirHeat>(Origin::Builtin)?;
    r.register::<radiation::PanelRadiation>(Origin::Builtin)?;
    r.register::<radiation::PointRadiation>(Origin::Builtin)?;
    r.register::<conduction::Conduction>(Origin::Builtin)?;
    r.register::<contact_heat::ContactHeat>(Origin::Builtin)?;
    r.register::<ice_water_conduction::IceWaterConduction>(Origin::Builtin)?;

    r.register::<phase_transition::PhaseTransition>(Origin::Builtin)?;
    r.register::<virtual_water_transfer::VirtualWaterTransfer>(Origin::Builtin)?;
    r.register::<direct_conversion::DirectConversion>(Origin::Builtin)?;
    r.register::<ice_settling::IceSettling>(Origin::Builtin)?;

    r.register::<water_emission::WaterEmission>(Origin::Builtin)?;
    r.register::<ice_water_attraction::IceWaterAttraction>(Origin::Builtin)?;
    r.register::<sph_fluid::SphFluid>(Origin::Builtin)?;
    r.register::<water_absorption::WaterAbsorption>(Origin::Builtin)?;
    r.register::<density_field::DensityField>(Origin::Builtin)?;
    r.register::<marching_cubes::MarchingCubes>(Origin::Builtin)?;
    r.register::<diagnostics::Diagnostics>(Origin::Builtin)?;
    r.register::<water_probe::WaterProbe>(Origin::Builtin)?;
    r.register::<povray_export::PovrayExport>(Origin::Builtin)?;
    r.register::<ray_tracer::RayTracer>(Origin::Builtin)?;

    Ok(())
}

/// A registry with the framework's and the built-in stages.
pub fn registry() -> Registry {
    let mut r = Registry::with_framework_stages();
    register(&mut r).expect("built-in stage names are unique");
    r
}
