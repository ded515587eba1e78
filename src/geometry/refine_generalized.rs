//! Refinement of a relative rig motion with the true camera offsets (the
//! generalized camera, Pless 2003), starting from a spherical estimate.
//! Beyond the paper, which assumes a common centre: this is the
//! `generalized` baseline of the experiments and a check on how much the
//! spherical assumption costs.
//!
//! # Model
//! Camera `k` sits at `c_k` (rig frame, metres; camera 0 at the origin). A
//! correspondence seen by camera `k` in both frame sets is a pair of rays
//! with origins `c_1 = c_2 = c_k` and rig-frame directions `b_1`, `b_2`,
//! Plücker coordinates `(b, m = c x b)`. For `X_2 = R X_1 + t` (metric `t`)
//! ray 1 expressed in frame 2 has direction `p = R b_1` and moment
//! `R m_1 + t x p`; two lines meet iff `d_a . m_b + d_b . m_a = 0`:
//!
//! `g = b_2^T [t]_x R b_1 + b_2^T R m_1 + m_2^T R b_1 = 0`
//!
//! (the sign convention is checked by `generalized_constraint_signs`).
//!
//! # Residual (angular, Sampson-like)
//! `r = g w`, `w = sqrt(1/q_1 + 1/q_2)`, `q_k = |dg/db_k|^2` with
//! `dg/db_2 = t x p + R m_1 + p x c_2 =: G` and
//! `|dg/db_1| = |u|`, `u = b_2 x (t + R c_1) + m_2`; `r^2` is
//! `epipolar_error::generalized_error_sq`, equal to the central angular
//! error when all offsets vanish, so thresholds and costs are comparable.
//!
//! # Parameters (6 dof), analytic Jacobian
//! `R <- exp([d_rot]_x) R` (left perturbation, frame 2) and the translation
//! in polar form `t = s d`: `d <- normalize(d + B d_dir)` (`B` the tangent
//! basis of `refine_central::tangent_basis(d)`), `s <- s exp(d_log_scale)`.
//! The scale stays positive, so the sign of `t` (fixed by cheirality in the
//! central estimate or the 17-point solver) cannot flip through `t = 0`:
//! measured on the hallway bench, a Cartesian `t` initialised by linear
//! least squares flipped to the wrong side in most frames (translation
//! direction error ~140 deg), because the scale is barely observable.
//! With `rc_1 = R c_1`, `pm = R m_1 = rc_1 x p`, the Cartesian derivatives:
//! - `dg/d_rot = p x (b_2 x t) + pm x b_2 + p x m_2`, `dg/d_t = p x b_2`;
//! - `dq_2/2 d_rot = (t.p) G - (G.p) t + pm x G + (G.p) c_2 - (c_2.p) G`,
//!   `dq_2/2 d_t = p x G`;
//! - `dq_1/2 d_rot = -rc_1 x (b_2 x u)`, `dq_1/2 d_t = -(b_2 x u)`;
//! - `dr = w dg - g / w (dq_1/(2 q_1^2) + dq_2/(2 q_2^2))`;
//!
//! then `dr/d_dir = s B^T dr/dt`, `dr/d_log_scale = t . dr/dt`.
//!
//! # Translation initialisation
//! `g` is linear in `t`: `g = a . t + k` with `a = p x b_2` and
//! `k = b_2 . R m_1 + m_2 . p`. For `t = s d` the normalised residual is
//! `r ~ w (a.d) + (1/s) w k` (`w` the weight of the unit-translation central
//! residual, `|dg/db| ~ s |...|`), linear in the inverse scale, so
//! [`scale_given_direction`] solves `1/s = -sum w^2 (a.d) k / sum w^2 k^2`
//! (its magnitude: the sign of `t` is kept). Regressing `s` instead
//! (`-sum w^2 (a.d) k / sum w^2 (a.d)^2`) puts the noise in the
//! denominator and returned scales 10-50x too small, which the refinement
//! could not leave (a local minimum where the rotation absorbs the offsets).
//! [`translation_given_rotation`] is the unconstrained 3-vector version
//! (exact on noise-free data, but its component along `d` is amplified
//! noise when the offsets are small, so its direction is unreliable). The
//! magnitude comes only from the offset terms `k_i`: with 0.1 m offsets it
//! is weakly observable (and unobservable without rotation).
//!
//! Levenberg-Marquardt (the shared engine `lm`, same settings as
//! `refine_central`) with the robust losses of `robust_loss`; the
//! information matrix is `J^T W J / sigma^2` over
//! `(d_rot, d_dir, d_log_scale)`.
use nalgebra::{Matrix3, Matrix3x2, Rotation3, SMatrix, SVector, Vector2, Vector3};

use crate::geometry::lm::{self, LmProblem, StepSolve, StepTrial};
use crate::geometry::ray_pairs::RayPairs;
use crate::geometry::refine_central::{lm_settings, tangent_basis};
use crate::geometry::robust_loss::RobustLoss;
use crate::geometry::{EstimateError, RelPose};

/// Options of [`refine_generalized`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeneralizedRefineOptions {
    pub loss: RobustLoss,
    pub max_iterations: usize,
    /// Stop when the relative cost decrease of an accepted step is below this.
    pub function_tolerance: f64,
    pub step_tolerance: f64,
    /// Re-estimate the translation magnitude by linear least squares given
    /// the initial rotation and direction (for a unit-translation spherical
    /// start). Off when the start already has a metric translation.
    pub init_translation: bool,
}

impl Default for GeneralizedRefineOptions {
    fn default() -> Self {
        Self {
            loss: RobustLoss::Trivial,
            max_iterations: 30,
            function_tolerance: 1e-12,
            step_tolerance: 1e-12,
            init_translation: true,
        }
    }
}

/// Result of [`refine_generalized`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeneralizedEstimate {
    /// Metric motion `X_2 = R X_1 + t`.
    pub pose: RelPose,
    /// Same rotation, unit translation direction (compare with central
    /// estimates).
    pub pose_unit: RelPose,
    /// `|t|` in metres.
    pub scale_m: f64,
    /// Robust cost at the result (radians^2).
    pub cost: f64,
    /// Cost at the start (after translation initialisation).
    pub initial_cost: f64,
    pub iterations: usize,
    /// Correspondences used.
    pub num_inliers: usize,
    /// `J^T W J / sigma^2` over `(d_rot, d_dir (2), d_log_scale)` (see
    /// [`refine_generalized`]).
    pub information: SMatrix<f64, 6, 6>,
    /// Residual variance `sum r^2 / (N - 6)` (radians^2).
    pub residual_variance: f64,
}

/// Residual and Jacobian row of the generalized angular error (module doc);
/// `None` when a gradient vanishes or values are not finite.
#[inline]
pub(crate) fn generalized_residual(
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
    b_1: &Vector3<f64>,
    c_1: &Vector3<f64>,
    b_2: &Vector3<f64>,
    c_2: &Vector3<f64>,
) -> Option<(f64, SVector<f64, 6>)> {
    let p = r * b_1;
    let rc_1 = r * c_1;
    let pm = rc_1.cross(&p);
    let m_2 = c_2.cross(b_2);
    let grad_2 = t.cross(&p) + pm + p.cross(c_2);
    let g = b_2.dot(&grad_2);
    let u = b_2.cross(&(t + rc_1)) + m_2;
    let q_1 = u.norm_squared();
    let q_2 = grad_2.norm_squared();
    if !(q_1 > 1e-300 && q_2 > 1e-300) {
        return None;
    }
    let w = (1.0 / q_1 + 1.0 / q_2).sqrt();
    let res = g * w;
    let dg_rot = p.cross(&b_2.cross(t)) + pm.cross(b_2) + p.cross(&m_2);
    let dg_t = p.cross(b_2);
    let gp = grad_2.dot(&p);
    let hq2_rot = grad_2 * (t.dot(&p) - c_2.dot(&p)) - t * gp + pm.cross(&grad_2) + c_2 * gp;
    let hq2_t = p.cross(&grad_2);
    let b2u = b_2.cross(&u);
    let hq1_rot = -rc_1.cross(&b2u);
    let hq1_t = -b2u;
    let k = -g / w;
    let (i_1, i_2) = (1.0 / (q_1 * q_1), 1.0 / (q_2 * q_2));
    let j_rot = dg_rot * w + (hq1_rot * i_1 + hq2_rot * i_2) * k;
    let j_t = dg_t * w + (hq1_t * i_1 + hq2_t * i_2) * k;
    let j = SVector::<f64, 6>::new(j_rot.x, j_rot.y, j_rot.z, j_t.x, j_t.y, j_t.z);
    res.is_finite().then_some((res, j))
}

#[inline]
fn used(mask: Option<&[bool]>, i: usize) -> bool {
    mask.is_none_or(|m| m.get(i).copied().unwrap_or(false))
}

/// Linear least-squares translation given the rotation (module doc). The
/// weights use the direction `t_dir` (any length; zero = unit weights).
/// `None` if the normal equations are singular.
pub fn translation_given_rotation(
    rotation: &Rotation3<f64>,
    t_dir: &Vector3<f64>,
    rays: &RayPairs,
    mask: Option<&[bool]>,
) -> Option<Vector3<f64>> {
    let r = rotation.matrix();
    let tn = t_dir.norm();
    let dir = if tn > 1e-300 && tn.is_finite() {
        Some(t_dir / tn)
    } else {
        None
    };
    let mut a_mat = Matrix3::zeros();
    let mut rhs = Vector3::zeros();
    let mut n = 0;
    for (i, (b1, b2)) in rays.b_1().iter().zip(rays.b_2()).enumerate() {
        if !used(mask, i) {
            continue;
        }
        let Some(c) = rays.centre(i) else {
            continue;
        };
        let p = r * b1;
        let a = p.cross(b2);
        let k = b2.dot(&(r * c).cross(&p)) + c.cross(b2).dot(&p);
        let w2 = match dir {
            Some(d) => {
                let q_1 = d.cross(&p).norm_squared();
                let q_2 = b2.cross(&d).norm_squared();
                1.0 / q_1 + 1.0 / q_2
            }
            None => 1.0,
        };
        if !(w2.is_finite() && a.iter().all(|v| v.is_finite()) && k.is_finite()) {
            continue;
        }
        a_mat += a * a.transpose() * w2;
        rhs -= a * (k * w2);
        n += 1;
    }
    if n < 3 {
        return None;
    }
    let t = a_mat.cholesky()?.solve(&rhs);
    t.iter().all(|v| v.is_finite()).then_some(t)
}

/// Scale `s` of `t = s d` for a fixed direction `d` and rotation, by linear
/// least squares in the inverse scale (module doc). `None` if undetermined.
pub fn scale_given_direction(
    rotation: &Rotation3<f64>,
    d: &Vector3<f64>,
    rays: &RayPairs,
    mask: Option<&[bool]>,
) -> Option<f64> {
    let r = rotation.matrix();
    let (mut num, mut den) = (0.0, 0.0);
    for (i, (b1, b2)) in rays.b_1().iter().zip(rays.b_2()).enumerate() {
        if !used(mask, i) {
            continue;
        }
        let Some(c) = rays.centre(i) else {
            continue;
        };
        let p = r * b1;
        let ad = p.cross(b2).dot(d);
        let k = b2.dot(&(r * c).cross(&p)) + c.cross(b2).dot(&p);
        let w2 = 1.0 / d.cross(&p).norm_squared() + 1.0 / b2.cross(d).norm_squared();
        if !(w2.is_finite() && ad.is_finite() && k.is_finite()) {
            continue;
        }
        num -= w2 * ad * k;
        den += w2 * k * k;
    }
    let inv = num / den;
    let s = 1.0 / inv.abs();
    (den > 0.0 && s.is_finite() && s > 0.0).then_some(s)
}

struct Normal {
    cost: f64,
    sum_sq: f64,
    num_used: usize,
    h: SMatrix<f64, 6, 6>,
    g: SVector<f64, 6>,
}

/// Normal equations over `(d_rot, d_dir (2), d_log_scale)` with
/// `t = s d`: `dt/d_dir = s B`, `dt/d_log_scale = t`.
fn accumulate(
    pose: &RelPose,
    basis: &Matrix3x2<f64>,
    rays: &RayPairs,
    mask: Option<&[bool]>,
    loss: &RobustLoss,
) -> Normal {
    let r = pose.rotation.matrix();
    let t = &pose.translation;
    let s_b = basis * t.norm();
    let mut out = Normal {
        cost: 0.0,
        sum_sq: 0.0,
        num_used: 0,
        h: SMatrix::zeros(),
        g: SVector::zeros(),
    };
    for (i, (p, q)) in rays.b_1().iter().zip(rays.b_2()).enumerate() {
        if !used(mask, i) {
            continue;
        }
        let Some(c) = rays.centre(i) else {
            continue;
        };
        let Some((res, jc)) = generalized_residual(r, t, p, &c, q, &c) else {
            continue;
        };
        let j_t = Vector3::new(jc[3], jc[4], jc[5]);
        let j_dir = s_b.tr_mul(&j_t);
        let j = SVector::<f64, 6>::new(jc[0], jc[1], jc[2], j_dir.x, j_dir.y, j_t.dot(t));
        let s = res * res;
        let (rho, w) = loss.evaluate(s);
        out.cost += rho;
        out.sum_sq += s;
        out.num_used += 1;
        for col in 0..6 {
            let wj = w * j[col];
            out.g[col] += wj * res;
            for row in col..6 {
                out.h[(row, col)] += wj * j[row];
            }
        }
    }
    for col in 0..6 {
        for row in 0..col {
            out.h[(row, col)] = out.h[(col, row)];
        }
    }
    out
}

/// The generalized refinement as an [`LmProblem`] (same engine settings as
/// the central one, `refine_central::lm_settings`).
struct GeneralizedLm<'a> {
    rays: &'a RayPairs<'a>,
    inliers: Option<&'a [bool]>,
    loss: &'a RobustLoss,
    opts: &'a GeneralizedRefineOptions,
    pose: RelPose,
    basis: Matrix3x2<f64>,
    cur: Normal,
    delta: SVector<f64, 6>,
}

impl LmProblem for GeneralizedLm<'_> {
    /// Marquardt damping `lambda max(H_kk, 1e-12) + 1e-18` on the diagonal.
    fn solve_damped(&mut self, lambda: f64) -> StepSolve {
        match lm::dense_damped_step(&self.cur.h, &self.cur.g, lambda, 1e-12, 1e-18) {
            Ok(delta) => {
                self.delta = delta;
                StepSolve::Solved
            }
            Err(e) => e,
        }
    }

    /// Accepted when the robust cost falls with at least 6 correspondences
    /// left; converged on the options' tolerances.
    fn try_step(&mut self) -> StepTrial {
        let delta = &self.delta;
        let s_old = self.pose.translation.norm();
        let d_old = self.pose.translation / s_old;
        let d_new = (d_old + self.basis * Vector2::new(delta[3], delta[4])).normalize();
        let s_new = s_old * delta[5].clamp(-2.0, 2.0).exp();
        let cand = RelPose {
            rotation: Rotation3::from_scaled_axis(Vector3::new(delta[0], delta[1], delta[2]))
                * self.pose.rotation,
            translation: d_new * s_new,
        };
        let cand_basis = tangent_basis(&d_new);
        let next = accumulate(&cand, &cand_basis, self.rays, self.inliers, self.loss);
        if !(next.num_used >= 6 && next.cost < self.cur.cost) {
            return StepTrial::Rejected;
        }
        let converged = self.cur.cost - next.cost <= self.opts.function_tolerance * self.cur.cost
            || delta.norm() <= self.opts.step_tolerance;
        self.pose = cand;
        self.basis = cand_basis;
        self.cur = next;
        StepTrial::Accepted { converged }
    }
}

/// Refines `pose0` with the true camera offsets of `rays` (correspondence
/// `i` seen by camera `cam_idx[i]` in both frame sets). `inliers` selects the correspondences (`None` = all); ones with an
/// out-of-range camera index or a non-finite residual are skipped.
///
/// The translation is parameterised as `t = s d`, `d` on the unit sphere
/// (tangent basis `refine_central::tangent_basis`) and `s = exp(log_scale)
/// > 0`: the sign of `t` is the one of `pose0` (cheirality-checked by the
/// central estimator or the 17-point solver) and cannot flip through zero
/// while the weakly observable scale is refined. With
/// `opts.init_translation`, `s` is first [`scale_given_direction`] along
/// `d = pose0.translation / |pose0.translation|`.
///
/// Errors: zero or non-finite initial translation, fewer than 6 usable correspondences, invalid loss
/// scale.
pub fn refine_generalized(
    pose0: &RelPose,
    rays: &RayPairs,
    inliers: Option<&[bool]>,
    opts: &GeneralizedRefineOptions,
) -> Result<GeneralizedEstimate, EstimateError> {
    if !opts.loss.is_valid() {
        return Err(EstimateError::Degenerate(
            "robust loss scale must be positive",
        ));
    }
    let tn = pose0.translation.norm();
    if !(tn.is_finite() && tn > 1e-300 && pose0.rotation.matrix().iter().all(|v| v.is_finite())) {
        return Err(EstimateError::Degenerate(
            "initial translation is zero or not finite",
        ));
    }
    let dir = pose0.translation / tn;
    let mut scale = tn;
    if opts.init_translation {
        if let Some(s) = scale_given_direction(&pose0.rotation, &dir, rays, inliers) {
            scale = s;
        }
    }
    let pose = RelPose {
        rotation: pose0.rotation,
        translation: dir * scale,
    };
    let loss = &opts.loss;
    let basis = tangent_basis(&dir);
    let cur = accumulate(&pose, &basis, rays, inliers, loss);
    if cur.num_used < 6 {
        return Err(EstimateError::TooFewPoints {
            got: cur.num_used,
            need: 6,
        });
    }
    let initial_cost = cur.cost;
    let mut lm = GeneralizedLm {
        rays,
        inliers,
        loss,
        opts,
        pose,
        basis,
        cur,
        delta: SVector::zeros(),
    };
    let report = lm::minimize(&mut lm, &lm_settings(opts.max_iterations));
    let (pose, cur, iterations) = (lm.pose, lm.cur, report.tries as usize);
    let residual_variance = cur.sum_sq / (cur.num_used.saturating_sub(6).max(1) as f64);
    let information = if residual_variance > 0.0 && residual_variance.is_finite() {
        cur.h / residual_variance
    } else {
        SMatrix::zeros()
    };
    let scale_m = pose.translation.norm();
    let pose_unit = RelPose {
        rotation: pose.rotation,
        translation: pose.translation / scale_m,
    };
    Ok(GeneralizedEstimate {
        pose,
        pose_unit,
        scale_m,
        cost: cur.cost,
        initial_cost,
        iterations,
        num_inliers: cur.num_used,
        information,
        residual_variance,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::geometry::epipolar_error::generalized_error_sq;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    /// Rotation difference in degrees, accurate near zero (unlike
    /// `angle_to`, whose acos loses ~1e-8 rad): `|A - B|_F = 2 sqrt 2 sin(theta / 2)`.
    pub(crate) fn rot_err_deg(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
        let d = (a.matrix() - b.matrix()).norm() / (2.0 * std::f64::consts::SQRT_2);
        (2.0 * d.min(1.0).asin()).to_degrees()
    }

    pub(crate) use crate::geometry::test_support::unit;

    pub(crate) fn tangent_noise(
        rng: &mut ChaCha8Rng,
        b: &Vector3<f64>,
        sigma: f64,
    ) -> Vector3<f64> {
        let n = Vector3::new(
            rng.sample::<f64, _>(StandardNormal),
            rng.sample(StandardNormal),
            rng.sample(StandardNormal),
        ) * sigma;
        (b + n - b * b.dot(&n)).normalize()
    }

    /// Rig of three cameras 0.1 m apart (front at the origin, side, rear).
    pub(crate) fn centres() -> Vec<Vector3<f64>> {
        vec![
            Vector3::zeros(),
            Vector3::new(0.08, 0.0, -0.06),
            Vector3::new(0.0, 0.0, -0.1),
        ]
    }

    /// Generalized scene: points 2-20 m around the rig in every direction,
    /// each seen by a random camera in both frame sets (rays from the true
    /// camera centre), tangent noise `sigma`.
    pub(crate) struct GenScene {
        pub b_1: Vec<Vector3<f64>>,
        pub b_2: Vec<Vector3<f64>>,
        pub cam: Vec<u8>,
        pub centres: Vec<Vector3<f64>>,
    }

    impl GenScene {
        pub(crate) fn rays(&self) -> RayPairs<'_> {
            RayPairs::new(&self.b_1, &self.b_2, &self.cam, &self.centres).unwrap()
        }
    }

    pub(crate) fn gen_scene(
        rng: &mut ChaCha8Rng,
        n: usize,
        sigma: f64,
        truth: RelPose,
    ) -> GenScene {
        let centres = centres();
        let mut s = GenScene {
            b_1: Vec::new(),
            b_2: Vec::new(),
            cam: Vec::new(),
            centres: centres.clone(),
        };
        for i in 0..n {
            let k = (i % 3) as u8;
            let c = centres[usize::from(k)];
            let x_1 = unit(rng) * rng.gen_range(2.0..20.0);
            let x_2 = truth.transform(&x_1);
            s.b_1
                .push(tangent_noise(rng, &(x_1 - c).normalize(), sigma));
            s.b_2
                .push(tangent_noise(rng, &(x_2 - c).normalize(), sigma));
            s.cam.push(k);
        }
        s
    }

    pub(crate) fn random_motion(rng: &mut ChaCha8Rng) -> RelPose {
        RelPose {
            rotation: Rotation3::from_scaled_axis(unit(rng) * rng.gen_range(0.05..0.2)),
            translation: unit(rng) * rng.gen_range(0.2..0.5),
        }
    }

    #[test]
    fn generalized_constraint_signs() {
        // Exact data satisfies g = 0 with the signs of the module doc; the
        // flipped signs of the moment terms do not.
        let mut rng = ChaCha8Rng::seed_from_u64(20);
        let truth = random_motion(&mut rng);
        let s = gen_scene(&mut rng, 30, 0.0, truth);
        let r = truth.rotation.matrix();
        let mut flipped = 0.0;
        for i in 0..30 {
            let c = s.centres[usize::from(s.cam[i])];
            let (b1, b2) = (s.b_1[i], s.b_2[i]);
            let (m1, m2) = (c.cross(&b1), c.cross(&b2));
            let e = truth.translation.cross_matrix() * r;
            let g = b2.dot(&(e * b1)) + b2.dot(&(r * m1)) + m2.dot(&(r * b1));
            assert!(g.abs() < 1e-14, "{g}");
            flipped += (b2.dot(&(e * b1)) - b2.dot(&(r * m1)) - m2.dot(&(r * b1))).abs();
            assert!(generalized_error_sq(&truth, &b1, &c, &b2, &c) < 1e-26);
        }
        assert!(flipped > 1e-4);
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let truth = random_motion(&mut rng);
        let s = gen_scene(&mut rng, 15, 3e-3, truth);
        let pose = RelPose {
            rotation: Rotation3::from_scaled_axis(unit(&mut rng) * 0.01) * truth.rotation,
            translation: truth.translation + unit(&mut rng) * 0.02,
        };
        let h = 1e-7;
        for i in 0..15 {
            let c = s.centres[usize::from(s.cam[i])];
            let r = *pose.rotation.matrix();
            let (res, j) =
                generalized_residual(&r, &pose.translation, &s.b_1[i], &c, &s.b_2[i], &c).unwrap();
            let err = generalized_error_sq(&pose, &s.b_1[i], &c, &s.b_2[i], &c);
            assert!((res * res - err).abs() < 1e-12 * err + 1e-20);
            for k in 0..6 {
                let f = |sign: f64| {
                    let mut d = [0.0; 6];
                    d[k] = sign * h;
                    let rr =
                        Rotation3::from_scaled_axis(Vector3::new(d[0], d[1], d[2])) * pose.rotation;
                    let tt = pose.translation + Vector3::new(d[3], d[4], d[5]);
                    generalized_residual(rr.matrix(), &tt, &s.b_1[i], &c, &s.b_2[i], &c)
                        .unwrap()
                        .0
                };
                let num = (f(1.0) - f(-1.0)) / (2.0 * h);
                assert!(
                    (num - j[k]).abs() < 1e-5 * (1.0 + j[k].abs()),
                    "k={k} {num} {}",
                    j[k]
                );
            }
        }
    }

    #[test]
    fn linear_translation_exact_given_rotation() {
        let mut rng = ChaCha8Rng::seed_from_u64(22);
        for _ in 0..10 {
            let truth = random_motion(&mut rng);
            let s = gen_scene(&mut rng, 60, 0.0, truth);
            let t = translation_given_rotation(
                &truth.rotation,
                &truth.translation.normalize(),
                &s.rays(),
                None,
            )
            .unwrap();
            assert!(
                (t - truth.translation).norm() < 1e-9,
                "{t} {}",
                truth.translation
            );
        }
    }

    #[test]
    fn noise_free_refinement_recovers_metric_motion() {
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        for _ in 0..5 {
            let truth = random_motion(&mut rng);
            let s = gen_scene(&mut rng, 90, 0.0, truth);
            // Spherical-like start: perturbed rotation, unit direction.
            let start = RelPose {
                rotation: Rotation3::from_scaled_axis(unit(&mut rng) * 0.005) * truth.rotation,
                translation: (truth.translation.normalize() + unit(&mut rng) * 0.02).normalize(),
            };
            let out = refine_generalized(&start, &s.rays(), None, &Default::default()).unwrap();
            assert!(
                rot_err_deg(&out.pose.rotation, &truth.rotation) < 1e-6,
                "{out:?}"
            );
            assert!((out.pose.translation - truth.translation).norm() < 1e-6);
            assert!((out.scale_m - truth.translation.norm()).abs() < 1e-6);
            assert!((out.pose_unit.translation.norm() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn noisy_refinement_accuracy() {
        let mut rng = ChaCha8Rng::seed_from_u64(24);
        let sigma = 1.0 / 380.0;
        let mut rot = Vec::new();
        let mut tdir = Vec::new();
        for _ in 0..10 {
            let truth = random_motion(&mut rng);
            let s = gen_scene(&mut rng, 600, sigma, truth);
            let start = RelPose {
                rotation: Rotation3::from_scaled_axis(unit(&mut rng) * 0.005) * truth.rotation,
                translation: truth.translation.normalize(),
            };
            let out = refine_generalized(&start, &s.rays(), None, &Default::default()).unwrap();
            rot.push(out.pose.rotation_error_deg(&truth));
            tdir.push(out.pose_unit.translation_dir_error_deg(&truth));
            assert!(out.information.cholesky().is_some());
        }
        rot.sort_by(f64::total_cmp);
        tdir.sort_by(f64::total_cmp);
        assert!(rot[5] < 0.05, "rotation {rot:?}");
        assert!(tdir[5] < 1.0, "direction {tdir:?}");
    }

    #[test]
    fn degenerate_inputs() {
        let mut rng = ChaCha8Rng::seed_from_u64(25);
        let truth = random_motion(&mut rng);
        let s = gen_scene(&mut rng, 10, 0.0, truth);
        let o = GeneralizedRefineOptions::default();
        let r = |b_1: &[Vector3<f64>], cam: &[u8], mask: Option<&[bool]>| {
            RayPairs::new(b_1, &s.b_2, cam, &s.centres)
                .and_then(|rays| refine_generalized(&truth, &rays, mask, &o))
        };
        assert!(matches!(
            r(&s.b_1[..9], &s.cam, None),
            Err(EstimateError::LengthMismatch { .. })
        ));
        assert!(matches!(
            r(&s.b_1, &s.cam[..9], None),
            Err(EstimateError::LengthMismatch { .. })
        ));
        let mask = [true; 5];
        assert!(matches!(
            r(&s.b_1, &s.cam, Some(&mask)),
            Err(EstimateError::TooFewPoints { .. })
        ));
        // Out-of-range camera indices are skipped.
        let bad_cam = vec![7u8; 10];
        assert!(matches!(
            r(&s.b_1, &bad_cam, None),
            Err(EstimateError::TooFewPoints { got: 0, .. })
        ));
        let nan = vec![Vector3::new(f64::NAN, 0.0, 1.0); 10];
        assert!(r(&nan, &s.cam, None).is_err());
        let nan_pose = RelPose {
            translation: Vector3::new(f64::NAN, 0.0, 0.0),
            ..truth
        };
        assert!(refine_generalized(&nan_pose, &s.rays(), None, &o).is_err());
    }
}
