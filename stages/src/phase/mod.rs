//! Phase change and virtual water (paper Sec. 4-5, Eq. 2-3, Fig. 3): latent heat turns ice into
//! virtual water, which flows over the surface (Types I/II/III), becomes water particles above a
//! volume, and returns when water comes to rest on ice; the ice settles when it loses its
//! support.

pub mod births;
pub mod ice_settling;
pub mod phase_transition;
pub mod virtual_water_transfer;
pub mod water_absorption;
pub mod water_emission;
