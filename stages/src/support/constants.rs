//! Physical constants (SI) used where the scene does not give a value.

/// Density of liquid water, kg/m^3.
pub const RHO_WATER: f64 = 1000.0;
/// Specific heat capacity of liquid water, J/(kg K).
pub const C_WATER: f64 = 4186.0;
/// Thermal conductivity of liquid water, W/(m K).
pub const K_WATER: f64 = 0.56;
/// Stefan-Boltzmann constant, W/(m^2 K^4).
pub const SIGMA: f64 = 5.67e-8;
/// Specific heat capacity of ice, J/(kg K) (frozen water particles).
pub const C_ICE: f64 = 2100.0;
