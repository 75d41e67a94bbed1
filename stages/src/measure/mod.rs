//! What a run measures for its report: conservation diagnostics, and the water against what
//! water should be.

pub mod diagnostics;
pub mod water_probe;
