//! The rig in geometric form: each camera's model ([`CameraModel`]) and its
//! pose in the rig frame (`R_rig_cam`, camera centre). The rig frame is
//! camera 0's frame (the rig file's validation checks it). Built from a rig
//! file by `crate::rig_file` (`Rig::from_cameras`, `Rig::builtin_uav`).

use nalgebra::{Rotation3, Vector3};

use crate::geometry::camera::CameraModel;

/// One camera of the rig, ready for geometry: its model and its pose in the rig.
#[derive(Debug, Clone, PartialEq)]
pub struct RigCamera {
    pub name: String,
    pub model: CameraModel,
    /// `R_rig_cam`: camera-frame vectors into the rig frame.
    pub r_rig_cam: Rotation3<f64>,
    /// Camera centre in the rig frame, metres.
    pub t_rig_cam: Vector3<f64>,
}

/// The rig in geometric form (validated config).
#[derive(Debug, Clone, PartialEq)]
pub struct Rig {
    pub cameras: Vec<RigCamera>,
}

impl Rig {
    /// Camera centres in the rig frame (for generalized estimators).
    pub fn centres_rig(&self) -> Vec<Vector3<f64>> {
        self.cameras.iter().map(|c| c.t_rig_cam).collect()
    }

    /// Mean focal length over the cameras, pixels.
    pub fn mean_focal_px(&self) -> f64 {
        let n = self.cameras.len().max(1) as f64;
        self.cameras
            .iter()
            .map(|c| 0.5 * (c.model.fx + c.model.fy))
            .sum::<f64>()
            / n
    }
}
