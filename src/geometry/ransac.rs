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
//! The estimators built on it live in `ransac_central` (five-point on
//! bearings) and `ransac_generalized` (17-point on rays of a multi-camera
//! rig); their types are re-exported here.
//!
//! # Threshold
//! `threshold_rad` is a Sampson-like angular distance; squared errors are
//! compared to `epipolar_error::threshold_sq(threshold_rad) =
//! (2 threshold_rad)^2`. Default 1.5 px / 380 px ([`DEFAULT_THRESHOLD_PX`], the
//! daemon's default).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::geometry::epipolar_error::{threshold_sq, EpipolarError};
use crate::geometry::robust_loss::RobustLoss;
use crate::geometry::{EstimateError, RelPose};

/// Default inlier threshold in pixels, of [`RansacOptions`] and of the
/// daemon's `[estimator] ransac_threshold_px` (one value for both).
pub const DEFAULT_THRESHOLD_PX: f64 = 1.5;

/// Focal length (pixels) that converts [`DEFAULT_THRESHOLD_PX`] into the
/// default angle of [`RansacOptions`] (the built-in rig's cameras); callers
/// with a rig use [`RansacOptions::with_threshold_px`] with its focal.
pub const DEFAULT_FOCAL_PX: f64 = 380.0;

/// Options of the estimators (one struct for both; `error` only applies to
/// the central one).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RansacOptions {
    /// Inlier threshold, Sampson-like angle in radians (module doc).
    /// Default [`DEFAULT_THRESHOLD_PX`] / [`DEFAULT_FOCAL_PX`], the
    /// daemon's default (`[estimator] ransac_threshold_px`). On the hallway
    /// bench (1 px noise) 2.5 px was measured best for accuracy and speed
    /// (1.5 px loses ~15% of the inliers and is 1.7x slower; the benches
    /// use 2.5 px); scale it with the noise.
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
            threshold_rad: DEFAULT_THRESHOLD_PX / DEFAULT_FOCAL_PX,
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

    /// Checks every field against its range; the error names the first
    /// field out of range (`EstimateError::InvalidOption`). The estimators
    /// run this once at construction and answer every estimate with the
    /// error when it fails: bad options are never replaced silently.
    pub fn validate(&self) -> Result<(), EstimateError> {
        let bad = |field, reason| Err(EstimateError::InvalidOption { field, reason });
        if !(self.threshold_rad.is_finite() && self.threshold_rad > 0.0) {
            return bad("threshold_rad", "expected a positive finite angle");
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return bad("confidence", "expected a probability in (0, 1)");
        }
        if self.max_iterations == 0 {
            return bad("max_iterations", "expected at least 1");
        }
        if self.min_iterations > self.max_iterations {
            return bad("min_iterations", "expected at most max_iterations");
        }
        if self.lo_max_points < 8 {
            return bad("lo_max_points", "expected at least 8");
        }
        if !(self.min_inlier_ratio.is_finite() && (0.0..=1.0).contains(&self.min_inlier_ratio)) {
            return bad("min_inlier_ratio", "expected a ratio in [0, 1]");
        }
        if !(self.pure_rotation_ratio.is_finite() && self.pure_rotation_ratio > 0.0) {
            return bad("pure_rotation_ratio", "expected a positive ratio");
        }
        if !self.loss.is_valid() {
            return bad("loss", "expected a positive finite loss scale");
        }
        Ok(())
    }

    pub(crate) fn engine_params(&self) -> EngineParams {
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

    pub(crate) fn consensus_needed(&self, n: usize, sample_size: usize) -> usize {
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

pub use crate::geometry::ransac_central::{
    gric_prefers_rotation, majority_cheirality, CentralEstimate, CentralRelposeEstimator,
    CentralVerifier, FivePointSolver, RotationOnlySolver, RotationOnlyVerifier,
};
pub use crate::geometry::ransac_generalized::{
    GeneralizedRansacEstimate, GeneralizedRelposeEstimator, GeneralizedVerifier,
    SeventeenPointSolver, GENERALIZED_FINAL_ITERATIONS, GENERALIZED_FINAL_ROUNDS,
};
pub use crate::geometry::ray_pairs::RayPairs;

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    /// Every out-of-range option is an error naming its field, reported
    /// by both estimators at every call; nothing is replaced silently.
    #[test]
    fn bad_options_are_named_not_replaced() {
        let d = RansacOptions::default();
        assert_eq!(d.validate(), Ok(()));
        let cases: [(&str, RansacOptions); 9] = [
            (
                "threshold_rad",
                RansacOptions {
                    threshold_rad: 0.0,
                    ..d
                },
            ),
            (
                "threshold_rad",
                RansacOptions {
                    threshold_rad: f64::NAN,
                    ..d
                },
            ),
            (
                "confidence",
                RansacOptions {
                    confidence: 1.0,
                    ..d
                },
            ),
            (
                "max_iterations",
                RansacOptions {
                    max_iterations: 0,
                    min_iterations: 0,
                    ..d
                },
            ),
            (
                "min_iterations",
                RansacOptions {
                    min_iterations: 2000,
                    ..d
                },
            ),
            (
                "lo_max_points",
                RansacOptions {
                    lo_max_points: 3,
                    ..d
                },
            ),
            (
                "min_inlier_ratio",
                RansacOptions {
                    min_inlier_ratio: 1.5,
                    ..d
                },
            ),
            (
                "pure_rotation_ratio",
                RansacOptions {
                    pure_rotation_ratio: 0.0,
                    ..d
                },
            ),
            (
                "loss",
                RansacOptions {
                    loss: RobustLoss::Huber { scale: -1.0 },
                    ..d
                },
            ),
        ];
        let b: Vec<_> = (0..40)
            .map(|i| Vector3::new((i as f64).sin(), (i as f64 * 0.7).cos(), 1.0))
            .collect();
        for (field, opts) in cases {
            match opts.validate() {
                Err(EstimateError::InvalidOption { field: f, .. }) => assert_eq!(f, field),
                other => panic!("{field}: {other:?}"),
            }
            let mut central = CentralRelposeEstimator::new(opts);
            assert!(
                matches!(central.estimate(&b, &b), Err(EstimateError::InvalidOption { field: f, .. }) if f == field)
            );
            // Kept as given (Debug: NaN is not equal to itself).
            assert_eq!(format!("{:?}", central.options()), format!("{opts:?}"));
            let mut generalized = GeneralizedRelposeEstimator::new(opts);
            let cam = vec![0u8; b.len()];
            let centres = [Vector3::zeros()];
            let rays = RayPairs::new(&b, &b, &cam, &centres).unwrap();
            assert!(matches!(
                generalized.estimate(&rays),
                Err(EstimateError::InvalidOption { field: f, .. }) if f == field
            ));
        }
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
}
