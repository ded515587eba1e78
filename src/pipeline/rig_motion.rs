//! The estimation stage's motion estimator, as configured by `[estimator]`:
//! the spherical model in RANSAC (five-point on bearings, MSAC, LO, LM on the
//! chosen epipolar error), then optionally the generalized refinement with
//! the true camera offsets. Built once, reused for every frame set.

use nalgebra::{SMatrix, Vector3};

use super::options::{ErrorKind, EstimatorConfig, RefineKind};
use crate::geometry::epipolar_error::{generalized_error_sq, threshold_sq, EpipolarError};
use crate::geometry::ransac::{CentralRelposeEstimator, RansacOptions};
use crate::geometry::ray_pairs::RayPairs;
use crate::geometry::refine_generalized::{
    refine_generalized, GeneralizedEstimate, GeneralizedRefineOptions,
};
use crate::geometry::rig::Rig;
use crate::geometry::{EstimateError, RelPose};

/// One frame-set-to-frame-set motion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigMotion {
    /// `R_2_1` and unit `t_2_1`.
    pub pose: RelPose,
    pub num_inliers: usize,
    /// Translation unobservable: the rig only rotated.
    pub pure_rotation: bool,
    /// The generalized refinement ran and was kept.
    pub generalized: bool,
    /// Information of the central fit over (d_rot, d_tdir), radians^-2.
    pub information: SMatrix<f64, 5, 5>,
}

/// Re-classification rounds of the generalized refinement.
pub const GENERALIZED_ROUNDS: usize = 2;

/// The RANSAC options of `[estimator]` for `rig` (the pixel threshold
/// converted with the rig's mean focal length); the config validation runs
/// [`RansacOptions::validate`] on them.
pub fn ransac_options(cfg: &EstimatorConfig, rig: &Rig) -> RansacOptions {
    RansacOptions {
        threshold_rad: cfg.ransac_threshold_px / rig.mean_focal_px(),
        error: match cfg.error {
            ErrorKind::Angular => EpipolarError::Angular,
            ErrorKind::PaperGeometric => EpipolarError::PaperGeometric,
        },
        confidence: cfg.ransac_confidence,
        min_iterations: cfg.ransac_min_iterations as usize,
        max_iterations: cfg.ransac_max_iterations as usize,
        min_inliers: cfg.min_inliers as usize,
        seed: cfg.seed,
        ..RansacOptions::default()
    }
}

/// The configured estimator.
pub struct RigMotionEstimator {
    central: CentralRelposeEstimator,
    refine: RefineKind,
    centres_rig: Vec<Vector3<f64>>,
    gen_opts: GeneralizedRefineOptions,
    threshold_rad: f64,
    mask: Vec<bool>,
}

impl RigMotionEstimator {
    /// Options out of range make every estimate fail with
    /// `EstimateError::InvalidOption` (see [`ransac_options`]; the config
    /// validation rejects them first, naming the key).
    pub fn new(cfg: &EstimatorConfig, rig: &Rig) -> Self {
        let opts = ransac_options(cfg, rig);
        // The refinement is pointless when every camera sits at the centre.
        let offsets = rig.cameras.iter().any(|c| c.t_rig_cam.norm() > 1e-6);
        Self {
            central: CentralRelposeEstimator::new(opts),
            refine: if offsets {
                cfg.refine
            } else {
                RefineKind::Sphere
            },
            centres_rig: rig.centres_rig(),
            gen_opts: GeneralizedRefineOptions {
                max_iterations: 6,
                ..GeneralizedRefineOptions::default()
            },
            threshold_rad: opts.threshold_rad,
            mask: Vec::with_capacity(1024),
        }
    }

    /// Inlier mask of the last estimate, indexed like its input.
    pub fn inliers(&self) -> &[bool] {
        &self.mask
    }

    /// Motion from rig-frame bearings `b_1[i] <-> b_2[i]` seen by camera `cam[i]`.
    pub fn estimate(
        &mut self,
        b_1: &[Vector3<f64>],
        b_2: &[Vector3<f64>],
        cam: &[u8],
    ) -> Result<RigMotion, EstimateError> {
        self.mask.clear();
        let rays = RayPairs::new(b_1, b_2, cam, &self.centres_rig)?;
        let est = self.central.estimate(b_1, b_2)?;
        self.mask.extend_from_slice(self.central.inliers());
        let mut motion = RigMotion {
            pose: est.pose,
            num_inliers: est.num_inliers,
            pure_rotation: est.pure_rotation,
            generalized: false,
            information: est.information,
        };
        if self.refine == RefineKind::Generalized && !est.pure_rotation {
            let mut mask = std::mem::take(&mut self.mask);
            let refined = refine_generalized_reclassify(
                &est.pose,
                &rays,
                &mut mask,
                self.threshold_rad,
                GENERALIZED_ROUNDS,
                &self.gen_opts,
            );
            if let Ok(r) = refined {
                // Keep the refinement only if it stays a valid motion near the start.
                let ok = r.pose_unit.translation.norm() > 0.5
                    && r.pose_unit.rotation_error_deg(&est.pose) < 5.0
                    && r.pose_unit.translation_dir_error_deg(&est.pose) < 30.0;
                if ok {
                    motion.pose = r.pose_unit;
                    motion.generalized = true;
                    motion.num_inliers = r.num_inliers;
                    self.mask = mask;
                } else {
                    mask.clear();
                    mask.extend_from_slice(self.central.inliers());
                    self.mask = mask;
                }
            } else {
                mask.clear();
                mask.extend_from_slice(self.central.inliers());
                self.mask = mask;
            }
        }
        Ok(motion)
    }
}

/// Generalized refinement with inlier re-classification: LM with the true
/// camera offsets on `mask`, then the inliers are re-chosen with the
/// generalized error at `threshold_rad` and the fit repeated, up to `rounds`
/// times or until the inlier set stops changing. The central RANSAC chose
/// its inliers under the sphere model, whose bias grows as d_r/T falls; the
/// generalized model has no such bias, so its own inlier set is better.
/// `mask` is updated in place to the final inliers.
pub fn refine_generalized_reclassify(
    pose0: &RelPose,
    rays: &RayPairs,
    mask: &mut [bool],
    threshold_rad: f64,
    rounds: usize,
    opts: &GeneralizedRefineOptions,
) -> Result<GeneralizedEstimate, EstimateError> {
    let thr_sq = threshold_sq(threshold_rad);
    let mut est = refine_generalized(pose0, rays, Some(mask), opts)?;
    let later = GeneralizedRefineOptions {
        init_translation: false,
        ..*opts
    };
    for round in 1..rounds.max(1) {
        // The first re-classifications are looser: the sphere model's bias
        // may have rejected good points that the generalized fit explains.
        let widen = (rounds - round).min(2) as f64;
        let round_thr_sq = thr_sq * (1.0 + widen) * (1.0 + widen);
        let mut changed = 0usize;
        let mut count = 0usize;
        for (i, (b_1, b_2)) in rays.b_1().iter().zip(rays.b_2()).enumerate() {
            let Some(c) = rays.centres().get(usize::from(rays.cam_idx()[i])) else {
                continue;
            };
            let inlier = generalized_error_sq(&est.pose, b_1, c, b_2, c) <= round_thr_sq;
            changed += usize::from(inlier != mask[i]);
            count += usize::from(inlier);
            mask[i] = inlier;
        }
        if (changed == 0 && widen == 0.0) || count < 6 {
            break;
        }
        est = refine_generalized(&est.pose, rays, Some(mask), &later)?;
    }
    Ok(est)
}
