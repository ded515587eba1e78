//! Simulators: the paper's point hallway (Sec. V) for the estimation core,
//! and a textured hallway rendered through the rig's cameras along a
//! flight (the built-in loop, the aggressive flight or a recorded one), for
//! the image front-end and the whole pipeline.
//!
//! Everything here is deterministic given a seed, so experiments and tests
//! are repeatable.

pub mod aggressive;
pub mod flight;
pub mod hallway;
pub mod imu;
pub mod motion;
pub mod render;
#[cfg(target_arch = "aarch64")]
mod render_neon;
pub mod sources;
pub mod texture;
pub mod trajectory;
