//! Simulators: the paper's point hallway (Sec. V) for the estimation core.
//!
//! Everything here is deterministic given a seed, so experiments and tests
//! are repeatable.

pub mod hallway;
pub mod motion;
