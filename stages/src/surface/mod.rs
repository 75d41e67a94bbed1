//! The ice surface (paper Eq. 4 and Appendix): the density field of the lattice, the sparse grid
//! it is sampled on, and the marching-cubes isosurface; and the surface of free particles
//! (MPM ice, water) by their SPH colour field.

pub mod density_field;
pub mod marching_cubes;
pub mod particle_surface;
pub mod sparse_grid;
