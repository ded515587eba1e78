//! spherevo: visual odometry of a rig of non-overlapping cameras treated as
//! one spherical camera (Kim, Hwangbo, Kanade, "Motion estimation using
//! multiple non-overlapping cameras for small unmanned aerial vehicles").
//!
//! Data flows one way through the modules: `config` (rig and service
//! settings) -> `sim` (simulated scenes) -> `geometry` (camera models,
//! solvers, robust estimation, calibration) -> `experiment` / `bench`
//! (the paper's figures and the stage timings).
pub mod bag;
pub mod bench;
pub mod camera;
pub mod cli;
pub mod config;
pub mod experiment;
pub mod geometry;
pub mod pipeline;
pub mod publish;
pub mod service;
pub mod sim;
pub mod simd;
pub mod track;
