//! Rendering (paper Sec. 6): the ray tracer with the water as metaballs, the BVH it traverses,
//! and the POV-Ray export.

pub mod bvh;
pub mod metaballs;
pub mod povray_export;
pub mod ray_tracer;
