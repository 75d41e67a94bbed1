//! Heat (paper Sec. 4, Eq. 1): what the ice absorbs from the air, from radiant sources and from
//! warm planes it rests on, what it conducts inside itself and to the water it touches, and how
//! a deposit of heat splits into sensible and latent heat.

pub mod air_heat;
pub mod conduction;
pub mod contact_heat;
pub mod ice_water_conduction;
pub mod latent;
pub mod neumann;
pub mod photons;
pub mod radiation;
pub mod surface_distance;
pub mod surroundings;
