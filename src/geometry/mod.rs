//! Geometry of the spherical camera: camera models, minimal solvers, robust
//! estimation, refinement, triangulation and calibration from motion.
//!
//! # Conventions (used by every module below)
//! - A *bearing* is a unit 3-vector. `bearing_rig = R_rig_cam * bearing_cam`.
//!   Bearings point anywhere on the sphere (sideways, backwards): no code in
//!   this module assumes `z > 0` or divides by `z`.
//! - A relative motion between frame set 1 and frame set 2 is
//!   `X_2 = R_2_1 * X_1 + t_2_1` (a point's rig-frame coordinates at time 1
//!   mapped to rig-frame coordinates at time 2). Its essential matrix is
//!   `E = [t_2_1]_x R_2_1`, and a correspondence satisfies
//!   `bearing_2^T E bearing_1 = 0`.
//! - Camera frame: x right, y down, z forward. Rig frame = camera 0's frame.

use nalgebra::{Rotation3, UnitQuaternion, Vector3};

/// Relative rig motion `X_2 = rotation * X_1 + translation` (see module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelPose {
    /// `R_2_1`.
    pub rotation: Rotation3<f64>,
    /// `t_2_1`; unit length for the central (spherical) model, metric for
    /// generalized estimators.
    pub translation: Vector3<f64>,
}

impl RelPose {
    pub fn identity() -> Self {
        Self {
            rotation: Rotation3::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// Maps a point from frame 1 to frame 2.
    pub fn transform(&self, x_1: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * x_1 + self.translation
    }

    /// Rotation error in degrees against another pose.
    pub fn rotation_error_deg(&self, other: &RelPose) -> f64 {
        rotation_angle_between_deg(&self.rotation, &other.rotation)
    }

    /// Angle in degrees between the translation directions (sign-sensitive).
    /// Returns 180 when either translation is zero.
    pub fn translation_dir_error_deg(&self, other: &RelPose) -> f64 {
        angle_between_deg(&self.translation, &other.translation)
    }
}

/// Angle of `a^T b` in degrees, accurate near 0 (nalgebra's `angle_to` uses an
/// unclamped `acos` of the trace and returns NaN for nearly equal rotations).
pub fn rotation_angle_between_deg(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
    let q = UnitQuaternion::from_rotation_matrix(&(a.inverse() * b));
    let angle = 2.0 * q.imag().norm().atan2(q.w.abs());
    if angle.is_finite() {
        angle.to_degrees()
    } else {
        180.0
    }
}

/// Angle between two vectors in degrees, robust near 0 and 180 degrees.
/// Returns 180 when either vector is zero or not finite.
pub fn angle_between_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    let c = a.cross(b).norm();
    let d = a.dot(b);
    if !(c.is_finite() && d.is_finite()) || (c == 0.0 && d == 0.0) {
        return 180.0;
    }
    c.atan2(d).to_degrees()
}

/// Why an estimator produced no result. Degenerate input is data, not a panic.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EstimateError {
    #[error("too few correspondences: {got}, need at least {need}")]
    TooFewPoints { got: usize, need: usize },
    #[error("correspondence {index} is not finite or has zero length")]
    InvalidBearing { index: usize },
    #[error("rotation {index} is not finite or not orthonormal with determinant +1")]
    InvalidRotation { index: usize },
    #[error("bearing slices differ in length: {len_1} vs {len_2}")]
    LengthMismatch { len_1: usize, len_2: usize },
    #[error("degenerate configuration: {0}")]
    Degenerate(&'static str),
    #[error("option `{field}` out of range: {reason}")]
    InvalidOption {
        field: &'static str,
        reason: &'static str,
    },
    #[error("no consensus: best model has {inliers} inliers, need {need}")]
    NoConsensus { inliers: usize, need: usize },
}

/// Checks that a bearing is finite and of non-zero length.
pub fn bearing_is_valid(b: &Vector3<f64>) -> bool {
    let n2 = b.norm_squared();
    n2.is_finite() && n2 > 1e-24
}

pub mod ba;
pub mod calib_rotation;
pub mod camera;
pub mod epipolar_error;
pub mod essential;
pub mod gen_relpose_17pt;
pub mod lm;
pub mod ransac;
pub mod ransac_central;
pub mod ransac_generalized;
pub mod ray_pairs;
pub mod refine_central;
pub mod refine_generalized;
pub mod relpose_5pt;
pub mod relpose_gyro;
pub mod rig;
pub mod robust_loss;
pub mod scale;
#[cfg(test)]
pub(crate) mod test_support;
pub mod triangulate;
