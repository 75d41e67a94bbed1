//! The baseline \[IUDN10\] the paper compares against: direct conversion of melted ice into water
//! particles, and the ice-water springs.

pub mod direct_conversion;
pub mod ice_water_attraction;
