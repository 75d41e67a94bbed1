//! Water motion (paper Sec. 5.2, after \[IUDN10\]): SPH for the water particles, with the weakly
//! compressible law or the divergence-free solver (Bender & Koschier), boundaries that count
//! (Akinci et al. 2012), surface tension and adhesion (Akinci et al. 2013), and the neighbour
//! grid they share.

pub mod dfsph;
pub mod neighbours;
pub mod sph;
