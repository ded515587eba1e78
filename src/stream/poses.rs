//! Poses out of the pipeline: [`PoseEstimate`] with its [`PoseStatus`] bits,
//! and the [`PoseSink`] trait that the publishers (`publish`: iceoryx2,
//! MAVLink) and the TUM writer implement; [`VecSink`] collects poses in
//! memory (tests, tools).

use nalgebra::Isometry3;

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
    /// Cameras with at least `pipeline::odometry::MIN_CAMERA_INLIERS` inliers.
    pub cameras_used: u32,
    /// Increases whenever the trajectory is re-initialised.
    pub reset_counter: u32,
    /// Upper triangle of the 6x6 covariance over `(x, y, z, roll, pitch,
    /// yaw)`, row-major; the angles are small rotations about the world x, y,
    /// z axes (see `pipeline::covariance`). Always finite.
    pub covariance: [f64; 21],
}

/// Collects every published pose.
#[derive(Debug, Default, Clone)]
pub struct VecSink {
    pub poses: Vec<PoseEstimate>,
    pub finished: bool,
    /// Fail on this publish call (0-based), for tests.
    pub fail_at: Option<usize>,
}

impl PoseSink for VecSink {
    fn publish(&mut self, pose: &PoseEstimate) -> Result<(), SinkError> {
        if self.fail_at == Some(self.poses.len()) {
            return Err(SinkError::Other("injected sink failure".into()));
        }
        self.poses.push(*pose);
        Ok(())
    }

    fn finish(&mut self) -> Result<(), SinkError> {
        self.finished = true;
        Ok(())
    }
}
