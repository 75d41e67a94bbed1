//! Shared support of the stages: the particle fields with their units, physical constants,
//! compensated sums for conserved quantities, and the tables and kernels the device paths share.

pub mod compensated;
pub mod constants;
#[cfg(feature = "gpu")]
pub mod device_tables;
pub mod fields;
