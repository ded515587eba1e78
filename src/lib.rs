//! spherevo: visual odometry of a rig of non-overlapping cameras treated as
//! one spherical camera (Kim, Hwangbo, Kanade, "Motion estimation using
//! multiple non-overlapping cameras for small unmanned aerial vehicles").
//!
//! # Layers
//! The modules form layers, and a module imports only modules of the layers
//! below its own (never one beside it or above it), so data and
//! dependencies flow one way: frames come in at layer 4, go through the
//! pipeline (5), and leave as poses through layer 4 again, while the
//! configuration (6) and the programs (7, 8) assemble everything from above.
//!
//! | layer | modules | job |
//! |---|---|---|
//! | 1 | [`simd`] | which vector path of the CPU the kernels take (AVX2+FMA, NEON, portable), and a switch forcing the portable ones |
//! | 2 | [`geometry`], [`track`] | pure maths: camera models, the rig, solvers, robust estimation; feature tracking on images |
//! | 3 | [`rig_file`], [`stream`] | the rig file (cameras, devices, mounts); what flows between modules: frame sets, features, poses, their traits, the clock |
//! | 4 | [`sim`], [`bag`], [`camera`], [`publish`] | frame sources (renderer, MCAP bags, V4L2 cameras) and pose sinks (iceoryx2, MAVLink) |
//! | 5 | [`pipeline`] | tracking, estimation, bundle adjustment, scale, evaluation: sources to sinks |
//! | 6 | [`config`] | the service configuration: assembles each module's option table |
//! | 7 | [`service`], [`experiment`] | the long-running daemon; the paper's experiments |
//! | 8 | [`cli`], [`bench`] | the subcommands; the stage timings |
//!
//! `tests/layers.rs` parses every `crate::` import outside test code and
//! fails, naming the file and line, on an import that breaks this order.
pub mod bag;
pub mod bench;
pub mod camera;
pub mod cli;
pub mod config;
pub mod experiment;
pub mod geometry;
pub mod pipeline;
pub mod publish;
pub mod rig_file;
pub mod service;
pub mod sim;
pub mod simd;
pub mod stream;
pub mod track;
