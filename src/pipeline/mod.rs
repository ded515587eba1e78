//! The visual-odometry pipeline: frame sets -> tracking (one worker per
//! camera) -> bearings in the rig frame -> motion estimation -> scale
//! propagation -> trajectory -> pose sinks.
//!
//! # Stages and threads ([`runner`])
//! ```text
//! caller thread: FrameSource::next_frame_set  --(one bounded queue per camera)-->
//!   tracking worker k: Tracker::process, bearing_rig = R_rig_cam unproject(pixel)  --(bounded)-->
//!   estimation: assemble the frame set, Odometry::process                           --(bounded)-->
//!   sink: PoseSink::publish for every sink, latency, trajectory record
//! ```
//! All threads are scoped (`std::thread::scope`) and own or borrow their state
//! explicitly ([`PipelineBuilder`] -> [`Pipeline::run`]); there are no globals.
//! Offline mode blocks on full queues (back-pressure, every frame set is
//! processed); realtime mode never queues more than one job per stage: a new
//! job displaces the oldest waiting one, which is counted as dropped. Buffers
//! circulate (images back to the source, feature lists back to their tracking
//! worker), so the steady state allocates nothing.
//!
//! # Estimation ([`odometry`], paper Sec. IV-B, keyframe-based)
//! At 30 fps a small UAV moves ~3-4 cm per frame set: too little parallax for
//! a good essential matrix. Every frame set `c` is therefore related to the
//! current keyframe `K` by features tracked since `K` (ids of the per-camera
//! trackers): `(R_c_K, t_c_K unit) = RigMotionEstimator(b_K, b_c)`, and
//! `T_world_c = T_world_K (R_c_K, s t_c_K)^-1` (Eq. 2, [`integrate`]). `c`
//! becomes the new keyframe when the median rotation-compensated parallax
//! `angle(R_c_K b_K, b_c)` exceeds a few degrees, or when the tracked count
//! falls. The scale `s` comes from the keyframe's metric structure (points
//! triangulated between earlier keyframes and fused over keyframes); see
//! [`odometry`] for the equations, and [`covariance`] for the published
//! covariance.
//!
//! # Evaluation ([`eval`])
//! ATE after a 7-DoF Umeyama alignment, path length, RPE rotation per metre,
//! TUM trajectory files.
//!
//! # Measured (built-in flight, 300 frame sets of 3 x 640x480 at 30 fps,
//! pre-rendered into memory, seeds 0-4, this 2-core machine shared with
//! other jobs)
//! - `refine = "generalized"`: ATE 0.05-0.19 % of the ~11-12.7 m path
//!   (RMSE 5-21 mm), RPE 0.03-0.07 deg/m; `"sphere"`: 0.09-0.27 %,
//!   0.10-0.15 deg/m. No failures, no resets, ~21-27 keyframes.
//! - Throughput 160-300 frame sets/s (offline, load-dependent); CPU per frame
//!   set ~2.5 ms per camera for tracking (300 features, no forward-backward
//!   check; 3.8 ms with it) plus ~1.5 ms estimation. Offline processing
//!   latency p50 ~7 ms, p99 ~15-20 ms. No allocation per frame set in
//!   tracking and estimation after the first frame sets (counted).
//! - Scale methods at keyframes: the paper's ratio and resection agree to
//!   within 0.01 % ATE on the rendered flight; the ratio is the default.
//!
//! [`integrate`]: crate::geometry::scale::integrate

pub mod bundle;
pub mod calibrate;
pub mod calibrate_imu;
pub mod covariance;
pub mod eval;
pub mod frontend;
pub mod gyro;
pub mod metric_scale;
pub mod odometry;
pub mod options;
pub mod rig_motion;
pub mod runner;
pub mod structure;

pub use eval::{TumFileSink, TumWriter};
pub use frontend::{CameraFeatures, CameraFrontend, TrackedBearing};
pub use odometry::Odometry;
pub use options::{OdometryConfig, PipelineOptions, ScaleMethod, ThreadsConfig, TrackerConfig};
pub use runner::{
    run_offline, LatencyMs, LiveCounters, Mode, Pipeline, PipelineBuilder, ReplayReport, Stage,
    StageCounters, TimedPose,
};

pub use crate::stream::{
    FrameSet, FrameSource, PoseEstimate, PoseSink, PoseStatus, SinkError, SourceError, VecSink,
    MAX_CAMERAS,
};

/// Errors of the pipeline.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("frame source failed after {after_frames} frame sets: {source}")]
    Source {
        after_frames: u64,
        #[source]
        source: SourceError,
    },
    #[error("pose sink {index} failed: {source}")]
    Sink {
        index: usize,
        #[source]
        source: SinkError,
    },
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("tracker of camera {camera}: {source}")]
    Tracker {
        camera: usize,
        #[source]
        source: crate::track::TrackError,
    },
    #[error("a pipeline thread panicked: {0}")]
    Thread(&'static str),
}
