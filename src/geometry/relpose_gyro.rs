//! Translation direction from bearing correspondences given the rotation
//! (e.g. integrated from a gyroscope): the baseline of the paper's Fig. 6.
//!
//! # Maths
//! With `X_2 = R_2_1 X_1 + t_2_1` and bearings `b_1 ~ X_1`, `b_2 ~ X_2`,
//! the epipolar constraint `b_2 . (t x R b_1) = 0` is linear in `t`:
//! ```text
//! t . n_i = 0,    n_i = R b_1,i x b_2,i
//! ```
//! so `t` is the eigenvector of the smallest eigenvalue of
//! `A = sum_i w_i n_i n_i^T` (3x3, any number of points >= 2).
//!
//! Weights. The algebraic residual `t . n_i` has a noise standard deviation
//! proportional to `sqrt(|t x R b_1|^2 + |t x b_2|^2)` (first order in the
//! bearing noise: these are the norms of `E b_1` and `E^T b_2` for `E =
//! [t]x R`), independent of the parallax `|n_i|`. The first solve uses
//! normalised rows, `w_i = 1 / |n_i|^2`: every pair gets the same say, so
//! gross outliers (whose `n_i` point anywhere) add a nearly isotropic term
//! that does not move the null vector, whereas with raw rows their large
//! `|n_i|` would dominate the few-pixel parallax of the inliers. Then a few
//! iteratively reweighted steps use the Sampson weights `1 / (|t x R b_1|^2 +
//! |t x b_2|^2)` times Tukey biweights `(1 - (e_i / (c sigma))^2)^2` (zero
//! beyond `c sigma`) of the Sampson error `e_i = t . n_i / sqrt(...)`
//! (radians), `c = 4.685`, `sigma` = 1.4826 x the median `|e_i|`. They undo
//! the normalised start's over-weighting of low-parallax pairs (whose `n_i`
//! direction is mostly noise). A Cauchy weight was tried first: its
//! non-vanishing tails let 20% gross outliers drag the estimate further
//! with every iteration (0.84 -> 1.34 deg over 1 -> 20 steps, against 0.57
//! for Tukey and 0.37 without the outliers). The choices are measured in
//! the tests `weighting_choice` and `robust_to_outliers`.
//!
//! Sign (cheirality). `t` is found up to sign. From `lambda_2 b_2 =
//! lambda_1 R b_1 + t`, crossing with `b_2` gives `lambda_1 (R b_1 x b_2) =
//! -(t x b_2)`, so `lambda_1 |n|^2 = -(t x b_2) . n`, and crossing with
//! `R b_1` gives `lambda_2 |n|^2 = -(t x R b_1) . n`. Hence depth
//! `lambda_1 > 0` iff `(t x b_2) . (R b_1 x b_2) < 0`. Every inlier (Sampson
//! error within 3 sigma) with both depths of the same sign votes; the
//! majority picks the sign.
//!
//! Degenerate: pure rotation (every `|n_i| < 1e-10`; with a noisy gyro the
//! `n_i` are not zero and the direction returned is meaningless — judge the
//! parallax upstream), or a rank-1 `A` (translation only determined in a
//! plane), or a tied sign vote.
//!
//! Hand-written: a 3x3 symmetric eigenproblem in a loop (solved through the
//! SVD, see `smallest_eigenvector`). Allocates one
//! buffer per call (robust scale by median); it is a baseline, not on the
//! pipeline's hot path.

use nalgebra::{Matrix3, Rotation3, Vector3};

use crate::geometry::{bearing_is_valid, EstimateError};

/// `|n_i|` (sine of the parallax angle) below which a pair carries no
/// translation information.
const MIN_PARALLAX: f64 = 1e-10;
/// Reweighting steps after the first solve.
const IRLS_ITERS: usize = 6;
/// Tukey biweight constant (95% efficiency at the Gaussian), in sigmas.
const TUKEY_C: f64 = 4.685;
/// Pairs with a Sampson error beyond this many sigmas do not vote on the sign.
const VOTE_SIGMAS: f64 = 3.0;
/// Floor for the robust scale of the Sampson errors (radians).
const MIN_SIGMA: f64 = 1e-12;

/// Unit translation direction `t_2_1` with `X_2 = r_2_1 X_1 + t_2_1`, from
/// bearing pairs (`b_1[i]` at time 1, `b_2[i]` at time 2, any length, any
/// direction on the sphere) and a known rotation `r_2_1`.
pub fn translation_given_rotation(
    r_2_1: &Rotation3<f64>,
    b_1: &[Vector3<f64>],
    b_2: &[Vector3<f64>],
) -> Result<Vector3<f64>, EstimateError> {
    solve(r_2_1, b_1, b_2, Start::Normalised, IRLS_ITERS)
}

#[derive(Clone, Copy, PartialEq, Debug)]
enum Start {
    /// `w_i = 1` (kept for the comparison test).
    #[cfg_attr(not(test), allow(dead_code))]
    Raw,
    /// `w_i = 1 / |n_i|^2`.
    Normalised,
}

fn solve(
    r_2_1: &Rotation3<f64>,
    b_1: &[Vector3<f64>],
    b_2: &[Vector3<f64>],
    start: Start,
    irls_iters: usize,
) -> Result<Vector3<f64>, EstimateError> {
    if b_1.len() != b_2.len() {
        return Err(EstimateError::LengthMismatch {
            len_1: b_1.len(),
            len_2: b_2.len(),
        });
    }
    if b_1.len() < 2 {
        return Err(EstimateError::TooFewPoints {
            got: b_1.len(),
            need: 2,
        });
    }
    for (index, (p, q)) in b_1.iter().zip(b_2).enumerate() {
        if !(bearing_is_valid(p) && bearing_is_valid(q)) {
            return Err(EstimateError::InvalidBearing { index });
        }
    }
    if !r_2_1.matrix().iter().all(|v| v.is_finite()) {
        return Err(EstimateError::Degenerate("rotation is not finite"));
    }
    let r = r_2_1.matrix();
    // Rotated first bearing, second bearing, and the row n_i.
    let pair = |i: usize| {
        let rb1 = r * b_1[i].normalize();
        let b2 = b_2[i].normalize();
        (rb1, b2, rb1.cross(&b2))
    };

    let mut a = Matrix3::zeros();
    let mut with_parallax = 0;
    for i in 0..b_1.len() {
        let (_, _, n) = pair(i);
        let n2 = n.norm_squared();
        if n2 > MIN_PARALLAX * MIN_PARALLAX {
            with_parallax += 1;
            let w = match start {
                Start::Raw => 1.0,
                Start::Normalised => 1.0 / n2,
            };
            a += n * n.transpose() * w;
        }
    }
    if with_parallax == 0 {
        return Err(EstimateError::Degenerate(
            "pure rotation: no pair has parallax",
        ));
    }
    let mut t = smallest_eigenvector(&a)?;

    let mut errors = vec![0.0; b_1.len()];
    let mut sigma = f64::INFINITY;
    for _ in 0..irls_iters {
        for (i, e) in errors.iter_mut().enumerate() {
            let (rb1, b2, n) = pair(i);
            *e = sampson(&t, &rb1, &b2, &n).0.abs();
        }
        sigma = robust_sigma(&mut errors);
        let mut a = Matrix3::zeros();
        for i in 0..b_1.len() {
            let (rb1, b2, n) = pair(i);
            let (e, s) = sampson(&t, &rb1, &b2, &n);
            let w = tukey(e, sigma) / s;
            a += n * n.transpose() * w;
        }
        let t_new = smallest_eigenvector(&a)?;
        let t_new = if t_new.dot(&t) < 0.0 { -t_new } else { t_new };
        let change = (t_new - t).norm();
        t = t_new;
        if change < 1e-12 {
            break;
        }
    }

    // Cheirality vote among inliers.
    let (mut ahead, mut behind) = (0usize, 0usize);
    for i in 0..b_1.len() {
        let (rb1, b2, n) = pair(i);
        if n.norm_squared() <= MIN_PARALLAX * MIN_PARALLAX
            || sampson(&t, &rb1, &b2, &n).0.abs() > VOTE_SIGMAS * sigma
        {
            continue;
        }
        // lambda_1 |n|^2 and lambda_2 |n|^2.
        let depth_1 = -t.cross(&b2).dot(&n);
        let depth_2 = -t.cross(&rb1).dot(&n);
        if depth_1 > 0.0 && depth_2 > 0.0 {
            ahead += 1;
        } else if depth_1 < 0.0 && depth_2 < 0.0 {
            behind += 1;
        }
    }
    match ahead.cmp(&behind) {
        std::cmp::Ordering::Greater => Ok(t),
        std::cmp::Ordering::Less => Ok(-t),
        std::cmp::Ordering::Equal => Err(EstimateError::Degenerate(
            "cheirality vote tied: sign of the translation undetermined",
        )),
    }
}

/// Sampson error `t . n / sqrt(s)` (radians) and `s = |t x R b_1|^2 +
/// |t x b_2|^2` (floored).
#[inline]
fn sampson(
    t: &Vector3<f64>,
    rb1: &Vector3<f64>,
    b2: &Vector3<f64>,
    n: &Vector3<f64>,
) -> (f64, f64) {
    let s = t.cross(rb1).norm_squared() + t.cross(b2).norm_squared() + 1e-12;
    (t.dot(n) / s.sqrt(), s)
}

/// Tukey biweight `(1 - (e / (c sigma))^2)^2` inside `c sigma`, else 0.
#[inline]
fn tukey(e: f64, sigma: f64) -> f64 {
    let u = e / (TUKEY_C * sigma);
    if u.abs() < 1.0 {
        let v = 1.0 - u * u;
        v * v
    } else {
        0.0
    }
}

/// 1.4826 x the median of `values` (reordered), floored.
fn robust_sigma(values: &mut [f64]) -> f64 {
    let mid = values.len() / 2;
    let (_, median, _) = values.select_nth_unstable_by(mid, f64::total_cmp);
    (1.4826 * *median).max(MIN_SIGMA)
}

/// Unit eigenvector of the smallest eigenvalue of the symmetric PSD `a`;
/// `Err` when the two smallest eigenvalues are both (numerically) zero.
/// Through the SVD (equal to the eigen-decomposition for PSD matrices):
/// nalgebra's `SymmetricEigen` can pair eigenvalues with the wrong
/// eigenvectors (nalgebra issue #1109; reproduced by the test
/// `symmetric_eigen_pairing_bug`).
fn smallest_eigenvector(a: &Matrix3<f64>) -> Result<Vector3<f64>, EstimateError> {
    if !a.iter().all(|v| v.is_finite()) {
        return Err(EstimateError::Degenerate("constraint matrix is not finite"));
    }
    let svd = a
        .try_svd(false, true, f64::EPSILON, 500)
        .ok_or(EstimateError::Degenerate("SVD did not converge"))?;
    let v_t = svd
        .v_t
        .ok_or(EstimateError::Degenerate("SVD did not converge"))?;
    let s = svd.singular_values;
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| s[i].total_cmp(&s[j]));
    let (mid, max) = (s[order[1]], s[order[2]]);
    if !(max.is_finite() && max > 0.0) || mid <= 1e-12 * max {
        return Err(EstimateError::Degenerate(
            "translation is not determined: constraints span less than a plane",
        ));
    }
    let t: Vector3<f64> = v_t.row(order[0]).transpose();
    let norm = t.norm();
    if !(norm.is_finite() && norm > 0.0) {
        return Err(EstimateError::Degenerate("eigenvector is not finite"));
    }
    Ok(t / norm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::angle_between_deg;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal, UnitSphere};

    fn unit(rng: &mut ChaCha8Rng) -> Vector3<f64> {
        Vector3::from(UnitSphere.sample(rng))
    }

    /// Perturbs a bearing by `sigma` radians per tangent axis.
    fn perturb(rng: &mut ChaCha8Rng, b: &Vector3<f64>, sigma: f64) -> Vector3<f64> {
        if sigma == 0.0 {
            return *b;
        }
        let n = Normal::new(0.0, sigma).unwrap();
        let e = Vector3::new(n.sample(rng), n.sample(rng), n.sample(rng));
        (b + (e - b * b.dot(&e))).normalize()
    }

    struct Scene {
        r: Rotation3<f64>,
        t: Vector3<f64>,
        b_1: Vec<Vector3<f64>>,
        b_2: Vec<Vector3<f64>>,
    }

    /// A rig motion (rotation up to `max_rot_deg`, translation `baseline` m)
    /// and `n` points 2..10 m away, all around the sphere or (`front_only`)
    /// within 40 deg of +z at time 1.
    fn scene(
        rng: &mut ChaCha8Rng,
        n: usize,
        max_rot_deg: f64,
        baseline: f64,
        front_only: bool,
        noise_rad: f64,
    ) -> Scene {
        let r =
            Rotation3::from_scaled_axis(unit(rng) * rng.gen_range(0.0..max_rot_deg).to_radians());
        let t = unit(rng) * baseline;
        let mut b_1 = Vec::new();
        let mut b_2 = Vec::new();
        while b_1.len() < n {
            let dir = unit(rng);
            if front_only && dir.z < 40f64.to_radians().cos() {
                continue;
            }
            let x_1 = dir * rng.gen_range(2.0..10.0);
            let x_2 = r * x_1 + t;
            b_1.push(perturb(rng, &x_1.normalize(), noise_rad));
            b_2.push(perturb(rng, &x_2.normalize(), noise_rad));
        }
        Scene { r, t, b_1, b_2 }
    }

    fn noisy_rotation(rng: &mut ChaCha8Rng, r: &Rotation3<f64>, sigma_deg: f64) -> Rotation3<f64> {
        if sigma_deg == 0.0 {
            return *r;
        }
        let n = Normal::new(0.0, sigma_deg.to_radians()).unwrap();
        Rotation3::from_scaled_axis(Vector3::new(n.sample(rng), n.sample(rng), n.sample(rng))) * r
    }

    #[test]
    fn cheirality_identity() {
        // lambda_1 > 0 iff (t x b_2) . (R b_1 x b_2) < 0, for both signs of lambda_1.
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..1000 {
            let r = Rotation3::from_scaled_axis(unit(&mut rng) * 0.5);
            let t = unit(&mut rng) * 0.3;
            let lambda_1 = rng.gen_range(-10.0..10.0);
            let b_1 = unit(&mut rng);
            let x_2 = r * (b_1 * lambda_1) + t;
            let b_2 = x_2.normalize(); // lambda_2 = |x_2| > 0
            let n = (r * b_1).cross(&b_2);
            if n.norm() < 1e-6 {
                continue;
            }
            let test = t.cross(&b_2).dot(&n);
            assert_eq!(lambda_1 > 0.0, test < 0.0, "lambda_1 {lambda_1}");
            // And the closed form of the depth.
            assert!((-test / n.norm_squared() - lambda_1).abs() < 1e-6 * lambda_1.abs().max(1.0));
        }
    }

    #[test]
    fn exact_with_true_rotation() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for k in 0..100 {
            let front = k % 2 == 1;
            let s = scene(&mut rng, 5 + k % 50, 30.0, 0.3, front, 0.0);
            let t = translation_given_rotation(&s.r, &s.b_1, &s.b_2).unwrap();
            let err = angle_between_deg(&t, &s.t);
            assert!(err < 1e-9, "err {err} deg (front only: {front})");
            assert!((t.norm() - 1.0).abs() < 1e-12);
        }
        // Minimal: two pairs.
        let s = scene(&mut rng, 2, 30.0, 0.3, false, 0.0);
        let t = translation_given_rotation(&s.r, &s.b_1, &s.b_2).unwrap();
        assert!(angle_between_deg(&t, &s.t) < 1e-9);
    }

    #[test]
    fn sign_for_backward_and_sideways_motion() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for t_true in [-Vector3::z(), Vector3::z(), Vector3::x(), -Vector3::y()] {
            let mut s = scene(&mut rng, 30, 10.0, 0.3, true, 1e-3);
            // Regenerate b_2 with the chosen translation.
            for (b1, b2) in s.b_1.iter().zip(s.b_2.iter_mut()) {
                *b2 = (s.r * (b1 * 5.0) + t_true * 0.3).normalize();
            }
            let t = translation_given_rotation(&s.r, &s.b_1, &s.b_2);
            let t = t.unwrap_or_else(|e| panic!("{e} for {t_true}"));
            assert!(angle_between_deg(&t, &t_true) < 2.0, "{t} vs {t_true}");
        }
    }

    /// Mean translation direction error (deg) over `trials` scenes of 300
    /// points around the sphere, 1 px noise at f = 380, with the gyro rotation
    /// perturbed by `gyro_deg` per axis.
    fn mean_error(
        seed: u64,
        trials: usize,
        gyro_deg: f64,
        front: bool,
        start: Start,
        iters: usize,
    ) -> f64 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut sum = 0.0;
        for _ in 0..trials {
            let s = scene(&mut rng, 300, 20.0, 0.3, front, 1.0 / 380.0);
            let r = noisy_rotation(&mut rng, &s.r, gyro_deg);
            let t = solve(&r, &s.b_1, &s.b_2, start, iters).unwrap();
            sum += angle_between_deg(&t, &s.t);
        }
        sum / trials as f64
    }

    #[test]
    fn accuracy_degrades_gracefully_with_gyro_noise() {
        let levels = [0.0, 0.1, 0.2, 0.5, 1.0];
        let mut sphere = Vec::new();
        let mut front = Vec::new();
        for &g in &levels {
            sphere.push(mean_error(4, 20, g, false, Start::Normalised, IRLS_ITERS));
            front.push(mean_error(5, 20, g, true, Start::Normalised, IRLS_ITERS));
        }
        println!("gyro noise deg {levels:?}\n  sphere  mean tdir err deg {sphere:.3?}\n  front   mean tdir err deg {front:.3?}");
        assert!(sphere[0] < 1.0, "{sphere:?}");
        for w in sphere.windows(2).chain(front.windows(2)) {
            assert!(w[1] > 0.8 * w[0], "{sphere:?} {front:?}");
        }
        // Graceful: roughly proportional, no blow-up.
        assert!(sphere[4] < 15.0 && front[4] < 40.0, "{sphere:?} {front:?}");
        assert!(sphere[4] > sphere[0]);
    }

    #[test]
    fn weighting_choice() {
        // Start (raw rows w = 1 vs normalised rows w = 1/|n|^2), with and
        // without the Sampson IRLS, 0.2 deg gyro noise, 1 px.
        for front in [false, true] {
            let raw0 = mean_error(6, 20, 0.2, front, Start::Raw, 0);
            let nrm0 = mean_error(6, 20, 0.2, front, Start::Normalised, 0);
            let raw = mean_error(6, 20, 0.2, front, Start::Raw, IRLS_ITERS);
            let nrm = mean_error(6, 20, 0.2, front, Start::Normalised, IRLS_ITERS);
            println!(
                "front only {front}: no IRLS raw {raw0:.3} normalised {nrm0:.3}; \
                 IRLS raw {raw:.3} normalised {nrm:.3} deg"
            );
            // The IRLS removes the normalised start's handicap.
            assert!(nrm <= 1.05 * raw0.min(nrm0), "{nrm} {raw0} {nrm0}");
            assert!((nrm - raw).abs() <= 0.05 * raw);
        }
    }

    #[test]
    fn robust_to_outliers() {
        // 20% of the pairs are gross outliers (second bearing anywhere).
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let trials = 20;
        let (mut ours, mut raw_start, mut no_irls) = (0.0, 0.0, 0.0);
        for _ in 0..trials {
            let mut s = scene(&mut rng, 300, 20.0, 0.3, false, 1.0 / 380.0);
            for b in s.b_2.iter_mut().take(60) {
                *b = unit(&mut rng);
            }
            let t = translation_given_rotation(&s.r, &s.b_1, &s.b_2).unwrap();
            ours += angle_between_deg(&t, &s.t) / f64::from(trials);
            let t = solve(&s.r, &s.b_1, &s.b_2, Start::Raw, IRLS_ITERS).unwrap();
            raw_start += angle_between_deg(&t, &s.t) / f64::from(trials);
            let t = solve(&s.r, &s.b_1, &s.b_2, Start::Normalised, 0).unwrap();
            no_irls += angle_between_deg(&t, &s.t) / f64::from(trials);
        }
        println!(
            "20% outliers, mean tdir error: ours {ours:.3} deg, raw-row start {raw_start:.3} deg, \
             normalised rows without IRLS {no_irls:.3} deg"
        );
        assert!(ours < 0.8, "{ours}");
        assert!(ours < 0.1 * raw_start && ours < 0.7 * no_irls);
    }

    #[test]
    fn errors() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let s = scene(&mut rng, 10, 20.0, 0.3, false, 0.0);
        assert_eq!(
            translation_given_rotation(&s.r, &s.b_1, &s.b_2[..9]),
            Err(EstimateError::LengthMismatch {
                len_1: 10,
                len_2: 9
            })
        );
        assert_eq!(
            translation_given_rotation(&s.r, &s.b_1[..1], &s.b_2[..1]),
            Err(EstimateError::TooFewPoints { got: 1, need: 2 })
        );
        let mut bad = s.b_1.clone();
        bad[4] = Vector3::new(f64::NAN, 0.0, 1.0);
        assert_eq!(
            translation_given_rotation(&s.r, &bad, &s.b_2),
            Err(EstimateError::InvalidBearing { index: 4 })
        );
        bad[4] = Vector3::zeros();
        assert_eq!(
            translation_given_rotation(&s.r, &bad, &s.b_2),
            Err(EstimateError::InvalidBearing { index: 4 })
        );
        let nan_r = Rotation3::from_matrix_unchecked(Matrix3::from_element(f64::NAN));
        assert!(translation_given_rotation(&nan_r, &s.b_1, &s.b_2).is_err());
        // Pure rotation.
        let b_2: Vec<_> = s.b_1.iter().map(|b| s.r * b).collect();
        assert!(matches!(
            translation_given_rotation(&s.r, &s.b_1, &b_2),
            Err(EstimateError::Degenerate(_))
        ));
        // The same pair twice: A has rank 1, t is only known to lie in a plane.
        let b_1 = vec![s.b_1[0], s.b_1[0]];
        let b_2 = vec![s.b_2[0], s.b_2[0]];
        assert!(matches!(
            translation_given_rotation(&s.r, &b_1, &b_2),
            Err(EstimateError::Degenerate(_))
        ));
    }

    #[test]
    fn symmetric_eigen_pairing_bug() {
        // A matrix met by this solver (null vector x): nalgebra 0.33's
        // SymmetricEigen pairs the zero eigenvalue with the wrong vector.
        let a = Matrix3::new(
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
        let eig = nalgebra::SymmetricEigen::new(a);
        let imin = eig.eigenvalues.imin();
        let v = eig.eigenvectors.column(imin);
        let nalgebra_residual = (a * v).norm();
        let t = smallest_eigenvector(&a).unwrap();
        assert!((a * t).norm() < 1e-15);
        assert!(t.x.abs() > 1.0 - 1e-12);
        // If this starts failing, nalgebra fixed the bug (fine either way).
        println!("SymmetricEigen residual {nalgebra_residual:e}");
    }

    #[test]
    fn unnormalised_bearings_are_accepted() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let s = scene(&mut rng, 20, 20.0, 0.3, false, 0.0);
        let b_1: Vec<_> = s.b_1.iter().map(|b| b * 3.7).collect();
        let t = translation_given_rotation(&s.r, &b_1, &s.b_2).unwrap();
        assert!(angle_between_deg(&t, &s.t) < 1e-9);
    }
}
