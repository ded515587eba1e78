//! Simulators: the paper's point hallway (Sec. V) for the estimation core,
//! and a textured hallway rendered through the rig's cameras along a
//! flight, for the image front-end and the whole pipeline.
//!
//! Everything here is deterministic given a seed, so experiments and tests
//! are repeatable.

pub mod flight;
pub mod hallway;
pub mod motion;
pub mod render;
pub mod texture;
