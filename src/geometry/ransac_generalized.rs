//! The generalized (multi-camera) robust relative-pose estimator on the
//! [`RansacEngine`](crate::geometry::ransac::RansacEngine): the metric
//! 17-point baseline.
//!
//! `gen_relpose_17pt` hypotheses (metric `t`), scored with the generalized
//! angular error (same units and threshold as the central one), LO and final
//! refinement with `refine_generalized` (6 dof, several starts, see
//! [`GeneralizedVerifier`]).
//!
//! Measured (hallway bench, 900 correspondences, 20% outliers, 1 px):
//! - generalized 17-point baseline: 40-100 ms (17-point samples need
//!   ~500-1000 iterations at 80% inliers), 0.070 deg, direction 1.6 deg.

use nalgebra::Vector3;

use crate::geometry::epipolar_error::generalized_error_sq;
use crate::geometry::gen_relpose_17pt::{self, gen_relpose_17pt};
use crate::geometry::ransac::{MinimalSolver, RansacEngine, RansacOptions, Verifier};
use crate::geometry::ray_pairs::{RayPairs, RayPairsBuf};
use crate::geometry::refine_central::{refine_central, CentralRefineOptions};
use crate::geometry::refine_generalized::{
    refine_generalized, GeneralizedEstimate, GeneralizedRefineOptions,
};
use crate::geometry::robust_loss::RobustLoss;
use crate::geometry::{bearing_is_valid, EstimateError, RelPose};

/// The centre of the compacted correspondence `i` (valid by construction:
/// the estimator keeps only correspondences whose camera has a finite
/// centre).
#[inline]
fn centre(data: &RayPairsBuf, i: usize) -> Vector3<f64> {
    data.view().centre(i).unwrap_or_else(Vector3::zeros)
}

/// 17-point hypotheses on the compacted correspondences.
#[derive(Debug, Clone, Copy, Default)]
pub struct SeventeenPointSolver;

impl MinimalSolver for SeventeenPointSolver {
    type Data = RayPairsBuf;
    const SAMPLE_SIZE: usize = gen_relpose_17pt::SAMPLE_SIZE;
    const MAX_SOLUTIONS: usize = gen_relpose_17pt::MAX_SOLUTIONS;

    fn solve(&mut self, sample: &[usize], data: &RayPairsBuf, out: &mut [RelPose]) -> usize {
        let rays = data.view();
        const K: usize = gen_relpose_17pt::SAMPLE_SIZE;
        let mut b_1 = [Vector3::zeros(); K];
        let mut b_2 = [Vector3::zeros(); K];
        let mut c = [Vector3::zeros(); K];
        for (j, &i) in sample.iter().take(K).enumerate() {
            b_1[j] = rays.b_1()[i];
            b_2[j] = rays.b_2()[i];
            c[j] = centre(data, i);
        }
        let mut sols = [RelPose::identity(); gen_relpose_17pt::MAX_SOLUTIONS];
        let n = gen_relpose_17pt(&b_1, &c, &b_2, &c, &mut sols).min(out.len());
        out[..n].copy_from_slice(&sols[..n]);
        n
    }
}

/// Generalized angular scoring and 6-dof refinement. Each refinement runs
/// the LM from up to four starts and keeps the cheapest result: the model,
/// and a central warm start (the model's rotation and direction refined
/// with the spherical model, `refine_central`, on the same inliers), each
/// with its own scale and with the scale re-estimated
/// (`scale_given_direction`).
///
/// Measured on the hallway bench (1 px, 20% outliers, 50 frames, median
/// rotation error): LM from the 17-point hypotheses alone 0.118 deg, with
/// the warm start 0.070 deg (the generalized cost has local minima along
/// the barely observable scale). Tried and dropped: a non-minimal linear
/// 17-point refit on ~700 inliers (0.4-1.6 deg: the eight traceless-`R`
/// unknowns have tiny coefficients and soak up noise), a nearly central
/// start (scale 1000 m) left to the 6-dof LM, and a Cartesian translation
/// (flips sign).
#[derive(Debug, Clone)]
pub struct GeneralizedVerifier {
    pub loss: RobustLoss,
    /// Use start (b) (see the type doc).
    pub central_warm_start: bool,
    last: Option<GeneralizedEstimate>,
}

impl GeneralizedVerifier {
    pub fn new(loss: RobustLoss) -> Self {
        Self {
            loss,
            central_warm_start: true,
            last: None,
        }
    }
}

impl Verifier for GeneralizedVerifier {
    type Data = RayPairsBuf;

    fn len(&self, data: &RayPairsBuf) -> usize {
        data.len()
    }

    fn msac_cost(&mut self, data: &RayPairsBuf, model: &RelPose, thr_sq: f64, bail: f64) -> f64 {
        let rays = data.view();
        let mut total = 0.0;
        for i in 0..rays.len() {
            let c = centre(data, i);
            total +=
                generalized_error_sq(model, &rays.b_1()[i], &c, &rays.b_2()[i], &c).min(thr_sq);
            if i % 32 == 31 && total > bail {
                return total;
            }
        }
        total
    }

    fn inlier_mask(
        &mut self,
        data: &RayPairsBuf,
        model: &RelPose,
        thr_sq: f64,
        mask: &mut Vec<bool>,
    ) -> usize {
        let rays = data.view();
        mask.clear();
        let mut count = 0;
        for i in 0..rays.len() {
            let c = centre(data, i);
            let m = generalized_error_sq(model, &rays.b_1()[i], &c, &rays.b_2()[i], &c) <= thr_sq;
            mask.push(m);
            count += usize::from(m);
        }
        count
    }

    fn refine(
        &mut self,
        data: &RayPairsBuf,
        model: &RelPose,
        mask: &[bool],
        max_iterations: usize,
    ) -> Option<RelPose> {
        let rays = data.view();
        let mut best: Option<GeneralizedEstimate> = None;
        let warm = if self.central_warm_start {
            let opts = CentralRefineOptions {
                loss: self.loss,
                max_iterations,
                function_tolerance: GENERALIZED_FUNCTION_TOLERANCE,
                ..Default::default()
            };
            refine_central(model, rays.b_1(), rays.b_2(), Some(mask), &opts)
                .ok()
                .map(|r| r.pose)
        } else {
            None
        };
        // Each start with its own scale and with the scale re-estimated.
        let starts = std::iter::once(*model).chain(warm);
        for (start, init_translation) in starts.flat_map(|p| [(p, false), (p, true)]) {
            let opts = GeneralizedRefineOptions {
                loss: self.loss,
                max_iterations,
                function_tolerance: GENERALIZED_FUNCTION_TOLERANCE,
                init_translation,
                ..Default::default()
            };
            let Ok(r) = refine_generalized(&start, &rays, Some(mask), &opts) else {
                continue;
            };
            if best.as_ref().is_none_or(|b| r.cost < b.cost) {
                best = Some(r);
            }
        }
        let r = best?;
        self.last = Some(r);
        Some(r.pose)
    }
}

/// Result of [`GeneralizedRelposeEstimator::estimate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeneralizedRansacEstimate {
    /// Final refinement (metric pose, unit-direction pose, information).
    pub refined: GeneralizedEstimate,
    pub num_inliers: usize,
    pub iterations: usize,
    /// MSAC cost of the pose (radians^2).
    pub cost: f64,
    pub num_skipped: usize,
}

/// Relative cost decrease at which the generalized refinements stop: the
/// scale valley is so flat that 1e-7 stopped the LM far from the optimum.
const GENERALIZED_FUNCTION_TOLERANCE: f64 = 1e-12;

/// Final LM iterations of the generalized estimator at least (measured: 10
/// left the rotation 0.1-0.2 deg short of the optimum in half the frames).
pub const GENERALIZED_FINAL_ITERATIONS: usize = 50;

/// Final refine / re-classify rounds of the generalized estimator (its
/// final inlier set moves more than the central one's).
pub const GENERALIZED_FINAL_ROUNDS: usize = 5;

/// The `generalized` baseline: 17-point RANSAC + generalized refinement.
#[derive(Debug, Clone)]
pub struct GeneralizedRelposeEstimator {
    opts: RansacOptions,
    /// The options' validation (`RansacOptions::validate`), returned by
    /// every estimate when it failed.
    options_ok: Result<(), EstimateError>,
    engine: RansacEngine,
    data: RayPairsBuf,
    index: Vec<usize>,
    inliers: Vec<bool>,
    verifier: GeneralizedVerifier,
}

impl GeneralizedRelposeEstimator {
    /// Options out of range (`RansacOptions::validate`) are not replaced:
    /// every estimate then returns that error, naming the field.
    pub fn new(opts: RansacOptions) -> Self {
        Self {
            opts,
            options_ok: opts.validate(),
            engine: RansacEngine::new(),
            data: RayPairsBuf::default(),
            index: Vec::new(),
            inliers: Vec::new(),
            verifier: GeneralizedVerifier::new(opts.loss),
        }
    }

    /// Inlier mask of the last successful estimate, indexed like its input.
    /// Enables or disables the central warm start of the refinements
    /// ([`GeneralizedVerifier`]; on by default).
    pub fn set_central_warm_start(&mut self, on: bool) {
        self.verifier.central_warm_start = on;
    }

    pub fn inliers(&self) -> &[bool] {
        &self.inliers
    }

    /// Robust metric relative pose from `rays` (correspondence `i` seen by
    /// camera `cam_idx[i]`, centres in the rig frame, metres); invalid
    /// bearings, out-of-range camera indices and non-finite centres are
    /// skipped and counted.
    pub fn estimate(
        &mut self,
        rays: &RayPairs,
    ) -> Result<GeneralizedRansacEstimate, EstimateError> {
        self.inliers.clear();
        self.options_ok.clone()?;
        self.data.reset(rays.centres());
        self.index.clear();
        for (i, ((p, q), &k)) in rays
            .b_1()
            .iter()
            .zip(rays.b_2())
            .zip(rays.cam_idx())
            .enumerate()
        {
            if bearing_is_valid(p) && bearing_is_valid(q) && rays.centre(i).is_some() {
                self.data.push(p.normalize(), q.normalize(), k);
                self.index.push(i);
            }
        }
        let num_skipped = rays.len() - self.data.len();
        let n = self.data.len();
        let k = SeventeenPointSolver::SAMPLE_SIZE;
        if n < k {
            return Err(EstimateError::TooFewPoints { got: n, need: k });
        }
        let mut params = self.opts.engine_params();
        // The weakly observable scale makes the LM slow in its valley.
        params.final_iterations = params.final_iterations.max(GENERALIZED_FINAL_ITERATIONS);
        params.final_rounds = GENERALIZED_FINAL_ROUNDS;
        let need = self.opts.consensus_needed(n, k);
        let outcome = self.engine.run(
            &params,
            &mut SeventeenPointSolver,
            &mut self.verifier,
            &self.data,
        );
        let Some(o) = outcome.filter(|o| o.num_inliers >= need) else {
            return Err(EstimateError::NoConsensus {
                inliers: outcome.map_or(0, |o| o.num_inliers),
                need,
            });
        };
        let refined = match self.verifier.last {
            Some(r) if r.pose == o.model => r,
            _ => {
                let opts = GeneralizedRefineOptions {
                    loss: self.opts.loss,
                    max_iterations: 0,
                    init_translation: false,
                    ..Default::default()
                };
                refine_generalized(
                    &o.model,
                    &self.data.view(),
                    Some(self.engine.best_mask()),
                    &opts,
                )?
            }
        };
        self.inliers.resize(rays.len(), false);
        for (&i, &m) in self.index.iter().zip(self.engine.best_mask()) {
            self.inliers[i] = m;
        }
        Ok(GeneralizedRansacEstimate {
            refined,
            num_inliers: o.num_inliers,
            iterations: o.iterations,
            cost: o.cost,
            num_skipped,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::refine_generalized::tests::rot_err_deg;
    use crate::geometry::test_support::{centres, random_motion, scene, SceneParams};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn generalized_17pt_ransac_recovers_metric_motion() {
        let mut rng = ChaCha8Rng::seed_from_u64(45);
        let opts = RansacOptions {
            max_iterations: 2000,
            ..Default::default()
        };
        let mut est = GeneralizedRelposeEstimator::new(opts);
        let cs = centres();
        // Noise-free: exact metric motion.
        let truth = random_motion(&mut rng);
        let p = SceneParams {
            noise_px: 0.0,
            ..Default::default()
        };
        let s = scene(&mut rng, truth, &p);
        let r = est
            .estimate(&RayPairs::new(&s.b_1, &s.b_2, &s.cam, &cs).unwrap())
            .unwrap();
        assert!(
            rot_err_deg(&r.refined.pose.rotation, &truth.rotation) < 1e-6,
            "{r:?}"
        );
        assert!((r.refined.pose.translation - truth.translation).norm() < 1e-5);
        // 20% outliers and 1 px noise.
        let p = SceneParams {
            outlier_ratio: 0.2,
            ..Default::default()
        };
        let s = scene(&mut rng, truth, &p);
        let r = est
            .estimate(&RayPairs::new(&s.b_1, &s.b_2, &s.cam, &cs).unwrap())
            .unwrap();
        assert!(r.refined.pose.rotation_error_deg(&truth) < 0.2, "{r:?}");
        assert!(r.refined.pose_unit.translation_dir_error_deg(&s.truth) < 5.0);
        let false_in = est
            .inliers()
            .iter()
            .zip(&s.outlier)
            .filter(|(m, o)| **m && **o)
            .count();
        assert!(false_in <= 6);
        // Degenerate inputs.
        assert!(matches!(
            RayPairs::new(&s.b_1, &s.b_2, &s.cam[..5], &cs),
            Err(EstimateError::LengthMismatch { .. })
        ));
        assert!(matches!(
            est.estimate(&RayPairs::new(&s.b_1[..10], &s.b_2[..10], &s.cam[..10], &cs).unwrap()),
            Err(EstimateError::TooFewPoints { .. })
        ));
        let bad_cam = vec![9u8; s.cam.len()];
        assert!(matches!(
            est.estimate(&RayPairs::new(&s.b_1, &s.b_2, &bad_cam, &cs).unwrap()),
            Err(EstimateError::TooFewPoints { got: 0, .. })
        ));
    }
}
