//! `RigPose`: the iceoryx2 payload of the `spherevo/pose` service.
//!
//! The layout is a contract with other processes and languages (the Python
//! subscriber in `scripts/pose_subscriber.py` mirrors it with ctypes), so it
//! is `#[repr(C)]`, has no pointers and no padding, and is pinned by
//! compile-time size and offset assertions below:
//!
//! ```text
//! offset  size  field
//!      0     8  timestamp_ns      u64   mid-exposure, CLOCK_MONOTONIC
//!      8     8  sequence          u64   frame-set number
//!     16    24  position_m        f64[3]  t_world_rig
//!     40    32  orientation_wxyz  f64[4]  R_world_rig as a unit quaternion
//!     72   168  covariance        f64[21] upper triangle, row-major, of the 6x6
//!                                         over (x y z roll pitch yaw), as MAVLink
//!    240     4  reset_counter     u32
//!    244     4  status            u32   bits: 1 ok, 2 degraded, 4 lost, 8 scale-unobserved
//!    248     4  inliers           u32
//!    252     4  cameras_used      u32
//!    256        (size, alignment 8)
//! ```
//! Frames: world = rig frame at the first frame set (x right, y down, z
//! forward of camera 0), as [`PoseEstimate`] carries it. With the IMU
//! (`crate::pipeline::gyro`), that frame is rotated at start by the
//! smallest rotation that puts gravity (the accelerometer's mean over the
//! first second, the take-off hover) along the rig's level down axis (`+y`
//! for the default `[publish.mavlink]` mount, whose body z is rig y): the
//! world keeps the first frame set's heading and its down is gravity's, so
//! the MAVLink local frame (`crate::publish::mavlink`, `T_N_W =
//! T_body_rig`) is NED up to yaw even after a tilted start. Without the IMU
//! it is level only if the first frame set was. The position's
//! scale is the one fixed by `estimator.initial_baseline_m` until a metric
//! source exists; the scale-unobserved bit says when even that is unsure.
//! The iceoryx2 type name is `RigPose`, so a subscriber in another language
//! opens the service by that name, size and alignment.

use iceoryx2::prelude::ZeroCopySend;

use crate::stream::PoseEstimate;

/// One pose as it travels through shared memory.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("RigPose")]
pub struct RigPose {
    pub timestamp_ns: u64,
    pub sequence: u64,
    pub position_m: [f64; 3],
    pub orientation_wxyz: [f64; 4],
    pub covariance: [f64; 21],
    pub reset_counter: u32,
    pub status: u32,
    pub inliers: u32,
    pub cameras_used: u32,
}

/// Size of [`RigPose`] in bytes (part of the contract).
pub const RIG_POSE_SIZE: usize = 256;

const _: () = {
    use std::mem::{align_of, offset_of, size_of};
    assert!(size_of::<RigPose>() == RIG_POSE_SIZE);
    assert!(align_of::<RigPose>() == 8);
    assert!(offset_of!(RigPose, timestamp_ns) == 0);
    assert!(offset_of!(RigPose, sequence) == 8);
    assert!(offset_of!(RigPose, position_m) == 16);
    assert!(offset_of!(RigPose, orientation_wxyz) == 40);
    assert!(offset_of!(RigPose, covariance) == 72);
    assert!(offset_of!(RigPose, reset_counter) == 240);
    assert!(offset_of!(RigPose, status) == 244);
    assert!(offset_of!(RigPose, inliers) == 248);
    assert!(offset_of!(RigPose, cameras_used) == 252);
};

impl RigPose {
    /// The message of a pose (quaternion `w` kept non-negative, covariance
    /// as the estimator gives it, which is always finite).
    pub fn from_estimate(pose: &PoseEstimate) -> Self {
        let mut out = Self::default();
        out.fill_from(pose);
        out
    }

    /// Writes every field from `pose` in place.
    pub fn fill_from(&mut self, pose: &PoseEstimate) {
        let t = &pose.t_world_rig.translation.vector;
        let q = pose.t_world_rig.rotation.quaternion();
        let sign = if q.w < 0.0 { -1.0 } else { 1.0 };
        self.timestamp_ns = pose.timestamp_ns;
        self.sequence = pose.sequence;
        self.position_m = [t.x, t.y, t.z];
        self.orientation_wxyz = [sign * q.w, sign * q.i, sign * q.j, sign * q.k];
        self.covariance = pose.covariance;
        self.reset_counter = pose.reset_counter;
        self.status = pose.status.bits();
        self.inliers = pose.inliers;
        self.cameras_used = pose.cameras_used;
    }

    /// `T_world_rig` of the message (normalising the quaternion).
    pub fn t_world_rig(&self) -> nalgebra::Isometry3<f64> {
        let [w, x, y, z] = self.orientation_wxyz;
        let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
        let [px, py, pz] = self.position_m;
        nalgebra::Isometry3::from_parts(nalgebra::Translation3::new(px, py, pz), q)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::PoseStatus;
    use nalgebra::{Isometry3, Vector3};

    #[test]
    fn type_name_is_the_contract() {
        // SAFETY: `type_name` is an `unsafe fn` of the ZeroCopySend trait only
        // because implementers must keep it stable; reading it has no
        // preconditions.
        let name = unsafe { <RigPose as iceoryx2::prelude::ZeroCopySend>::type_name() };
        assert_eq!(name, "RigPose");
    }

    #[test]
    fn from_estimate_round_trips() {
        let t = Isometry3::new(Vector3::new(1.0, -2.0, 3.5), Vector3::new(0.1, -0.3, 2.9));
        let mut cov = [0.0; 21];
        for (i, c) in cov.iter_mut().enumerate() {
            *c = i as f64 * 0.5;
        }
        let p = PoseEstimate {
            sequence: 7,
            timestamp_ns: 123_456_789,
            t_world_rig: t,
            status: PoseStatus::OK | PoseStatus::SCALE_UNOBSERVED,
            inliers: 250,
            cameras_used: 3,
            reset_counter: 2,
            covariance: cov,
        };
        let m = RigPose::from_estimate(&p);
        assert_eq!(m.sequence, 7);
        assert_eq!(m.timestamp_ns, 123_456_789);
        assert_eq!(m.status, 9);
        assert_eq!(m.covariance, cov);
        assert!(m.orientation_wxyz[0] >= 0.0);
        let back = m.t_world_rig();
        assert!((back.translation.vector - t.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&t.rotation) < 1e-9);
    }
}
