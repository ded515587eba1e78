//! Rotation-only hand-eye calibration of a rigid multi-camera rig from
//! motion alone (paper Sec. III-B): estimates `R_rig_cam` of camera k from
//! pairs of rotations measured independently by the reference camera (the
//! rig) and by camera k between the same two instants.
//!
//! # Convention
//! `A_i = R_2_1` of the rig (reference camera) for measurement i, `B_i =
//! R_2_1` of camera k in camera k's own frame. A point satisfies
//! `X_rig = R_rig_cam X_cam` at both instants, so
//! `B_i = R_cam_rig A_i R_rig_cam`, i.e. with `X = R_rig_cam`
//! ```text
//! X B_i = A_i X          (AX = XB on SO(3))
//! ```
//! Rotation vectors are conjugated the same way: `alpha_i = log A_i`,
//! `beta_i = log B_i`, `alpha_i = X beta_i`. Only the rotation axes carry
//! information about X; rotations about a single axis leave the rotation
//! about that axis unobservable.
//!
//! # Closed form (Park & Martin 1994)
//! `M = sum_i beta_i alpha_i^T`, `X = (M^T M)^(-1/2) M^T` — the orthogonal
//! polar factor of `M^T`, i.e. the least-squares rotation aligning the
//! `beta_i` to the `alpha_i` (large rotations weigh more, which matches a
//! constant angular noise). With the eigen-decomposition
//! `M^T M = sum_j lambda_j v_j v_j^T` (nalgebra `SymmetricEigen`, with the
//! eigenvalues recomputed as Rayleigh quotients `|M v_j|^2` and the result
//! verified, because `SymmetricEigen` can mis-pair eigenvalues and vectors,
//! nalgebra issue #1109) and `u_j = M v_j / sqrt(lambda_j)`,
//! `X = sum_j v_j u_j^T`. The third pair is completed by cross products
//! (`v_3 = v_1 x v_2`, `u_3 = u_1 x u_2`), which (a) makes two distinct
//! rotation axes sufficient (then `lambda_3 = 0` and the inverse square root
//! does not exist) and (b) guarantees `det X = +1` when noise makes
//! `det M < 0`; otherwise it equals the formula above exactly. The problem
//! is rejected as degenerate when `sqrt(lambda_2 / lambda_1) <
//! MIN_AXIS_SPREAD` (this ratio is about the mean squared angle between the
//! rotation axes, so the threshold means an axis spread of roughly 2 deg).
//! Measurements with an angle within 0.1 rad of 180 deg are skipped by the
//! closed form: there the sign of the rotation vector flips under noise.
//!
//! # Refinement
//! Residual `r_i = log(A_i^T X B_i X^T)` (rotation vector, zero when
//! `X B_i X^T = A_i`). With the left perturbation `X <- exp(delta) X` and
//! `C_i = X B_i X^T`: `A_i^T exp(delta) C_i exp(-delta) = E_i exp((C_i^T - I)
//! delta)` to first order, so `dr_i/d delta = J_r^-1(r_i) (C_i^T - I)` with
//! the SO(3) right-Jacobian inverse `J_r^-1(phi) = I + [phi]x/2 + (1/t^2 -
//! (1 + cos t) / (2 t sin t)) [phi]x^2`, `t = |phi|`. Levenberg-Marquardt on
//! the Huber cost `sum rho(|r_i|)`, as iteratively reweighted least squares
//! with the Huber threshold at 3 robust sigmas (sigma from the median
//! residual norm, whose ratio to sigma is 1.538 for 3-D Gaussian residuals).
//! Huber alone still lets each gross outlier pull with a bounded force, so
//! after convergence sigma is re-estimated and a second round truncates the
//! loss at 6 sigmas (zero weight beyond: outliers no longer bias X).
//!
//! Hand-written: a few dozen lines of nalgebra; no Rust crate offers
//! hand-eye calibration. Offline code (calibration), so it allocates one
//! buffer per call for the median.

use nalgebra::{Matrix3, Rotation3, SymmetricEigen, UnitQuaternion, Vector3};

use crate::geometry::EstimateError;

/// Smallest accepted `sqrt(lambda_2 / lambda_1)` (see module doc).
const MIN_AXIS_SPREAD: f64 = 1e-3;
/// Measurements closer than this (rad) to a half turn are skipped by the
/// closed form.
const NEAR_HALF_TURN: f64 = 0.1;
/// Huber threshold in robust sigmas, and its floor in radians.
const HUBER_SIGMAS: f64 = 3.0;
const HUBER_MIN_RAD: f64 = 1e-6;
/// Second round: residuals beyond this many robust sigmas (and beyond the
/// floor, in radians) get zero weight.
const REJECT_SIGMAS: f64 = 6.0;
const REJECT_MIN_RAD: f64 = 1e-4;
/// Median of the norm of a 3-D standard normal vector.
const CHI3_MEDIAN: f64 = 1.5382;
const MAX_ITERS: usize = 50;

/// Park & Martin (1994) closed form on SO(3): `alpha_i = log(A_i)`,
/// `beta_i = log(B_i)`, `M = sum beta_i alpha_i^T`, `X = (M^T M)^(-1/2) M^T`,
/// with `X = R_rig_cam`, `A_i` the rig's and `B_i` the camera's rotations.
/// Needs >= 2 non-parallel rotation axes; else `Err(Degenerate)`.
pub fn hand_eye_rotation_park_martin(
    a: &[Rotation3<f64>],
    b: &[Rotation3<f64>],
) -> Result<Rotation3<f64>, EstimateError> {
    validate(a, b)?;
    let mut m = Matrix3::zeros();
    let mut used = 0;
    for (ai, bi) in a.iter().zip(b) {
        let alpha = log_so3(ai);
        let beta = log_so3(bi);
        let near_half_turn = std::f64::consts::PI - NEAR_HALF_TURN;
        if alpha.norm() > near_half_turn || beta.norm() > near_half_turn {
            continue;
        }
        m += beta * alpha.transpose();
        used += 1;
    }
    if used < 2 {
        return Err(EstimateError::TooFewPoints { got: used, need: 2 });
    }
    let ([v1, v2, _], [l1, l2, _]) = principal_axes(&m)?;
    if !(l1.is_finite() && l1 > 0.0) {
        return Err(EstimateError::Degenerate("all rotations are the identity"));
    }
    let spread = (l2 / l1).sqrt();
    if !(spread.is_finite() && spread >= MIN_AXIS_SPREAD) {
        return Err(EstimateError::Degenerate(
            "rotation axes are parallel: need rotations about two different axes",
        ));
    }
    let u1 = (m * v1) / l1.sqrt();
    let u2 = (m * v2) / l2.sqrt();
    // Re-orthonormalise (Gram-Schmidt) against rounding, then complete.
    let u1 = u1.normalize();
    let u2 = (u2 - u1 * u1.dot(&u2)).normalize();
    let v2 = (v2 - v1 * v1.dot(&v2)).normalize();
    let v3 = v1.cross(&v2);
    let u3 = u1.cross(&u2);
    let x = v1 * u1.transpose() + v2 * u2.transpose() + v3 * u3.transpose();
    if !x.iter().all(|v| v.is_finite()) {
        return Err(EstimateError::Degenerate("closed form is not finite"));
    }
    Ok(Rotation3::from_matrix_unchecked(x))
}

/// Robust (Huber) Levenberg-Marquardt refinement on SO(3) of
/// `sum rho(|log(A_i^T X B_i X^T)|)`, starting at `x0`. Returns the rotation
/// and the RMS residual angle in degrees over all measurements (outliers
/// included, so a large value flags bad measurements).
pub fn refine_hand_eye_rotation(
    a: &[Rotation3<f64>],
    b: &[Rotation3<f64>],
    x0: &Rotation3<f64>,
) -> Result<(Rotation3<f64>, f64), EstimateError> {
    validate(a, b)?;
    if !is_rotation(x0) {
        return Err(EstimateError::Degenerate(
            "initial rotation is not a rotation",
        ));
    }
    // Observability: the unweighted normal matrix at x0 must have full rank.
    let mut h0 = Matrix3::zeros();
    for (ai, bi) in a.iter().zip(b) {
        let (_, jac) = residual(ai, bi, x0);
        h0 += jac.transpose() * jac;
    }
    // h0 is symmetric PSD: its singular values are its eigenvalues.
    let sv = h0
        .try_svd(false, false, f64::EPSILON, 500)
        .ok_or(EstimateError::Degenerate("SVD did not converge"))?
        .singular_values;
    let (lmin, lmax) = (sv.min(), sv.max());
    if !(lmax.is_finite() && lmax > 0.0) {
        return Err(EstimateError::Degenerate("all rotations are the identity"));
    }
    let spread = lmin / lmax;
    if !(spread.is_finite() && spread >= MIN_AXIS_SPREAD) {
        return Err(EstimateError::Degenerate(
            "rotation axes are parallel: need rotations about two different axes",
        ));
    }

    let mut x = *x0;
    let mut norms = vec![0.0; a.len()];
    for round in 0..2 {
        for (n, (ai, bi)) in norms.iter_mut().zip(a.iter().zip(b)) {
            *n = residual(ai, bi, &x).0.norm();
        }
        norms.sort_by(f64::total_cmp);
        let sigma = norms[norms.len() / 2] / CHI3_MEDIAN;
        let loss = Loss {
            k: (HUBER_SIGMAS * sigma).max(HUBER_MIN_RAD),
            cutoff: if round == 0 {
                f64::INFINITY
            } else {
                (REJECT_SIGMAS * sigma).max(REJECT_MIN_RAD)
            },
        };
        x = robust_lm(a, b, x, &loss);
    }
    let sum_sq: f64 = a
        .iter()
        .zip(b)
        .map(|(ai, bi)| residual(ai, bi, &x).0.norm_squared())
        .sum();
    let rms_deg = (sum_sq / a.len() as f64).sqrt().to_degrees();
    if !(rms_deg.is_finite() && is_rotation(&x)) {
        return Err(EstimateError::Degenerate("refinement diverged"));
    }
    Ok((x, rms_deg))
}

/// Park & Martin closed form followed by the robust refinement.
pub fn calibrate_rotation(
    a: &[Rotation3<f64>],
    b: &[Rotation3<f64>],
) -> Result<(Rotation3<f64>, f64), EstimateError> {
    let x0 = hand_eye_rotation_park_martin(a, b)?;
    refine_hand_eye_rotation(a, b, &x0)
}

/// Eigenvectors `v_j` of `M^T M`, sorted by decreasing eigenvalue
/// `lambda_j = |M v_j|^2` (the Rayleigh quotient, recomputed from the vector:
/// nalgebra's `SymmetricEigen` can return eigenvalues paired with the wrong
/// eigenvectors, nalgebra issue #1109). The decomposition is verified and
/// replaced by the SVD of `M` if it is not accurate.
fn principal_axes(m: &Matrix3<f64>) -> Result<([Vector3<f64>; 3], [f64; 3]), EstimateError> {
    let mtm = m.transpose() * m;
    let scale = mtm.norm();
    let from_eigen = SymmetricEigen::try_new(mtm, f64::EPSILON, 500).map(|e| e.eigenvectors);
    let accurate = |v: &Matrix3<f64>| {
        (0..3).all(|j| {
            let vj = v.column(j);
            let lj = (m * vj).norm_squared();
            (mtm * vj - vj * lj).norm() <= 1e-9 * scale
        }) && (v.transpose() * v - Matrix3::identity()).amax() < 1e-9
    };
    let vecs = match from_eigen {
        Some(v) if accurate(&v) => v,
        _ => m
            .try_svd(false, true, f64::EPSILON, 500)
            .and_then(|svd| svd.v_t)
            .map(|v_t| v_t.transpose())
            .ok_or(EstimateError::Degenerate("eigen-decomposition failed"))?,
    };
    let mut axes = [Vector3::zeros(); 3];
    let mut lambdas = [0.0; 3];
    for j in 0..3 {
        axes[j] = vecs.column(j).into_owned();
        lambdas[j] = (m * axes[j]).norm_squared();
    }
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| lambdas[j].total_cmp(&lambdas[i]));
    Ok((order.map(|i| axes[i]), order.map(|i| lambdas[i])))
}

fn validate(a: &[Rotation3<f64>], b: &[Rotation3<f64>]) -> Result<(), EstimateError> {
    if a.len() != b.len() {
        return Err(EstimateError::LengthMismatch {
            len_1: a.len(),
            len_2: b.len(),
        });
    }
    if a.len() < 2 {
        return Err(EstimateError::TooFewPoints {
            got: a.len(),
            need: 2,
        });
    }
    for (index, (ai, bi)) in a.iter().zip(b).enumerate() {
        if !(is_rotation(ai) && is_rotation(bi)) {
            return Err(EstimateError::InvalidRotation { index });
        }
    }
    Ok(())
}

/// Finite and orthonormal with determinant +1 (to 1e-6).
fn is_rotation(r: &Rotation3<f64>) -> bool {
    let m = r.matrix();
    m.iter().all(|v| v.is_finite())
        && (m.transpose() * m - Matrix3::identity()).amax() < 1e-6
        && (m.determinant() - 1.0).abs() < 1e-6
}

/// Residual `log(A^T X B X^T)` and its Jacobian w.r.t. a left perturbation of X.
fn residual(
    a: &Rotation3<f64>,
    b: &Rotation3<f64>,
    x: &Rotation3<f64>,
) -> (Vector3<f64>, Matrix3<f64>) {
    let c = x * b * x.inverse();
    let r = log_so3(&(a.inverse() * c));
    let jac = right_jacobian_inv(&r) * (c.matrix().transpose() - Matrix3::identity());
    (r, jac)
}

/// Rotation vector of `r`. Through the unit quaternion, whose angle is an
/// `atan2`: `Rotation3::scaled_axis` takes `acos((trace - 1) / 2)`, which is
/// NaN when rounding pushes the trace of a near-identity rotation above 3.
fn log_so3(r: &Rotation3<f64>) -> Vector3<f64> {
    UnitQuaternion::from_rotation_matrix(r).scaled_axis()
}

/// `J_r^-1(phi) = I + [phi]x / 2 + (1/t^2 - (1 + cos t) / (2 t sin t)) [phi]x^2`.
fn right_jacobian_inv(phi: &Vector3<f64>) -> Matrix3<f64> {
    let t = phi.norm();
    let k = phi.cross_matrix();
    let coef = if t < 1e-4 {
        1.0 / 12.0 + t * t / 720.0
    } else {
        1.0 / (t * t) - (1.0 + t.cos()) / (2.0 * t * t.sin())
    };
    Matrix3::identity() + k * 0.5 + k * k * coef
}

/// Huber loss with threshold `k`, optionally truncated (constant, weight 0)
/// beyond `cutoff`.
struct Loss {
    k: f64,
    cutoff: f64,
}

impl Loss {
    /// (cost, IRLS weight) of a residual norm `e`.
    fn eval(&self, e: f64) -> (f64, f64) {
        let k = self.k;
        let e_capped = e.min(self.cutoff);
        let cost = if e_capped <= k {
            0.5 * e_capped * e_capped
        } else {
            k * (e_capped - 0.5 * k)
        };
        let weight = if e > self.cutoff {
            0.0
        } else if e <= k {
            1.0
        } else {
            k / e
        };
        (cost, weight)
    }
}

fn robust_cost(a: &[Rotation3<f64>], b: &[Rotation3<f64>], x: &Rotation3<f64>, loss: &Loss) -> f64 {
    a.iter()
        .zip(b)
        .map(|(ai, bi)| loss.eval(residual(ai, bi, x).0.norm()).0)
        .sum()
}

/// Levenberg-Marquardt with IRLS weights for a fixed loss.
fn robust_lm(
    a: &[Rotation3<f64>],
    b: &[Rotation3<f64>],
    mut x: Rotation3<f64>,
    loss: &Loss,
) -> Rotation3<f64> {
    let mut cost = robust_cost(a, b, &x, loss);
    let mut lambda = 1e-6;
    for _ in 0..MAX_ITERS {
        let mut h = Matrix3::zeros();
        let mut g = Vector3::zeros();
        for (ai, bi) in a.iter().zip(b) {
            let (r, jac) = residual(ai, bi, &x);
            let w = loss.eval(r.norm()).1;
            h += jac.transpose() * jac * w;
            g += jac.transpose() * r * w;
        }
        let mut improved = false;
        for _ in 0..10 {
            let mut damped = h;
            for d in 0..3 {
                damped[(d, d)] *= 1.0 + lambda;
            }
            let Some(step) = damped.cholesky().map(|c| -c.solve(&g)) else {
                lambda *= 10.0;
                continue;
            };
            let trial = Rotation3::from_scaled_axis(step) * x;
            let trial_cost = robust_cost(a, b, &trial, loss);
            if trial_cost.is_finite() && trial_cost <= cost {
                let done = step.norm() < 1e-13 || cost - trial_cost <= 1e-16 * cost;
                x = trial;
                cost = trial_cost;
                lambda = (lambda * 0.1).max(1e-12);
                improved = !done;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal, UnitSphere};

    fn random_rotation(rng: &mut ChaCha8Rng, min_deg: f64, max_deg: f64) -> Rotation3<f64> {
        let axis = Vector3::from(UnitSphere.sample(rng));
        let angle = rng.gen_range(min_deg..max_deg).to_radians();
        Rotation3::from_scaled_axis(axis * angle)
    }

    fn noise(rng: &mut ChaCha8Rng, sigma_deg: f64) -> Rotation3<f64> {
        let n = Normal::new(0.0, sigma_deg.to_radians()).unwrap();
        Rotation3::from_scaled_axis(Vector3::new(n.sample(rng), n.sample(rng), n.sample(rng)))
    }

    /// `n` measurements for `X = R_rig_cam`: rig rotations A_i and camera
    /// rotations `B_i = X^T A_i X`, each perturbed by `sigma_deg` per axis.
    fn measurements(
        rng: &mut ChaCha8Rng,
        x: &Rotation3<f64>,
        n: usize,
        sigma_deg: f64,
    ) -> (Vec<Rotation3<f64>>, Vec<Rotation3<f64>>) {
        let mut a = Vec::new();
        let mut b = Vec::new();
        for _ in 0..n {
            let ai = random_rotation(rng, 5.0, 60.0);
            let bi = x.inverse() * ai * x;
            a.push(noise(rng, sigma_deg) * ai);
            b.push(noise(rng, sigma_deg) * bi);
        }
        (a, b)
    }

    fn err_deg(x: &Rotation3<f64>, y: &Rotation3<f64>) -> f64 {
        log_so3(&(x.inverse() * y)).norm().to_degrees()
    }

    #[test]
    fn log_is_finite_near_identity() {
        // Rotation3::angle (acos of the trace) is NaN for some of these.
        let mut rng = ChaCha8Rng::seed_from_u64(10);
        for _ in 0..1000 {
            let r = random_rotation(&mut rng, 0.0, 1e-6);
            let w = log_so3(&r);
            assert!(w.iter().all(|v| v.is_finite()));
            assert!((Rotation3::from_scaled_axis(w).matrix() - r.matrix()).amax() < 1e-15);
        }
    }

    #[test]
    fn exact_recovery_and_convention() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..20 {
            let x = random_rotation(&mut rng, 0.0, 179.0);
            let (a, b) = measurements(&mut rng, &x, 10, 0.0);
            // The convention itself: X B_i = A_i X.
            for (ai, bi) in a.iter().zip(&b) {
                assert!(((x * bi).matrix() - (ai * x).matrix()).amax() < 1e-12);
            }
            let pm = hand_eye_rotation_park_martin(&a, &b).unwrap();
            assert!(err_deg(&pm, &x) < 1e-9, "{}", err_deg(&pm, &x));
            let (refined, rms) = calibrate_rotation(&a, &b).unwrap();
            assert!(err_deg(&refined, &x) < 1e-9);
            assert!(rms < 1e-9);
            // Swapping the roles gives the inverse: the convention matters.
            let swapped = hand_eye_rotation_park_martin(&b, &a).unwrap();
            assert!(err_deg(&swapped, &x.inverse()) < 1e-9);
            if log_so3(&x).norm() > 1e-3 {
                assert!(err_deg(&swapped, &x) > 1e-3);
            }
        }
    }

    #[test]
    fn rotation_maps_camera_bearings_into_the_rig() {
        // End to end: a point seen by camera k before/after a rig motion.
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let r_rig_cam = random_rotation(&mut rng, 30.0, 150.0);
        let mut a = Vec::new();
        let mut b = Vec::new();
        for _ in 0..5 {
            let r_2_1_rig = random_rotation(&mut rng, 5.0, 40.0);
            // Camera k's own R_2_1: X_cam2 = R_cam_rig R_rig2_rig1 R_rig_cam X_cam1.
            let r_2_1_cam = r_rig_cam.inverse() * r_2_1_rig * r_rig_cam;
            let p_cam1 = Vector3::new(0.3, -0.2, 4.0);
            let p_rig2 = r_2_1_rig * (r_rig_cam * p_cam1);
            assert!((r_rig_cam * (r_2_1_cam * p_cam1) - p_rig2).norm() < 1e-12);
            a.push(r_2_1_rig);
            b.push(r_2_1_cam);
        }
        let x = hand_eye_rotation_park_martin(&a, &b).unwrap();
        assert!(err_deg(&x, &r_rig_cam) < 1e-9);
    }

    #[test]
    fn two_axes_are_enough() {
        // Rotations about only two axes: M has rank 2, lambda_3 = 0.
        let x = Rotation3::from_euler_angles(0.3, -1.2, 2.0);
        let mut a = Vec::new();
        for k in 1..=4 {
            let angle = 0.1 * f64::from(k);
            a.push(Rotation3::from_scaled_axis(Vector3::x() * angle));
            a.push(Rotation3::from_scaled_axis(
                Vector3::new(1.0, 1.0, 0.0).normalize() * angle,
            ));
        }
        let b: Vec<_> = a.iter().map(|ai| x.inverse() * ai * x).collect();
        let pm = hand_eye_rotation_park_martin(&a, &b).unwrap();
        assert!(err_deg(&pm, &x) < 1e-9, "{}", err_deg(&pm, &x));
        assert!((pm.matrix().determinant() - 1.0).abs() < 1e-12);
        let (refined, _) = calibrate_rotation(&a, &b).unwrap();
        assert!(err_deg(&refined, &x) < 1e-9);
        // Exactly two measurements.
        let pm2 = hand_eye_rotation_park_martin(&a[..2], &b[..2]).unwrap();
        assert!(err_deg(&pm2, &x) < 1e-9);
    }

    /// Mean and max error (deg) of Park-Martin and of the refined result,
    /// and the mean RMS residual, over `trials` problems of 40 measurements.
    fn accuracy(seed: u64, trials: usize, sigma_a: f64, sigma_b: f64) -> [f64; 5] {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut s = [0.0; 5];
        for _ in 0..trials {
            let x = random_rotation(&mut rng, 0.0, 179.0);
            let (mut a, mut b) = measurements(&mut rng, &x, 40, 0.0);
            for (ai, bi) in a.iter_mut().zip(b.iter_mut()) {
                *ai = noise(&mut rng, sigma_a) * *ai;
                *bi = noise(&mut rng, sigma_b) * *bi;
            }
            let pm = err_deg(&hand_eye_rotation_park_martin(&a, &b).unwrap(), &x);
            let (refined, rms) = calibrate_rotation(&a, &b).unwrap();
            let re = err_deg(&refined, &x);
            s[0] += pm / trials as f64;
            s[1] = s[1].max(pm);
            s[2] += re / trials as f64;
            s[3] = s[3].max(re);
            s[4] += rms / trials as f64;
        }
        s
    }

    #[test]
    fn noisy_accuracy() {
        // 0.2 deg per axis on every A_i and on every B_i (0.49 deg relative).
        let s = accuracy(3, 50, 0.2, 0.2);
        println!("0.2 deg/axis on A and B: park-martin mean {:.3} max {:.3}, refined mean {:.3} max {:.3} deg, rms {:.3} deg", s[0], s[1], s[2], s[3], s[4]);
        assert!(s[1] < 0.4 && s[3] < 0.4 && s[2] < 0.25, "{s:?}");
        // RMS residual at the estimate ~ sqrt(2 * 3) * 0.2 deg.
        assert!((s[4] - 0.49).abs() < 0.05, "{s:?}");
        // 0.2 deg RMS angle (0.115 deg per axis) on B only.
        let s = accuracy(4, 50, 0.0, 0.2 / 3f64.sqrt());
        println!("0.2 deg rms on B only:   park-martin mean {:.3} max {:.3}, refined mean {:.3} max {:.3} deg, rms {:.3} deg", s[0], s[1], s[2], s[3], s[4]);
        assert!(s[1] < 0.15 && s[3] < 0.15 && s[2] < 0.08, "{s:?}");
    }

    #[test]
    fn robust_to_a_few_bad_measurements() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let (mut pm_max, mut ref_max, mut clean_max) = (0.0f64, 0.0f64, 0.0f64);
        let mut excess_max = f64::MIN;
        for _ in 0..20 {
            let x = random_rotation(&mut rng, 0.0, 179.0);
            let (mut a, mut b) = measurements(&mut rng, &x, 40, 0.2);
            let clean = err_deg(&calibrate_rotation(&a, &b).unwrap().0, &x);
            // 4 of 44 camera rotations are wrong (e.g. a failed 5-point solve).
            for _ in 0..4 {
                let ai = random_rotation(&mut rng, 5.0, 60.0);
                a.push(ai);
                b.push(random_rotation(&mut rng, 10.0, 40.0) * x.inverse() * ai * x);
            }
            let pm = err_deg(&hand_eye_rotation_park_martin(&a, &b).unwrap(), &x);
            let (refined, rms) = calibrate_rotation(&a, &b).unwrap();
            let re = err_deg(&refined, &x);
            pm_max = pm_max.max(pm);
            ref_max = ref_max.max(re);
            clean_max = clean_max.max(clean);
            excess_max = excess_max.max(re - clean);
            assert!(rms > 2.0, "outliers show in the RMS: {rms}");
        }
        println!("with 4/44 outliers: park-martin max {pm_max:.3}, refined max {ref_max:.3} deg (without the outliers: {clean_max:.3}, worst excess {excess_max:.3})");
        assert!(ref_max < 0.5 && excess_max < 0.05, "{ref_max} {excess_max}");
        assert!(pm_max > 3.0 * ref_max);
    }

    #[test]
    fn near_half_turn_measurements() {
        // Noise flips the rotation vector of a ~180 deg rotation; the closed
        // form skips those, the refinement handles them.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let x = Rotation3::from_euler_angles(0.2, 0.5, -2.5);
        let (mut a, mut b) = measurements(&mut rng, &x, 30, 0.2);
        for _ in 0..10 {
            let axis = Vector3::from(UnitSphere.sample(&mut rng));
            let ai = Rotation3::from_scaled_axis(axis * (std::f64::consts::PI - 1e-3));
            a.push(noise(&mut rng, 0.2) * ai);
            b.push(noise(&mut rng, 0.2) * x.inverse() * ai * x);
        }
        let (refined, rms) = calibrate_rotation(&a, &b).unwrap();
        assert!(err_deg(&refined, &x) < 0.2);
        assert!(rms < 1.0, "{rms}");
    }

    #[test]
    fn single_axis_is_degenerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let x = Rotation3::from_euler_angles(0.1, 0.2, 0.3);
        let axis = Vector3::new(0.2, -0.5, 1.0).normalize();
        for sigma in [0.0, 0.2] {
            let mut a = Vec::new();
            let mut b = Vec::new();
            for _ in 0..40 {
                let ai = Rotation3::from_scaled_axis(axis * rng.gen_range(-0.7..0.7));
                a.push(noise(&mut rng, sigma) * ai);
                b.push(noise(&mut rng, sigma) * x.inverse() * ai * x);
            }
            assert!(matches!(
                hand_eye_rotation_park_martin(&a, &b),
                Err(EstimateError::Degenerate(_))
            ));
            assert!(matches!(
                calibrate_rotation(&a, &b),
                Err(EstimateError::Degenerate(_))
            ));
            assert!(matches!(
                refine_hand_eye_rotation(&a, &b, &x),
                Err(EstimateError::Degenerate(_))
            ));
        }
        // Identity rotations carry no information.
        let id = vec![Rotation3::identity(); 5];
        assert!(matches!(
            calibrate_rotation(&id, &id),
            Err(EstimateError::Degenerate(_))
        ));
    }

    #[test]
    fn bad_input_is_an_error() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let x = Rotation3::from_euler_angles(0.1, 0.2, 0.3);
        let (a, mut b) = measurements(&mut rng, &x, 10, 0.0);
        assert_eq!(
            calibrate_rotation(&a, &b[..9]),
            Err(EstimateError::LengthMismatch {
                len_1: 10,
                len_2: 9
            })
        );
        assert_eq!(
            hand_eye_rotation_park_martin(&a[..1], &b[..1]),
            Err(EstimateError::TooFewPoints { got: 1, need: 2 })
        );
        assert!(calibrate_rotation(&[], &[]).is_err());
        let mut nan = *b[3].matrix();
        nan[(0, 1)] = f64::NAN;
        b[3] = Rotation3::from_matrix_unchecked(nan);
        assert_eq!(
            calibrate_rotation(&a, &b),
            Err(EstimateError::InvalidRotation { index: 3 })
        );
        assert_eq!(
            refine_hand_eye_rotation(&a, &b, &x),
            Err(EstimateError::InvalidRotation { index: 3 })
        );
        b[3] = Rotation3::from_matrix_unchecked(Matrix3::identity() * 2.0);
        assert!(hand_eye_rotation_park_martin(&a, &b).is_err());
        let (a, b) = measurements(&mut rng, &x, 10, 0.0);
        let bad_x0 = Rotation3::from_matrix_unchecked(Matrix3::from_element(f64::NAN));
        assert!(refine_hand_eye_rotation(&a, &b, &bad_x0).is_err());
    }

    #[test]
    fn refine_from_a_poor_start() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let x = random_rotation(&mut rng, 10.0, 170.0);
        let (a, b) = measurements(&mut rng, &x, 40, 0.0);
        let x0 = random_rotation(&mut rng, 20.0, 21.0) * x;
        let (refined, rms) = refine_hand_eye_rotation(&a, &b, &x0).unwrap();
        assert!(err_deg(&refined, &x) < 1e-9, "{}", err_deg(&refined, &x));
        assert!(rms < 1e-9);
    }

    #[test]
    fn principal_axes_survive_symmetric_eigen_mispairing() {
        // M^T M is a matrix on which nalgebra 0.33's SymmetricEigen pairs
        // the zero eigenvalue with the wrong eigenvector (issue #1109).
        let mtm = Matrix3::new(
            4.321431535629742e-32,
            3.3265986001911178e-18,
            6.506121746864657e-18,
            3.3265986001911178e-18,
            0.04810084878389839,
            -0.0008817298743636257,
            6.506121746864657e-18,
            -0.0008817298743636257,
            0.006158710051288256,
        );
        let svd = mtm.svd(true, true);
        let u = svd.u.unwrap();
        let m = u * Matrix3::from_diagonal(&svd.singular_values.map(f64::sqrt)) * u.transpose();
        let (axes, lambdas) = principal_axes(&m).unwrap();
        assert!(lambdas[0] >= lambdas[1] && lambdas[1] >= lambdas[2]);
        for (v, l) in axes.iter().zip(lambdas) {
            assert!((mtm * v - v * l).norm() < 1e-12);
        }
        assert!(axes[2].x.abs() > 1.0 - 1e-9);
    }

    #[test]
    fn residual_jacobian_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for _ in 0..10 {
            let a = random_rotation(&mut rng, 5.0, 90.0);
            let b = random_rotation(&mut rng, 5.0, 90.0);
            let x = random_rotation(&mut rng, 0.0, 179.0);
            let (_, jac) = residual(&a, &b, &x);
            let h = 1e-6;
            for c in 0..3 {
                let mut d = Vector3::zeros();
                d[c] = h;
                let plus = residual(&a, &b, &(Rotation3::from_scaled_axis(d) * x)).0;
                let minus = residual(&a, &b, &(Rotation3::from_scaled_axis(-d) * x)).0;
                let num = (plus - minus) / (2.0 * h);
                assert!(
                    (num - jac.column(c)).norm() < 1e-7,
                    "{num} vs {}",
                    jac.column(c)
                );
            }
        }
    }
}
