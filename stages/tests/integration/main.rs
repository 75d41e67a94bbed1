//! The physics tests of the built-in stages, one module per topic, linked as one test binary.

mod conduction;
#[cfg(feature = "gpu")]
mod gpu;
mod melt_rate;
mod mpm;
mod parsers;
mod radiation;
mod render;
mod settling;
mod surface;
mod virtual_water;
mod voxelize;
mod water;
