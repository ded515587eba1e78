//! The central (spherical) robust relative-pose estimator on the
//! [`RansacEngine`](crate::geometry::ransac::RansacEngine).
//!
//! # Central estimator ([`CentralRelposeEstimator`])
//! Hypotheses from `relpose_5pt` (unit translation, cheirality-checked),
//! error [`EpipolarError`] (angular by default, see `epipolar_error` for why
//! the paper's error is worse on a sphere), refinement `refine_central`.
//! Invalid correspondences (non-finite or zero bearings) are **skipped and
//! counted** (`num_skipped`), not an error; [`CentralRelposeEstimator::inliers`]
//! is indexed like the caller's input (skipped ones are `false`).
//!
//! **Pure rotation.** When `t = 0` every translation explains the data and
//! the five-point hypotheses fail cheirality or have an arbitrary `t`. After
//! the essential estimate, a rotation-only fit (Kabsch on the inliers) is
//! scored with `|b_2 - R b_1|^2 <= thr^2`; if it explains at least
//! `pure_rotation_ratio` times as many correspondences as the essential
//! model *and* Torr's GRIC prefers it (see [`gric_prefers_rotation`]: a
//! count alone flags slow forward flight, whose parallax is below the
//! threshold for most points), the result is flagged `pure_rotation`, the rotation-only `R` is
//! kept and the translation is set to zero (unobservable). If the essential
//! RANSAC finds no consensus at all, a 2-point rotation-only RANSAC is tried
//! before returning `NoConsensus`.
//!
//!
//! # Measured (hallway bench, 900 correspondences, 20% outliers, 1 px,
//! single thread, this 2-core machine under load from other jobs)
//! - central, angular: median 0.48 ms per estimate (criterion mean 0.60
//!   ms), rotation error 0.056 deg, translation direction 0.99 deg, no
//!   allocation after the first call; the paper's error: 0.85 ms, 0.073 deg.
//!   Time split (instruction counts): LM ~55%, five-point ~20%, scoring ~15%.
//! - central followed by `refine_generalized` on its inliers: 0.047 deg,
//!   direction 0.75 deg.
//! - a single camera (300 correspondences) for comparison: ~0.40 deg.

use nalgebra::{SMatrix, Vector3};

use crate::geometry::epipolar_error::{
    angular_error_sq_rt, mask_from_errors, BearingSoa, EpipolarError,
};
use crate::geometry::essential::essential_from_motion;
use crate::geometry::ransac::{MinimalSolver, RansacEngine, RansacOptions, Verifier};
use crate::geometry::refine_central::{
    fit_rotation_only, information_at_reversed_translation, refine_central, CentralRefineOptions,
    CentralRefinement,
};
use crate::geometry::relpose_5pt::{self, relpose_5pt};
use crate::geometry::robust_loss::RobustLoss;
use crate::geometry::triangulate::triangulate_depths;
use crate::geometry::{bearing_is_valid, EstimateError, RelPose};

/// Five-point hypotheses on [`BearingSoa`] data.
#[derive(Debug, Clone)]
pub struct FivePointSolver {
    sols: [RelPose; relpose_5pt::MAX_SOLUTIONS],
}

impl Default for FivePointSolver {
    fn default() -> Self {
        Self {
            sols: [RelPose::identity(); relpose_5pt::MAX_SOLUTIONS],
        }
    }
}

impl MinimalSolver for FivePointSolver {
    type Data = BearingSoa;
    const SAMPLE_SIZE: usize = 5;
    const MAX_SOLUTIONS: usize = relpose_5pt::MAX_SOLUTIONS;

    fn solve(&mut self, sample: &[usize], data: &BearingSoa, out: &mut [RelPose]) -> usize {
        let mut b_1 = [Vector3::zeros(); 5];
        let mut b_2 = [Vector3::zeros(); 5];
        for (j, &i) in sample.iter().take(5).enumerate() {
            b_1[j] = data.b_1()[i];
            b_2[j] = data.b_2()[i];
        }
        let n = relpose_5pt(&b_1, &b_2, &mut self.sols).min(out.len());
        out[..n].copy_from_slice(&self.sols[..n]);
        n
    }
}

/// Central scoring (epipolar error on `E`) and LM refinement. Keeps the
/// errors of the last complete scoring (the inlier mask of a new best model
/// then costs no second pass) and the last refinement (for the information
/// matrix).
#[derive(Debug, Clone)]
pub struct CentralVerifier {
    pub error: EpipolarError,
    pub loss: RobustLoss,
    errs: Vec<f64>,
    errs_of: Option<(RelPose, f64)>,
    last: Option<CentralRefinement>,
}

/// Relative cost decrease at which the RANSAC-internal refinements stop
/// (the remaining pose change is ~1e-3 of the noise; refine_central doc).
const REFINE_FUNCTION_TOLERANCE: f64 = 1e-7;

impl CentralVerifier {
    pub fn new(error: EpipolarError, loss: RobustLoss) -> Self {
        Self {
            error,
            loss,
            errs: Vec::new(),
            errs_of: None,
            last: None,
        }
    }

    /// The last successful refinement.
    pub fn last_refinement(&self) -> Option<&CentralRefinement> {
        self.last.as_ref()
    }
}

impl Verifier for CentralVerifier {
    type Data = BearingSoa;

    fn len(&self, data: &BearingSoa) -> usize {
        data.len()
    }

    fn msac_cost(&mut self, data: &BearingSoa, model: &RelPose, thr_sq: f64, bail: f64) -> f64 {
        let e = essential_from_motion(model);
        let (cost, complete) = data.msac_cost_keep(&e, self.error, thr_sq, bail, &mut self.errs);
        self.errs_of = complete.then_some((*model, thr_sq));
        cost
    }

    fn inlier_mask(
        &mut self,
        data: &BearingSoa,
        model: &RelPose,
        thr_sq: f64,
        mask: &mut Vec<bool>,
    ) -> usize {
        if self.errs_of == Some((*model, thr_sq)) && self.errs.len() == data.len() {
            return mask_from_errors(&self.errs, thr_sq, mask);
        }
        data.inlier_mask(&essential_from_motion(model), self.error, thr_sq, mask)
    }

    fn refine(
        &mut self,
        data: &BearingSoa,
        model: &RelPose,
        mask: &[bool],
        max_iterations: usize,
    ) -> Option<RelPose> {
        let opts = CentralRefineOptions {
            error: self.error,
            loss: self.loss,
            max_iterations,
            function_tolerance: REFINE_FUNCTION_TOLERANCE,
            ..Default::default()
        };
        let r = refine_central(model, data.b_1(), data.b_2(), Some(mask), &opts).ok()?;
        self.last = Some(r);
        Some(r.pose)
    }
}

/// Two-point rotation-only hypotheses (`t = 0`).
#[derive(Debug, Clone, Copy, Default)]
pub struct RotationOnlySolver;

impl MinimalSolver for RotationOnlySolver {
    type Data = BearingSoa;
    const SAMPLE_SIZE: usize = 2;
    const MAX_SOLUTIONS: usize = 1;

    fn solve(&mut self, sample: &[usize], data: &BearingSoa, out: &mut [RelPose]) -> usize {
        let (Some(&i), Some(&j)) = (sample.first(), sample.get(1)) else {
            return 0;
        };
        let b_1 = [data.b_1()[i], data.b_1()[j]];
        let b_2 = [data.b_2()[i], data.b_2()[j]];
        match (fit_rotation_only(&b_1, &b_2, None), out.first_mut()) {
            (Some(r), Some(o)) => {
                *o = RelPose {
                    rotation: r,
                    translation: Vector3::zeros(),
                };
                1
            }
            _ => 0,
        }
    }
}

/// Rotation-only scoring `|b_2 - R b_1|^2` and Kabsch refit.
#[derive(Debug, Clone, Copy, Default)]
pub struct RotationOnlyVerifier;

impl Verifier for RotationOnlyVerifier {
    type Data = BearingSoa;

    fn len(&self, data: &BearingSoa) -> usize {
        data.len()
    }

    fn msac_cost(&mut self, data: &BearingSoa, model: &RelPose, thr_sq: f64, bail: f64) -> f64 {
        let r = model.rotation.matrix();
        let mut total = 0.0;
        for (k, (p, q)) in data.b_1().iter().zip(data.b_2()).enumerate() {
            total += (q - r * p).norm_squared().min(thr_sq);
            if k % 32 == 31 && total > bail {
                return total;
            }
        }
        total
    }

    fn inlier_mask(
        &mut self,
        data: &BearingSoa,
        model: &RelPose,
        thr_sq: f64,
        mask: &mut Vec<bool>,
    ) -> usize {
        let r = model.rotation.matrix();
        mask.clear();
        mask.extend(
            data.b_1()
                .iter()
                .zip(data.b_2())
                .map(|(p, q)| (q - r * p).norm_squared() <= thr_sq),
        );
        mask.iter().filter(|&&m| m).count()
    }

    fn refine(
        &mut self,
        data: &BearingSoa,
        _model: &RelPose,
        mask: &[bool],
        _max_iterations: usize,
    ) -> Option<RelPose> {
        fit_rotation_only(data.b_1(), data.b_2(), Some(mask)).map(|rotation| RelPose {
            rotation,
            translation: Vector3::zeros(),
        })
    }
}

/// `pose` or `pose` with its translation reversed, whichever puts more of
/// the inliers in front of both views (positive triangulated depths). Both
/// share the essential matrix up to sign, so the refinement cannot tell them
/// apart; only cheirality can, and it is decided by all inliers.
pub fn majority_cheirality(pose: &RelPose, data: &BearingSoa, mask: &[bool]) -> RelPose {
    let flipped = RelPose {
        rotation: pose.rotation,
        translation: -pose.translation,
    };
    let (mut front, mut back) = (0usize, 0usize);
    for ((p, q), &m) in data.b_1().iter().zip(data.b_2()).zip(mask) {
        if !m {
            continue;
        }
        if let Some((l1, l2)) = triangulate_depths(pose, p, q) {
            if l1 > 0.0 && l2 > 0.0 {
                front += 1;
            } else if l1 < 0.0 && l2 < 0.0 {
                back += 1;
            }
        }
    }
    if back > front {
        flipped
    } else {
        *pose
    }
}

/// Model selection between the essential model and a pure rotation by
/// Torr's Geometric Robust Information Criterion (GRIC, 1998):
///
/// `GRIC = sum_i rho(e_i^2 / sigma^2) + lambda_1 d n + lambda_2 k`,
/// `rho(x) = min(x, lambda_3 (r - d))`, with data dimension `r = 4` (two
/// bearings' tangent planes), `lambda_1 = ln r`, `lambda_2 = ln(r n)`,
/// `lambda_3 = 2`. Essential: manifold dimension `d = 3`, `k = 5`
/// parameters, `e^2` the Sampson-like angular error (a quarter of the
/// symmetric angular error). Rotation: `d = 2`, `k = 3`,
/// `e^2 = |b_2 - R b_1|^2 / 2`. `sigma^2` is estimated from the essential
/// model's inlier residuals (median / 0.455, the chi-square(1) median).
/// Returns true when the rotation's GRIC is lower.
/// `sigma` is floored at a fiftieth of the inlier threshold (0.05 px for
/// 2.5 px): no feature is located better, and noise-free data would
/// otherwise make every tiny misfit count as an outlier.
/// `scratch` is reused between calls (no allocation once grown).
pub fn gric_prefers_rotation(
    data: &BearingSoa,
    ess: &RelPose,
    rot: &RelPose,
    ess_inliers: &[bool],
    threshold_rad: f64,
    scratch: &mut Vec<f64>,
) -> bool {
    let n = data.len();
    if n == 0 {
        return false;
    }
    let r_e = ess.rotation.matrix();
    let r_r = rot.rotation.matrix();
    let e_ess = |p: &Vector3<f64>, q: &Vector3<f64>| {
        angular_error_sq_rt(&(r_e * p), q, &ess.translation) * 0.25
    };
    scratch.clear();
    scratch.extend(
        data.b_1()
            .iter()
            .zip(data.b_2())
            .zip(ess_inliers.iter().chain(std::iter::repeat(&true)))
            .filter(|(_, &m)| m)
            .map(|((p, q), _)| e_ess(p, q)),
    );
    let inlier_errs = scratch;
    if inlier_errs.is_empty() {
        return false;
    }
    let mid = inlier_errs.len() / 2;
    let (_, med, _) = inlier_errs.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    let sigma_floor = threshold_rad / 50.0;
    let sigma_sq = (*med / 0.455).max(sigma_floor * sigma_floor).max(1e-20);
    let (mut g_e, mut g_r) = (0.0, 0.0);
    for (p, q) in data.b_1().iter().zip(data.b_2()) {
        g_e += (e_ess(p, q) / sigma_sq).min(2.0);
        g_r += ((q - r_r * p).norm_squared() * 0.5 / sigma_sq).min(4.0);
    }
    let nf = n as f64;
    let (l1, l2) = (4f64.ln(), (4.0 * nf).ln());
    g_e += l1 * 3.0 * nf + l2 * 5.0;
    g_r += l1 * 2.0 * nf + l2 * 3.0;
    g_r < g_e
}

/// Result of [`CentralRelposeEstimator::estimate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CentralEstimate {
    /// `R_2_1`, unit `t_2_1` (zero when `pure_rotation`).
    pub pose: RelPose,
    pub num_inliers: usize,
    /// RANSAC samples drawn (five-point, plus rotation-only if tried).
    pub iterations: usize,
    /// MSAC cost of `pose` over the valid correspondences (radians^2; for a
    /// pure rotation the rotation-only cost `sum min(|b_2 - R b_1|^2, thr^2)`).
    pub cost: f64,
    /// `J^T J / sigma^2` of the final refinement over `(d_rot, d_tdir)`
    /// (`refine_central` module doc: left rotation perturbation, tangent
    /// basis `refine_central::tangent_basis(t)`); zero if not refined.
    pub information: SMatrix<f64, 5, 5>,
    /// Translation unobservable (rotation-only model explains the data).
    pub pure_rotation: bool,
    /// Correspondences skipped as invalid (NaN, zero bearings).
    pub num_skipped: usize,
}

/// The central (spherical) relative-pose estimator; build once, reuse for
/// every frame set.
#[derive(Debug, Clone)]
pub struct CentralRelposeEstimator {
    opts: RansacOptions,
    /// The options' validation (`RansacOptions::validate`), returned by
    /// every estimate when it failed.
    options_ok: Result<(), EstimateError>,
    engine: RansacEngine,
    data: BearingSoa,
    index: Vec<usize>,
    inliers: Vec<bool>,
    rot_mask: Vec<bool>,
    gric_scratch: Vec<f64>,
    solver: FivePointSolver,
    verifier: CentralVerifier,
}

impl CentralRelposeEstimator {
    /// Options out of range (`RansacOptions::validate`) are not replaced:
    /// every estimate then returns that error, naming the field.
    pub fn new(opts: RansacOptions) -> Self {
        Self {
            opts,
            options_ok: opts.validate(),
            engine: RansacEngine::new(),
            data: BearingSoa::with_capacity(1024),
            index: Vec::with_capacity(1024),
            inliers: Vec::with_capacity(1024),
            rot_mask: Vec::with_capacity(1024),
            gric_scratch: Vec::with_capacity(1024),
            solver: FivePointSolver::default(),
            verifier: CentralVerifier::new(opts.error, opts.loss),
        }
    }

    pub fn options(&self) -> &RansacOptions {
        &self.opts
    }

    /// Inlier mask of the last successful estimate, indexed like its input.
    pub fn inliers(&self) -> &[bool] {
        &self.inliers
    }

    /// Robust relative pose from bearing correspondences `b_1[i] <-> b_2[i]`
    /// (rig frame, any direction; normalised here).
    ///
    /// Errors: `LengthMismatch`; `TooFewPoints` when fewer than 5 valid
    /// correspondences remain; `NoConsensus` when neither the essential nor
    /// the rotation-only model reaches the consensus size.
    pub fn estimate(
        &mut self,
        b_1: &[Vector3<f64>],
        b_2: &[Vector3<f64>],
    ) -> Result<CentralEstimate, EstimateError> {
        self.inliers.clear();
        self.options_ok.clone()?;
        if b_1.len() != b_2.len() {
            return Err(EstimateError::LengthMismatch {
                len_1: b_1.len(),
                len_2: b_2.len(),
            });
        }
        self.data.clear();
        self.index.clear();
        for (i, (p, q)) in b_1.iter().zip(b_2).enumerate() {
            if bearing_is_valid(p) && bearing_is_valid(q) {
                self.data.push(p.normalize(), q.normalize());
                self.index.push(i);
            }
        }
        let num_skipped = b_1.len() - self.data.len();
        let n = self.data.len();
        if n < FivePointSolver::SAMPLE_SIZE {
            return Err(EstimateError::TooFewPoints { got: n, need: 5 });
        }
        let params = self.opts.engine_params();
        let need = self.opts.consensus_needed(n, FivePointSolver::SAMPLE_SIZE);
        self.verifier.last = None;
        let outcome = self
            .engine
            .run(&params, &mut self.solver, &mut self.verifier, &self.data);
        let (found, iterations) = match outcome {
            Some(o) => (o.num_inliers, o.iterations),
            None => (0, params.max_iterations),
        };
        let ess = outcome.filter(|o| o.num_inliers >= need);

        let Some(ess) = ess else {
            // No essential consensus: a pure rotation? (The five-point
            // hypotheses fail cheirality when t = 0.)
            let mut rp = params;
            rp.max_lo_runs = 1;
            let rot = self
                .engine
                .run(
                    &rp,
                    &mut RotationOnlySolver,
                    &mut RotationOnlyVerifier,
                    &self.data,
                )
                .filter(|o| o.num_inliers >= need);
            let Some(rot) = rot else {
                return Err(EstimateError::NoConsensus {
                    inliers: found,
                    need,
                });
            };
            self.write_inliers(b_1.len(), false);
            return Ok(CentralEstimate {
                pose: rot.model,
                num_inliers: rot.num_inliers,
                iterations: iterations + rot.iterations,
                cost: rot.cost,
                information: SMatrix::zeros(),
                pure_rotation: true,
                num_skipped,
            });
        };

        // Pure-rotation check against a rotation-only fit of the inliers.
        let thr_sq = params.thr_sq;
        // The translation's sign comes from the minimal sample's cheirality;
        // with a short baseline that sample can vote wrong, so all inliers vote.
        let mut pose = majority_cheirality(&ess.model, &self.data, self.engine.best_mask());
        let mut num_inliers = ess.num_inliers;
        let mut cost = ess.cost;
        let mut pure_rotation = false;
        if let Some(r_rot) = fit_rotation_only(
            self.data.b_1(),
            self.data.b_2(),
            Some(self.engine.best_mask()),
        ) {
            let mut rot_model = RelPose {
                rotation: r_rot,
                translation: Vector3::zeros(),
            };
            let mut rv = RotationOnlyVerifier;
            // The essential inliers may include points that only an arbitrary
            // translation explains: refit the rotation on its own inliers.
            let mut n_rot = rv.inlier_mask(&self.data, &rot_model, thr_sq, &mut self.rot_mask);
            if n_rot >= 2 {
                if let Some(r) = rv.refine(&self.data, &rot_model, &self.rot_mask, 0) {
                    rot_model = r;
                    n_rot = rv.inlier_mask(&self.data, &rot_model, thr_sq, &mut self.rot_mask);
                }
            }
            if n_rot as f64 >= self.opts.pure_rotation_ratio * ess.num_inliers as f64
                && n_rot >= need
                && gric_prefers_rotation(
                    &self.data,
                    &ess.model,
                    &rot_model,
                    self.engine.best_mask(),
                    self.opts.threshold_rad,
                    &mut self.gric_scratch,
                )
            {
                pure_rotation = true;
                let refit = rot_model;
                num_inliers = rv.inlier_mask(&self.data, &refit, thr_sq, &mut self.rot_mask);
                cost = rv.msac_cost(&self.data, &refit, thr_sq, f64::INFINITY);
                pose = refit;
            }
        }
        let information = match self.verifier.last_refinement() {
            Some(r) if r.pose == ess.model => r.information(),
            _ => {
                let opts = CentralRefineOptions {
                    error: self.opts.error,
                    loss: self.opts.loss,
                    max_iterations: 0,
                    ..Default::default()
                };
                refine_central(
                    &ess.model,
                    self.data.b_1(),
                    self.data.b_2(),
                    Some(self.engine.best_mask()),
                    &opts,
                )
                .map(|r| r.information())
                .unwrap_or_else(|_| SMatrix::zeros())
            }
        };
        // The information was taken at the refined model; if the inliers'
        // cheirality reversed its translation, express it in the tangent
        // basis of the published translation (the covariance belongs to
        // the pose it is published with).
        let information = if !pure_rotation && pose.translation == -ess.model.translation {
            information_at_reversed_translation(&information, &ess.model.translation)
        } else {
            information
        };
        if pure_rotation {
            self.write_inliers(b_1.len(), true);
        } else {
            self.write_inliers(b_1.len(), false);
        }
        Ok(CentralEstimate {
            pose,
            num_inliers,
            iterations,
            cost,
            information,
            pure_rotation,
            num_skipped,
        })
    }

    /// Scatters the compacted mask into `inliers` (caller's indexing).
    fn write_inliers(&mut self, len: usize, from_rotation: bool) {
        self.inliers.clear();
        self.inliers.resize(len, false);
        let mask = if from_rotation {
            &self.rot_mask[..]
        } else {
            self.engine.best_mask()
        };
        for (&i, &m) in self.index.iter().zip(mask) {
            self.inliers[i] = m;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::refine_generalized::tests::rot_err_deg;
    use crate::geometry::test_support::{median, random_motion, scene, unit, SceneParams};
    use nalgebra::Rotation3;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn central_noise_free_exact_on_spherical_rig() {
        let mut rng = ChaCha8Rng::seed_from_u64(40);
        let mut est = CentralRelposeEstimator::new(RansacOptions::default());
        for _ in 0..5 {
            let truth = random_motion(&mut rng);
            let p = SceneParams {
                noise_px: 0.0,
                spherical_rig: true,
                ..Default::default()
            };
            let s = scene(&mut rng, truth, &p);
            let r = est.estimate(&s.b_1, &s.b_2).unwrap();
            assert!(
                rot_err_deg(&r.pose.rotation, &s.truth.rotation) < 1e-6,
                "{r:?}"
            );
            assert!(r.pose.translation_dir_error_deg(&s.truth) < 1e-5);
            assert_eq!(r.num_inliers, 300);
            assert!(!r.pure_rotation);
        }
    }

    #[test]
    fn central_outliers_recovered_with_noise() {
        let mut rng = ChaCha8Rng::seed_from_u64(41);
        let mut est = CentralRelposeEstimator::new(RansacOptions::default());
        let mut rot = Vec::new();
        let mut tdir = Vec::new();
        for _ in 0..10 {
            let truth = random_motion(&mut rng);
            let p = SceneParams {
                outlier_ratio: 0.2,
                ..Default::default()
            };
            let s = scene(&mut rng, truth, &p);
            let r = est.estimate(&s.b_1, &s.b_2).unwrap();
            rot.push(r.pose.rotation_error_deg(&s.truth));
            tdir.push(r.pose.translation_dir_error_deg(&s.truth));
            // Outliers classified: few false inliers, most inliers found.
            let mask = est.inliers();
            let false_in = mask
                .iter()
                .zip(&s.outlier)
                .filter(|(m, o)| **m && **o)
                .count();
            let true_in = mask
                .iter()
                .zip(&s.outlier)
                .filter(|(m, o)| **m && !**o)
                .count();
            let n_good = s.outlier.iter().filter(|o| !**o).count();
            assert!(false_in <= 6, "{false_in} outliers accepted");
            assert!(
                true_in as f64 > 0.8 * n_good as f64,
                "{true_in} of {n_good}"
            );
            assert!(r.information.cholesky().is_some());
        }
        assert!(median(&mut rot) < 0.15, "rotation {rot:?}");
        assert!(median(&mut tdir) < 3.0, "direction {tdir:?}");
    }

    /// The paper's error against the angular one at 1 px (module doc of
    /// `epipolar_error`): on the side camera alone (bearings near z = 0)
    /// and on the whole rig, same scenes for both. Prints the medians
    /// (`--nocapture`).
    #[test]
    fn angular_error_beats_paper_error_on_sideways_bearings() {
        let mut rng = ChaCha8Rng::seed_from_u64(46);
        let trials = 40;
        let mut med = Vec::new();
        let mut est_a = CentralRelposeEstimator::new(RansacOptions::default());
        let mut est_p = CentralRelposeEstimator::new(
            RansacOptions::default().with_error(EpipolarError::PaperGeometric),
        );
        for (name, range) in [("side camera", 100..200), ("three cameras", 0..300)] {
            let mut errs = [Vec::new(), Vec::new()];
            for _ in 0..trials {
                let truth = random_motion(&mut rng);
                let s = scene(
                    &mut rng,
                    truth,
                    &SceneParams {
                        outlier_ratio: 0.2,
                        ..Default::default()
                    },
                );
                for (k, est) in [&mut est_a, &mut est_p].into_iter().enumerate() {
                    let e = match est.estimate(&s.b_1[range.clone()], &s.b_2[range.clone()]) {
                        Ok(r) => rot_err_deg(&r.pose.rotation, &s.truth.rotation),
                        Err(_) => 180.0,
                    };
                    errs[k].push(e);
                }
            }
            let wins = errs[0].iter().zip(&errs[1]).filter(|(a, p)| a < p).count();
            let (a, p) = (median(&mut errs[0]), median(&mut errs[1]));
            println!("{name}: median rotation error angular {a:.4} deg, paper {p:.4} deg, angular better in {wins}/{trials}");
            med.push((a, p, wins));
        }
        assert!(
            med[0].0 < med[0].1 && med[0].2 > trials / 2,
            "side camera: {:?}",
            med[0]
        );
        assert!(med[1].0 < med[1].1, "three cameras: {:?}", med[1]);
    }

    #[test]
    fn central_is_deterministic() {
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let truth = random_motion(&mut rng);
        let s = scene(
            &mut rng,
            truth,
            &SceneParams {
                outlier_ratio: 0.2,
                ..Default::default()
            },
        );
        let mut a = CentralRelposeEstimator::new(RansacOptions::default());
        let mut b = CentralRelposeEstimator::new(RansacOptions::default());
        let ra = a.estimate(&s.b_1, &s.b_2).unwrap();
        // Same estimator twice and a fresh one agree exactly.
        let ra2 = a.estimate(&s.b_1, &s.b_2).unwrap();
        let rb = b.estimate(&s.b_1, &s.b_2).unwrap();
        assert_eq!(ra, ra2);
        assert_eq!(ra, rb);
        assert_eq!(a.inliers(), b.inliers());
    }

    #[test]
    fn central_degenerate_inputs() {
        let mut rng = ChaCha8Rng::seed_from_u64(43);
        let mut est = CentralRelposeEstimator::new(RansacOptions::default());
        let truth = random_motion(&mut rng);
        let s = scene(&mut rng, truth, &SceneParams::default());
        assert!(matches!(
            est.estimate(&s.b_1, &s.b_2[..10]),
            Err(EstimateError::LengthMismatch {
                len_1: 300,
                len_2: 10
            })
        ));
        assert!(matches!(
            est.estimate(&s.b_1[..4], &s.b_2[..4]),
            Err(EstimateError::TooFewPoints { got: 4, need: 5 })
        ));
        assert!(matches!(
            est.estimate(&[], &[]),
            Err(EstimateError::TooFewPoints { got: 0, .. })
        ));
        // NaN and zero bearings are skipped and counted.
        let mut b_1 = s.b_1.clone();
        b_1[3] = Vector3::new(f64::NAN, 0.0, 1.0);
        b_1[7] = Vector3::zeros();
        let r = est.estimate(&b_1, &s.b_2).unwrap();
        assert_eq!(r.num_skipped, 2);
        assert!(!est.inliers()[3] && !est.inliers()[7]);
        assert_eq!(est.inliers().len(), 300);
        let all_nan = vec![Vector3::new(f64::NAN, f64::NAN, f64::NAN); 50];
        assert!(matches!(
            est.estimate(&all_nan, &all_nan),
            Err(EstimateError::TooFewPoints { got: 0, .. })
        ));
        // All outliers: no consensus.
        let b_2: Vec<_> = (0..300).map(|_| unit(&mut rng)).collect();
        assert!(matches!(
            est.estimate(&s.b_1, &b_2),
            Err(EstimateError::NoConsensus { .. })
        ));
        // Identical correspondences (a single point repeated): no panic.
        let same_1 = vec![s.b_1[0]; 50];
        let same_2 = vec![s.b_2[0]; 50];
        let _ = est.estimate(&same_1, &same_2);
    }

    #[test]
    fn central_pure_rotation_flagged() {
        let mut rng = ChaCha8Rng::seed_from_u64(44);
        let mut est = CentralRelposeEstimator::new(RansacOptions::default());
        for noise_px in [0.0, 1.0] {
            let truth = RelPose {
                rotation: Rotation3::from_scaled_axis(unit(&mut rng) * 0.1),
                translation: Vector3::zeros(),
            };
            let p = SceneParams {
                noise_px,
                outlier_ratio: 0.2,
                spherical_rig: true,
                ..Default::default()
            };
            let s = scene(&mut rng, truth, &p);
            let r = est.estimate(&s.b_1, &s.b_2).unwrap();
            assert!(r.pure_rotation, "noise {noise_px}: {r:?}");
            assert_eq!(r.pose.translation, Vector3::zeros());
            let err = rot_err_deg(&r.pose.rotation, &truth.rotation);
            assert!(err < 0.05, "noise {noise_px}: {err} {r:?}");
        }
        // A normal motion is not flagged.
        let truth = random_motion(&mut rng);
        let s = scene(&mut rng, truth, &SceneParams::default());
        assert!(!est.estimate(&s.b_1, &s.b_2).unwrap().pure_rotation);
    }

    #[test]
    fn translation_sign_is_decided_by_all_inliers() {
        // Points all around the rig, a short forward step.
        let truth = RelPose {
            rotation: nalgebra::Rotation3::from_scaled_axis(Vector3::new(0.01, -0.02, 0.005)),
            translation: Vector3::new(0.0, 0.0, 1.0),
        };
        let mut data = BearingSoa::with_capacity(64);
        for i in 0..64 {
            let a = i as f64 * 0.7;
            let x_1 = Vector3::new(a.cos() * 6.0, (a * 1.3).sin() * 3.0, (a * 0.9).sin() * 6.0);
            let x_2 = truth.transform(&x_1);
            data.push(x_1.normalize(), x_2.normalize());
        }
        let mask = vec![true; 64];
        let flipped = RelPose {
            translation: -truth.translation,
            ..truth
        };
        assert_eq!(majority_cheirality(&flipped, &data, &mask), truth);
        assert_eq!(majority_cheirality(&truth, &data, &mask), truth);
    }
}
