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

pub mod bag_source;
pub mod bundle;
pub mod calibrate;
pub mod covariance;
pub mod eval;
pub mod frontend;
pub mod metric_scale;
pub mod odometry;
pub mod options;
pub mod runner;
pub mod sources;
pub mod structure;

pub use bag_source::BagSource;
pub use eval::{TumFileSink, TumWriter};
pub use frontend::{CameraFeatures, CameraFrontend, TrackedBearing};
pub use odometry::Odometry;
pub use options::{OdometryConfig, PipelineOptions, ScaleMethod, ThreadsConfig, TrackerConfig};
pub use runner::{
    run_offline, LatencyMs, LiveCounters, Mode, Pipeline, PipelineBuilder, ReplayReport, Stage,
    StageCounters, TimedPose,
};
pub use sources::{MemorySource, PointFeatureScene, RenderedSource, RotatingSky, VecSink};

use nalgebra::Isometry3;

use crate::track::GrayImage;

/// Largest number of cameras in a rig (as `config` validates).
pub const MAX_CAMERAS: usize = 8;

/// One image per camera, taken together, with optional ground truth.
///
/// `images[k]` belongs to camera `k` of the rig. A camera that delivered no
/// image this time is given an image of another size (conventionally 0x0,
/// `GrayImage::new(0, 0)`): the pipeline then runs without it for this frame
/// set and flags the pose degraded.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSet {
    /// Increasing number of the frame set (the source's numbering).
    pub sequence: u64,
    /// Mid-exposure time, nanoseconds (CLOCK_MONOTONIC for live cameras).
    pub timestamp_ns: u64,
    pub images: Vec<GrayImage>,
    /// `T_world_rig` in the source's world (simulation, motion capture).
    pub ground_truth: Option<Isometry3<f64>>,
}

/// Why a source could not deliver a frame set.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("camera {camera}: {message}")]
    Camera { camera: usize, message: String },
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    /// A bag record could not be read (names the bag and the record).
    #[error("{0}")]
    Bag(Box<crate::bag::BagError>),
    #[error("{0}")]
    Other(String),
}

/// A producer of frame sets: a bag reader, the renderer, the cameras.
pub trait FrameSource {
    /// The next frame set; `None` at the end of the stream.
    fn next_frame_set(&mut self) -> Option<Result<FrameSet, SourceError>>;

    /// Hands an image buffer back after the pipeline is done with it, so a
    /// source that fills buffers can reuse them (no allocation per frame).
    /// The default drops it.
    fn recycle(&mut self, _camera: usize, _image: GrayImage) {}
}

impl<S: FrameSource + ?Sized> FrameSource for &mut S {
    fn next_frame_set(&mut self) -> Option<Result<FrameSet, SourceError>> {
        (**self).next_frame_set()
    }
    fn recycle(&mut self, camera: usize, image: GrayImage) {
        (**self).recycle(camera, image)
    }
}

/// Why a sink could not publish.
#[derive(Debug, thiserror::Error)]
pub enum SinkError {
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    #[error("{0}")]
    Other(String),
}

/// A consumer of poses: TUM file, iceoryx2, MAVLink.
pub trait PoseSink {
    fn publish(&mut self, pose: &PoseEstimate) -> Result<(), SinkError>;

    /// Called once after the last pose (flush files). Default: nothing.
    fn finish(&mut self) -> Result<(), SinkError> {
        Ok(())
    }
}

/// Bit flags of a published pose (the iceoryx2 `status` field).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct PoseStatus(pub u32);

impl PoseStatus {
    /// The motion of this frame set was estimated and integrated.
    pub const OK: Self = Self(1);
    /// Estimated, but with reduced support: a camera contributed nothing,
    /// few inliers, or a fallback scale.
    pub const DEGRADED: Self = Self(2);
    /// No motion this frame set: the last pose is repeated.
    pub const LOST: Self = Self(4);
    /// The translation's scale is not observed by structure (first keyframe
    /// pair after a (re)start, or a constant-velocity fallback).
    pub const SCALE_UNOBSERVED: Self = Self(8);

    pub fn bits(self) -> u32 {
        self.0
    }

    pub fn contains(self, other: Self) -> bool {
        self.0 & other.0 == other.0
    }

    pub fn insert(&mut self, other: Self) {
        self.0 |= other.0;
    }
}

impl std::ops::BitOr for PoseStatus {
    type Output = Self;
    fn bitor(self, rhs: Self) -> Self {
        Self(self.0 | rhs.0)
    }
}

/// One published pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseEstimate {
    pub sequence: u64,
    pub timestamp_ns: u64,
    /// World = rig frame at the first frame set (or at the pose where the
    /// trajectory was re-initialised, which continues the previous one).
    pub t_world_rig: Isometry3<f64>,
    pub status: PoseStatus,
    /// Inliers of the motion estimate (0 when lost).
    pub inliers: u32,
    /// Cameras with at least [`odometry::MIN_CAMERA_INLIERS`] inliers.
    pub cameras_used: u32,
    /// Increases whenever the trajectory is re-initialised.
    pub reset_counter: u32,
    /// Upper triangle of the 6x6 covariance over `(x, y, z, roll, pitch,
    /// yaw)`, row-major; the angles are small rotations about the world x, y,
    /// z axes (see [`covariance`]). Always finite.
    pub covariance: [f64; 21],
}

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
