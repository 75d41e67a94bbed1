//! The framework's tests: the planner and the finiteness guards, one module per topic, linked
//! as one test binary.

mod access;
mod finite;
mod graph;
