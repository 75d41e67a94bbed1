//! The framework's tests: the planner, the context's refusal of undeclared access and the
//! finiteness guards, one module per topic, linked as one test binary.

mod access;
mod finite;
mod graph;
