//! Setting the scene up (paper Sec. 3): the voxel lattice of ice particles inside each object,
//! the inside/outside tests of the object shapes, the interior/external classification of the
//! lattice, and blocks of water laid down before the first frame.

pub mod exposure;
pub mod solid;
pub mod voxelize;
pub mod water_block;
