//! Robust relative-pose estimation: a generic MSAC / LO-RANSAC engine and
//! the two estimators built on it, the central (spherical) five-point
//! estimator of the paper (Sec. IV-A) and the generalized 17-point baseline.
//!
//! # Engine ([`RansacEngine::run`])
//! Generic over a [`MinimalSolver`] (sample size, `solve(sample, data, out)`)
//! and a [`Verifier`] (scoring and refinement of a model on the data):
//! 1. draw `SAMPLE_SIZE` distinct indices uniformly (ChaCha8, reseeded from
//!    `seed` at every call: the result depends only on the input and the
//!    options);
//! 2. score every hypothesis by its **MSAC** cost
//!    `C = sum_i min(err_i, thr^2)` (truncated quadratic); the scan
//!    **bails out** as soon as the partial cost exceeds the best cost so far
//!    (exact: the partial sums only grow);
//! 3. on a new best model, **local optimisation**: a few LM iterations on
//!    its inliers (at most `lo_max_points`, evenly subsampled), re-scored,
//!    kept if cheaper; at most `max_lo_runs` per call;
//! 4. **adaptive stopping**: `N = ln(1 - confidence) / ln(1 - w^k)` with `w`
//!    the inlier ratio of the best model, clamped to
//!    `[min_iterations, max_iterations]`;
//! 5. **final refinement** on the inliers of the best model (up to
//!    `final_rounds` refine / re-classify rounds, 2 for the central model).
//!
//! All buffers (sample, hypotheses, masks) live in the engine and are reused:
//! no allocation per call once they have grown to the data size.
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
//! # Generalized estimator ([`GeneralizedRelposeEstimator`])
//! `gen_relpose_17pt` hypotheses (metric `t`), scored with the generalized
//! angular error (same units and threshold as the central one), LO and final
//! refinement with `refine_generalized` (6 dof, several starts, see
//! [`GeneralizedVerifier`]).
//!
//! # Threshold
//! `threshold_rad` is a Sampson-like angular distance; squared errors are
//! compared to `epipolar_error::threshold_sq(threshold_rad) =
//! (2 threshold_rad)^2`. Default 2.5 px / 380 px (2.5 sigma at 1 px).
//!
//! # Measured (hallway bench, 900 correspondences, 20% outliers, 1 px,
//! single thread, this 2-core machine under load from other jobs)
//! - central, angular: median 0.48 ms per estimate (criterion mean 0.60
//!   ms), rotation error 0.056 deg, translation direction 0.99 deg, no
//!   allocation after the first call; the paper's error: 0.85 ms, 0.073 deg.
//!   Time split (instruction counts): LM ~55%, five-point ~20%, scoring ~15%.
//! - central followed by `refine_generalized` on its inliers: 0.047 deg,
//!   direction 0.75 deg.
//! - generalized 17-point baseline: 40-100 ms (17-point samples need
//!   ~500-1000 iterations at 80% inliers), 0.070 deg, direction 1.6 deg.
//! - a single camera (300 correspondences) for comparison: ~0.40 deg.
use nalgebra::{SMatrix, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::geometry::epipolar_error::{
    angular_error_sq_rt, generalized_error_sq, mask_from_errors, threshold_sq, BearingSoa,
    EpipolarError,
};
use crate::geometry::essential::essential_from_motion;
use crate::geometry::gen_relpose_17pt::{self, gen_relpose_17pt};
use crate::geometry::refine_central::{
    fit_rotation_only, refine_central, CentralRefineOptions, CentralRefinement, RobustLoss,
};
use crate::geometry::refine_generalized::{
    refine_generalized, GeneralizedEstimate, GeneralizedRefineOptions,
};
use crate::geometry::relpose_5pt::{self, relpose_5pt};
use crate::geometry::triangulate::triangulate_depths;
use crate::geometry::{bearing_is_valid, EstimateError, RelPose};

/// Options of the estimators (one struct for both; `error` only applies to
/// the central one).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RansacOptions {
    /// Inlier threshold, Sampson-like angle in radians (module doc).
    /// Default `2.5 / 380`: 2.5 sigma for 1 px noise at a 380 px focal
    /// length (measured best for accuracy and speed on the hallway bench;
    /// 1.5 px loses ~15% of the inliers and is 1.7x slower); scale it with
    /// the noise.
    pub threshold_rad: f64,
    /// Error function of the central estimator.
    pub error: EpipolarError,
    /// Probability of drawing at least one all-inlier sample.
    pub confidence: f64,
    pub min_iterations: usize,
    pub max_iterations: usize,
    /// Local optimisations per call (each on a new best model).
    pub max_lo_runs: usize,
    /// LM iterations per local optimisation.
    pub lo_iterations: usize,
    /// Inliers used by a local optimisation at most (evenly subsampled).
    pub lo_max_points: usize,
    /// LM iterations of the final refinement (per round, two rounds max).
    pub final_iterations: usize,
    /// Loss of the local and final refinements.
    pub loss: RobustLoss,
    /// Consensus needs `max(min_inliers, ceil(min_inlier_ratio * n))` inliers.
    pub min_inliers: usize,
    pub min_inlier_ratio: f64,
    /// Flag a pure rotation when the rotation-only model has at least this
    /// fraction of the essential model's inliers.
    pub pure_rotation_ratio: f64,
    pub seed: u64,
}

impl Default for RansacOptions {
    fn default() -> Self {
        Self {
            threshold_rad: 2.5 / 380.0,
            error: EpipolarError::Angular,
            confidence: 0.999,
            min_iterations: 10,
            max_iterations: 1000,
            max_lo_runs: 3,
            lo_iterations: 2,
            lo_max_points: 100,
            final_iterations: 10,
            loss: RobustLoss::Trivial,
            min_inliers: 15,
            min_inlier_ratio: 0.1,
            pure_rotation_ratio: 0.9,
            seed: 0x5eed,
        }
    }
}

impl RansacOptions {
    /// Threshold from pixels and focal length (pixels).
    pub fn with_threshold_px(mut self, px: f64, focal_px: f64) -> Self {
        self.threshold_rad = px / focal_px;
        self
    }

    pub fn with_error(mut self, error: EpipolarError) -> Self {
        self.error = error;
        self
    }

    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }

    /// Replaces out-of-range values by the defaults' (never panics later).
    fn sanitized(mut self) -> Self {
        let d = Self::default();
        if !(self.threshold_rad.is_finite() && self.threshold_rad > 0.0) {
            self.threshold_rad = d.threshold_rad;
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            self.confidence = d.confidence;
        }
        self.max_iterations = self.max_iterations.max(1);
        self.min_iterations = self.min_iterations.min(self.max_iterations);
        self.lo_max_points = self.lo_max_points.max(8);
        if !(self.min_inlier_ratio.is_finite() && (0.0..=1.0).contains(&self.min_inlier_ratio)) {
            self.min_inlier_ratio = d.min_inlier_ratio;
        }
        if !(self.pure_rotation_ratio.is_finite() && self.pure_rotation_ratio > 0.0) {
            self.pure_rotation_ratio = d.pure_rotation_ratio;
        }
        match self.loss {
            RobustLoss::Huber { scale_rad } | RobustLoss::Cauchy { scale_rad }
                if !(scale_rad.is_finite() && scale_rad > 0.0) =>
            {
                self.loss = RobustLoss::Trivial
            }
            _ => {}
        }
        self
    }

    fn engine_params(&self) -> EngineParams {
        EngineParams {
            thr_sq: threshold_sq(self.threshold_rad),
            confidence: self.confidence,
            min_iterations: self.min_iterations,
            max_iterations: self.max_iterations,
            max_lo_runs: self.max_lo_runs,
            lo_iterations: self.lo_iterations,
            lo_max_points: self.lo_max_points,
            final_iterations: self.final_iterations,
            final_rounds: 2,
            seed: self.seed,
        }
    }

    fn consensus_needed(&self, n: usize, sample_size: usize) -> usize {
        let ratio = (self.min_inlier_ratio * n as f64).ceil() as usize;
        self.min_inliers.max(ratio).max(sample_size + 1)
    }
}

/// A minimal (or small non-minimal) solver usable by [`RansacEngine`].
pub trait MinimalSolver {
    type Data: ?Sized;
    const SAMPLE_SIZE: usize;
    const MAX_SOLUTIONS: usize;
    /// Writes the hypotheses for the correspondences `sample` (indices into
    /// `data`) into `out` (length `MAX_SOLUTIONS`); returns their number.
    fn solve(&mut self, sample: &[usize], data: &Self::Data, out: &mut [RelPose]) -> usize;
}

/// Scoring and refinement of hypotheses on the data.
pub trait Verifier {
    type Data: ?Sized;
    fn len(&self, data: &Self::Data) -> usize;
    /// MSAC cost; may return early with any value `> bail` once the partial
    /// cost exceeds `bail`.
    fn msac_cost(&mut self, data: &Self::Data, model: &RelPose, thr_sq: f64, bail: f64) -> f64;
    /// `mask[i] = err_i <= thr_sq` (mask resized to `len`); inlier count.
    fn inlier_mask(
        &mut self,
        data: &Self::Data,
        model: &RelPose,
        thr_sq: f64,
        mask: &mut Vec<bool>,
    ) -> usize;
    /// Refines `model` on the masked correspondences (`None` on failure).
    fn refine(
        &mut self,
        data: &Self::Data,
        model: &RelPose,
        mask: &[bool],
        max_iterations: usize,
    ) -> Option<RelPose>;
}

/// Engine parameters (derived from [`RansacOptions`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EngineParams {
    /// Squared-error threshold.
    pub thr_sq: f64,
    pub confidence: f64,
    pub min_iterations: usize,
    pub max_iterations: usize,
    pub max_lo_runs: usize,
    pub lo_iterations: usize,
    pub lo_max_points: usize,
    pub final_iterations: usize,
    /// Refine / re-classify rounds of the final refinement at most.
    pub final_rounds: usize,
    pub seed: u64,
}

/// Result of [`RansacEngine::run`]; the inlier mask is
/// [`RansacEngine::best_mask`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RansacOutcome {
    pub model: RelPose,
    /// MSAC cost of `model` (radians^2).
    pub cost: f64,
    pub num_inliers: usize,
    /// Samples drawn.
    pub iterations: usize,
    pub lo_runs: usize,
}

/// Iterations needed to draw an all-inlier sample of size `k` with
/// probability `confidence` when the inlier ratio is `w`.
pub fn required_iterations(w: f64, k: usize, confidence: f64) -> usize {
    let p = w.clamp(0.0, 1.0).powi(k as i32);
    if p >= 1.0 {
        return 1;
    }
    if !(p > 0.0) {
        return usize::MAX;
    }
    let n = (1.0 - confidence).ln() / (-p).ln_1p();
    if n.is_finite() && n >= 0.0 {
        (n.ceil() as usize).max(1)
    } else {
        usize::MAX
    }
}

/// Reusable RANSAC state (sample, hypotheses, masks).
#[derive(Debug, Clone, Default)]
pub struct RansacEngine {
    sample: Vec<usize>,
    models: Vec<RelPose>,
    mask: Vec<bool>,
    best_mask: Vec<bool>,
    lo_mask: Vec<bool>,
}

impl RansacEngine {
    pub fn new() -> Self {
        Self::default()
    }

    /// Inlier mask of the last successful [`run`](Self::run).
    pub fn best_mask(&self) -> &[bool] {
        &self.best_mask
    }

    /// Runs MSAC + LO + final refinement (module doc). `None` when the data
    /// is smaller than a sample or no hypothesis was produced.
    pub fn run<S, V>(
        &mut self,
        params: &EngineParams,
        solver: &mut S,
        verifier: &mut V,
        data: &S::Data,
    ) -> Option<RansacOutcome>
    where
        S: MinimalSolver,
        V: Verifier<Data = S::Data>,
    {
        let n = verifier.len(data);
        let k = S::SAMPLE_SIZE;
        self.best_mask.clear();
        if n < k || k == 0 {
            return None;
        }
        let thr_sq = params.thr_sq;
        let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
        self.models.clear();
        self.models.resize(S::MAX_SOLUTIONS, RelPose::identity());
        let mut best: Option<RelPose> = None;
        let mut best_cost = f64::INFINITY;
        let mut best_in = 0usize;
        let mut needed = params.max_iterations;
        let mut iterations = 0;
        let mut lo_runs = 0;
        while iterations < params.max_iterations
            && (iterations < params.min_iterations || iterations < needed)
        {
            iterations += 1;
            self.sample.clear();
            while self.sample.len() < k {
                let i = rng.gen_range(0..n);
                if !self.sample.contains(&i) {
                    self.sample.push(i);
                }
            }
            let n_models = solver
                .solve(&self.sample, data, &mut self.models)
                .min(S::MAX_SOLUTIONS);
            for m in 0..n_models {
                let model = self.models[m];
                let cost = verifier.msac_cost(data, &model, thr_sq, best_cost);
                if !(cost < best_cost) {
                    continue;
                }
                best_cost = cost;
                best = Some(model);
                best_in = verifier.inlier_mask(data, &model, thr_sq, &mut self.best_mask);
                if lo_runs < params.max_lo_runs && best_in > k && params.lo_iterations > 0 {
                    lo_runs += 1;
                    subsample_mask(
                        &self.best_mask,
                        best_in,
                        params.lo_max_points,
                        &mut self.lo_mask,
                    );
                    if let Some(lo) =
                        verifier.refine(data, &model, &self.lo_mask, params.lo_iterations)
                    {
                        let lo_cost = verifier.msac_cost(data, &lo, thr_sq, best_cost);
                        if lo_cost < best_cost {
                            best_cost = lo_cost;
                            best = Some(lo);
                            best_in = verifier.inlier_mask(data, &lo, thr_sq, &mut self.best_mask);
                        }
                    }
                }
                needed = required_iterations(best_in as f64 / n as f64, k, params.confidence);
            }
        }
        let mut model = best?;
        // Final refinement: refine on the inliers, re-classify, once more if
        // the inlier set changed.
        if params.final_iterations > 0 && best_in > k {
            for _round in 0..params.final_rounds {
                let Some(refined) =
                    verifier.refine(data, &model, &self.best_mask, params.final_iterations)
                else {
                    break;
                };
                let cost = verifier.msac_cost(data, &refined, thr_sq, f64::INFINITY);
                // The LM minimises the (robust) cost on fixed inliers, the
                // MSAC cost may rise marginally; reject only a clear loss.
                if !(cost <= best_cost * 1.05) {
                    break;
                }
                let n_in = verifier.inlier_mask(data, &refined, thr_sq, &mut self.mask);
                // Another round only if the inlier set changed by more than 1%.
                let changed = self
                    .mask
                    .iter()
                    .zip(&self.best_mask)
                    .filter(|(a, b)| a != b)
                    .count();
                let unchanged = changed * 100 <= n_in;
                std::mem::swap(&mut self.mask, &mut self.best_mask);
                model = refined;
                best_cost = cost;
                best_in = n_in;
                if unchanged || n_in <= k {
                    break;
                }
            }
        }
        Some(RansacOutcome {
            model,
            cost: best_cost,
            num_inliers: best_in,
            iterations,
            lo_runs,
        })
    }
}

/// `out` = `mask` thinned to at most `cap` evenly spread inliers.
fn subsample_mask(mask: &[bool], count: usize, cap: usize, out: &mut Vec<bool>) {
    out.clear();
    if count <= cap {
        out.extend_from_slice(mask);
        return;
    }
    out.resize(mask.len(), false);
    let mut j = 0usize;
    for (o, &m) in out.iter_mut().zip(mask) {
        if m {
            // Keep inlier j iff floor(j cap / count) steps up at j.
            *o = (j * cap) / count != ((j + 1) * cap) / count;
            j += 1;
        }
    }
}

// ---------------------------------------------------------------------------
// Central model.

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
    pub fn new(opts: RansacOptions) -> Self {
        let opts = opts.sanitized();
        Self {
            opts,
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

// ---------------------------------------------------------------------------
// Generalized model.

/// Generalized correspondences: bearings plus the camera that saw them
/// (same camera in both frame sets) and the camera centres (rig frame).
#[derive(Debug, Clone, Default)]
pub struct RayPairs {
    pub b_1: Vec<Vector3<f64>>,
    pub b_2: Vec<Vector3<f64>>,
    pub cam: Vec<u8>,
    pub centres: Vec<Vector3<f64>>,
}

impl RayPairs {
    pub fn len(&self) -> usize {
        self.b_1.len()
    }

    pub fn is_empty(&self) -> bool {
        self.b_1.is_empty()
    }

    #[inline]
    fn centre(&self, i: usize) -> Vector3<f64> {
        self.cam
            .get(i)
            .and_then(|&k| self.centres.get(usize::from(k)))
            .copied()
            .unwrap_or_else(Vector3::zeros)
    }
}

/// 17-point hypotheses on [`RayPairs`].
#[derive(Debug, Clone, Copy, Default)]
pub struct SeventeenPointSolver;

impl MinimalSolver for SeventeenPointSolver {
    type Data = RayPairs;
    const SAMPLE_SIZE: usize = gen_relpose_17pt::SAMPLE_SIZE;
    const MAX_SOLUTIONS: usize = gen_relpose_17pt::MAX_SOLUTIONS;

    fn solve(&mut self, sample: &[usize], data: &RayPairs, out: &mut [RelPose]) -> usize {
        const K: usize = gen_relpose_17pt::SAMPLE_SIZE;
        let mut b_1 = [Vector3::zeros(); K];
        let mut b_2 = [Vector3::zeros(); K];
        let mut c = [Vector3::zeros(); K];
        for (j, &i) in sample.iter().take(K).enumerate() {
            b_1[j] = data.b_1[i];
            b_2[j] = data.b_2[i];
            c[j] = data.centre(i);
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
    type Data = RayPairs;

    fn len(&self, data: &RayPairs) -> usize {
        data.len()
    }

    fn msac_cost(&mut self, data: &RayPairs, model: &RelPose, thr_sq: f64, bail: f64) -> f64 {
        let mut total = 0.0;
        for i in 0..data.len() {
            let c = data.centre(i);
            total += generalized_error_sq(model, &data.b_1[i], &c, &data.b_2[i], &c).min(thr_sq);
            if i % 32 == 31 && total > bail {
                return total;
            }
        }
        total
    }

    fn inlier_mask(
        &mut self,
        data: &RayPairs,
        model: &RelPose,
        thr_sq: f64,
        mask: &mut Vec<bool>,
    ) -> usize {
        mask.clear();
        let mut count = 0;
        for i in 0..data.len() {
            let c = data.centre(i);
            let m = generalized_error_sq(model, &data.b_1[i], &c, &data.b_2[i], &c) <= thr_sq;
            mask.push(m);
            count += usize::from(m);
        }
        count
    }

    fn refine(
        &mut self,
        data: &RayPairs,
        model: &RelPose,
        mask: &[bool],
        max_iterations: usize,
    ) -> Option<RelPose> {
        let mut best: Option<GeneralizedEstimate> = None;
        let warm = if self.central_warm_start {
            let opts = CentralRefineOptions {
                loss: self.loss,
                max_iterations,
                function_tolerance: GENERALIZED_FUNCTION_TOLERANCE,
                ..Default::default()
            };
            refine_central(model, &data.b_1, &data.b_2, Some(mask), &opts)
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
            let Ok(r) = refine_generalized(
                &start,
                &data.b_1,
                &data.b_2,
                &data.cam,
                &data.centres,
                Some(mask),
                &opts,
            ) else {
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
    engine: RansacEngine,
    data: RayPairs,
    index: Vec<usize>,
    inliers: Vec<bool>,
    verifier: GeneralizedVerifier,
}

impl GeneralizedRelposeEstimator {
    pub fn new(opts: RansacOptions) -> Self {
        let opts = opts.sanitized();
        Self {
            opts,
            engine: RansacEngine::new(),
            data: RayPairs::default(),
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

    /// Robust metric relative pose. `cam_idx[i]` indexes `centres_rig` (camera
    /// centres in the rig frame, metres) for correspondence `i`; invalid
    /// bearings and out-of-range camera indices are skipped and counted.
    pub fn estimate(
        &mut self,
        b_1: &[Vector3<f64>],
        b_2: &[Vector3<f64>],
        cam_idx: &[u8],
        centres_rig: &[Vector3<f64>],
    ) -> Result<GeneralizedRansacEstimate, EstimateError> {
        self.inliers.clear();
        if b_1.len() != b_2.len() {
            return Err(EstimateError::LengthMismatch {
                len_1: b_1.len(),
                len_2: b_2.len(),
            });
        }
        if cam_idx.len() != b_1.len() {
            return Err(EstimateError::LengthMismatch {
                len_1: b_1.len(),
                len_2: cam_idx.len(),
            });
        }
        self.data.b_1.clear();
        self.data.b_2.clear();
        self.data.cam.clear();
        self.data.centres.clear();
        self.data.centres.extend_from_slice(centres_rig);
        self.index.clear();
        for (i, ((p, q), &k)) in b_1.iter().zip(b_2).zip(cam_idx).enumerate() {
            let centre_ok = centres_rig
                .get(usize::from(k))
                .is_some_and(|c| c.iter().all(|v| v.is_finite()));
            if bearing_is_valid(p) && bearing_is_valid(q) && centre_ok {
                self.data.b_1.push(p.normalize());
                self.data.b_2.push(q.normalize());
                self.data.cam.push(k);
                self.index.push(i);
            }
        }
        let num_skipped = b_1.len() - self.data.len();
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
                    &self.data.b_1,
                    &self.data.b_2,
                    &self.data.cam,
                    &self.data.centres,
                    Some(self.engine.best_mask()),
                    &opts,
                )?
            }
        };
        self.inliers.resize(b_1.len(), false);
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
pub(crate) mod tests {
    use super::*;
    use crate::geometry::refine_generalized::tests::rot_err_deg;
    use nalgebra::Rotation3;
    use rand_distr::StandardNormal;

    fn unit(rng: &mut ChaCha8Rng) -> Vector3<f64> {
        Vector3::new(
            rng.sample(StandardNormal),
            rng.sample(StandardNormal),
            rng.sample(StandardNormal),
        )
        .normalize()
    }

    /// Camera `k`'s rotation `R_rig_cam`: front (z), right side (x), rear (-z).
    pub(crate) fn r_rig_cam(k: usize) -> Rotation3<f64> {
        match k {
            0 => Rotation3::identity(),
            1 => Rotation3::from_scaled_axis(Vector3::new(0.0, std::f64::consts::FRAC_PI_2, 0.0)),
            _ => Rotation3::from_scaled_axis(Vector3::new(0.0, std::f64::consts::PI, 0.0)),
        }
    }

    /// Camera centres (rig frame), ~0.1 m apart, camera 0 at the origin.
    pub(crate) fn centres() -> [Vector3<f64>; 3] {
        [
            Vector3::zeros(),
            Vector3::new(0.07, 0.0, -0.07),
            Vector3::new(0.0, 0.0, -0.1),
        ]
    }

    /// Three-camera synthetic frame pair.
    pub(crate) struct Scene {
        pub truth: RelPose,
        /// Spherical-model bearings (from each camera's own centre, rotated
        /// into the rig frame).
        pub b_1: Vec<Vector3<f64>>,
        pub b_2: Vec<Vector3<f64>>,
        pub cam: Vec<u8>,
        pub outlier: Vec<bool>,
    }

    pub(crate) struct SceneParams {
        pub per_camera: usize,
        pub noise_px: f64,
        pub focal_px: f64,
        pub outlier_ratio: f64,
        /// Half field of view (radians) of each camera (square).
        pub half_fov: f64,
        /// Zero the camera offsets (an exactly spherical rig).
        pub spherical_rig: bool,
    }

    impl Default for SceneParams {
        fn default() -> Self {
            Self {
                per_camera: 100,
                noise_px: 1.0,
                focal_px: 380.0,
                outlier_ratio: 0.0,
                half_fov: 40f64.to_radians(),
                spherical_rig: false,
            }
        }
    }

    /// Pixel-plane noise `sigma` (normalised units) on a camera-frame bearing
    /// (any sign of z: the noise is in the tangent plane).
    fn image_noise(rng: &mut ChaCha8Rng, b: &Vector3<f64>, sigma: f64) -> Vector3<f64> {
        let basis = crate::geometry::refine_central::tangent_basis(b);
        let d = nalgebra::Vector2::new(
            rng.sample::<f64, _>(StandardNormal),
            rng.sample(StandardNormal),
        );
        (b + basis * d * sigma).normalize()
    }

    /// Points 2-20 m away seen by three orthogonal cameras (front, side,
    /// rear) with 0.1 m offsets, `truth` the rig motion.
    pub(crate) fn scene(rng: &mut ChaCha8Rng, truth: RelPose, p: &SceneParams) -> Scene {
        let cs = centres();
        let sigma = p.noise_px / p.focal_px;
        let tan = p.half_fov.tan();
        let mut s = Scene {
            truth: RelPose {
                rotation: truth.rotation,
                translation: truth.translation.normalize(),
            },
            b_1: Vec::new(),
            b_2: Vec::new(),
            cam: Vec::new(),
            outlier: Vec::new(),
        };
        for (k, c_k) in cs.iter().enumerate() {
            let r_rc = r_rig_cam(k);
            let c = if p.spherical_rig {
                Vector3::zeros()
            } else {
                *c_k
            };
            let mut made = 0;
            let mut tries = 0;
            while made < p.per_camera && tries < 100 * p.per_camera {
                tries += 1;
                let d_cam = Vector3::new(rng.gen_range(-tan..tan), rng.gen_range(-tan..tan), 1.0)
                    .normalize();
                let depth = rng.gen_range(2.0..20.0);
                let x_1 = c + r_rc * (d_cam * depth);
                let x_2 = truth.transform(&x_1);
                let d2_cam = r_rc.inverse() * (x_2 - c);
                if !(d2_cam.z > 0.0
                    && (d2_cam.x / d2_cam.z).abs() < tan
                    && (d2_cam.y / d2_cam.z).abs() < tan)
                {
                    continue;
                }
                let b1_cam = image_noise(rng, &d_cam, sigma);
                let is_out = rng.gen_bool(p.outlier_ratio.clamp(0.0, 1.0));
                let b2_cam = if is_out {
                    Vector3::new(rng.gen_range(-tan..tan), rng.gen_range(-tan..tan), 1.0)
                        .normalize()
                } else {
                    image_noise(rng, &d2_cam.normalize(), sigma)
                };
                s.b_1.push(r_rc * b1_cam);
                s.b_2.push(r_rc * b2_cam);
                s.cam.push(k as u8);
                s.outlier.push(is_out);
                made += 1;
            }
        }
        s
    }

    pub(crate) fn random_motion(rng: &mut ChaCha8Rng) -> RelPose {
        RelPose {
            rotation: Rotation3::from_scaled_axis(
                unit(rng) * rng.gen_range(2f64..10.0).to_radians(),
            ),
            translation: unit(rng) * rng.gen_range(0.2..0.5),
        }
    }

    fn median(v: &mut [f64]) -> f64 {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    }

    #[test]
    fn required_iterations_formula() {
        assert_eq!(required_iterations(1.0, 5, 0.999), 1);
        assert_eq!(required_iterations(0.0, 5, 0.999), usize::MAX);
        // 0.8^5 = 0.32768: ln(0.001)/ln(0.67232) = 17.4.
        assert_eq!(required_iterations(0.8, 5, 0.999), 18);
        assert!(required_iterations(0.5, 17, 0.999) > 400_000);
    }

    #[test]
    fn subsample_mask_caps_and_spreads() {
        let mask: Vec<bool> = (0..100).map(|i| i % 2 == 0).collect();
        let mut out = Vec::new();
        subsample_mask(&mask, 50, 20, &mut out);
        assert_eq!(out.iter().filter(|&&m| m).count(), 20);
        assert!(out.iter().zip(&mask).all(|(o, m)| !o || *m));
        assert!(out[90..].iter().any(|&m| m));
        subsample_mask(&mask, 50, 80, &mut out);
        assert_eq!(out, mask);
    }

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
        let r = est.estimate(&s.b_1, &s.b_2, &s.cam, &cs).unwrap();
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
        let r = est.estimate(&s.b_1, &s.b_2, &s.cam, &cs).unwrap();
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
            est.estimate(&s.b_1, &s.b_2, &s.cam[..5], &cs),
            Err(EstimateError::LengthMismatch { .. })
        ));
        assert!(matches!(
            est.estimate(&s.b_1[..10], &s.b_2[..10], &s.cam[..10], &cs),
            Err(EstimateError::TooFewPoints { .. })
        ));
        let bad_cam = vec![9u8; s.cam.len()];
        assert!(matches!(
            est.estimate(&s.b_1, &s.b_2, &bad_cam, &cs),
            Err(EstimateError::TooFewPoints { got: 0, .. })
        ));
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
