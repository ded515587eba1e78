//! The estimators compared in the experiments, each on one trial's
//! observations:
//! - `single`: the front camera alone (its bearings; the rig frame is its
//!   frame), five-point RANSAC + LM: the conventional single-camera baseline;
//! - `sphere`: all cameras as one spherical camera (the paper's model);
//! - `sphere_refined`: `sphere`, then the generalized refinement with the true
//!   camera offsets (beyond the paper);
//! - `generalized`: the generalized-camera baseline, 17-point RANSAC +
//!   generalized refinement, with the true offsets;
//! - `gyro_X`: the front camera's translation direction given a gyro rotation
//!   with X degrees of Gaussian noise per axis (Fig. 6, after Mukai-Ohnishi).

use nalgebra::{Rotation3, Vector3};
use rand::Rng;
use rand_distr::{Distribution, Normal};

use crate::geometry::ransac::{
    CentralRelposeEstimator, GeneralizedRelposeEstimator, RansacOptions,
};
use crate::geometry::ray_pairs::RayPairs;
use crate::geometry::refine_generalized::GeneralizedRefineOptions;
use crate::geometry::relpose_gyro::translation_given_rotation;
use crate::geometry::RelPose;
use crate::pipeline::rig_motion::refine_generalized_reclassify;
use crate::sim::hallway::Observations;

/// Re-classification rounds of `sphere_refined` offline (the onboard
/// estimator uses fewer, for its time budget): as many as the `generalized`
/// baseline's final rounds, so the two differ only in their hypotheses.
const EXPERIMENT_ROUNDS: usize = 5;

/// Reusable estimators for one worker thread.
pub struct Estimators {
    central: CentralRelposeEstimator,
    generalized: GeneralizedRelposeEstimator,
    b_1: Vec<Vector3<f64>>,
    b_2: Vec<Vector3<f64>>,
    mask: Vec<bool>,
    threshold_rad: f64,
}

impl Estimators {
    /// `threshold_rad`: RANSAC inlier threshold as an angle.
    pub fn new(threshold_rad: f64, seed: u64) -> Self {
        let opts = RansacOptions {
            threshold_rad,
            seed,
            ..RansacOptions::default()
        };
        Self {
            central: CentralRelposeEstimator::new(opts),
            generalized: GeneralizedRelposeEstimator::new(opts),
            b_1: Vec::new(),
            b_2: Vec::new(),
            mask: Vec::new(),
            threshold_rad,
        }
    }

    /// Central estimate from one camera's bearings in its own frame.
    pub fn single_camera(&mut self, obs: &Observations, cam: u8) -> Option<RelPose> {
        self.b_1.clear();
        self.b_2.clear();
        for i in obs.of_camera(cam) {
            self.b_1.push(obs.b_cam_1[i]);
            self.b_2.push(obs.b_cam_2[i]);
        }
        self.central
            .estimate(&self.b_1, &self.b_2)
            .ok()
            .map(|e| e.pose)
    }

    /// `single`: the front camera (camera 0, whose frame is the rig frame).
    pub fn single(&mut self, obs: &Observations) -> Option<RelPose> {
        self.single_camera(obs, 0)
    }

    /// `sphere`: every camera, the spherical model.
    pub fn sphere(&mut self, obs: &Observations) -> Option<RelPose> {
        self.central
            .estimate(&obs.b_1, &obs.b_2)
            .ok()
            .map(|e| e.pose)
    }

    /// `sphere_refined`: `sphere`, then LM with the camera offsets.
    /// Returns the unit-translation pose.
    pub fn sphere_refined(
        &mut self,
        obs: &Observations,
        centres: &[Vector3<f64>],
    ) -> Option<RelPose> {
        let est = self.central.estimate(&obs.b_1, &obs.b_2).ok()?;
        if est.pure_rotation {
            return Some(est.pose);
        }
        self.mask.clear();
        self.mask.extend_from_slice(self.central.inliers());
        let rays = RayPairs::new(&obs.b_1, &obs.b_2, &obs.cam, centres).ok()?;
        let r = refine_generalized_reclassify(
            &est.pose,
            &rays,
            &mut self.mask,
            self.threshold_rad,
            EXPERIMENT_ROUNDS,
            &GeneralizedRefineOptions::default(),
        )
        .ok()?;
        Some(r.pose_unit)
    }

    /// `generalized`: 17-point RANSAC + generalized refinement.
    pub fn generalized(&mut self, obs: &Observations, centres: &[Vector3<f64>]) -> Option<RelPose> {
        let rays = RayPairs::new(&obs.b_1, &obs.b_2, &obs.cam, centres).ok()?;
        self.generalized
            .estimate(&rays)
            .ok()
            .map(|e| e.refined.pose_unit)
    }

    /// `gyro_X`: the front camera's translation direction given the true
    /// rotation perturbed by N(0, noise_deg) per axis.
    pub fn gyro<R: Rng>(
        &mut self,
        obs: &Observations,
        r_true: &Rotation3<f64>,
        noise_deg: f64,
        rng: &mut R,
    ) -> Option<Vector3<f64>> {
        let n = Normal::new(0.0, noise_deg.to_radians().abs()).ok()?;
        let noise =
            Rotation3::from_scaled_axis(Vector3::new(n.sample(rng), n.sample(rng), n.sample(rng)));
        let r_gyro = noise * r_true;
        self.b_1.clear();
        self.b_2.clear();
        for i in obs.of_camera(0) {
            self.b_1.push(obs.b_1[i]);
            self.b_2.push(obs.b_2[i]);
        }
        translation_given_rotation(&r_gyro, &self.b_1, &self.b_2).ok()
    }
}

/// Rotation error in degrees, NaN when the estimator failed.
pub fn rot_err(est: Option<RelPose>, truth: &RelPose) -> f64 {
    est.map_or(f64::NAN, |p| p.rotation_error_deg(truth))
}

/// Translation-direction error in degrees, NaN when the estimator failed.
pub fn tdir_err(est: Option<RelPose>, truth: &RelPose) -> f64 {
    est.map_or(f64::NAN, |p| p.translation_dir_error_deg(truth))
}
