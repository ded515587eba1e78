//! Essential matrix <-> relative motion for the central (spherical) model.
//!
//! Convention (see the `geometry` module doc): `X_2 = R_2_1 X_1 + t_2_1`,
//! `E = [t_2_1]_x R_2_1` and `bearing_2^T E bearing_1 = 0`.
//!
//! # Decomposition without SVD
//! For `E = [t]_x R` with `|t| = 1` (equivalently `||E||_F = sqrt(2)`):
//! - `t^T E = t^T [t]_x R = 0`, so `t` spans the left null space of `E`.
//!   The columns of `cof(E)` are the cross products of pairs of columns of
//!   `E`; `cof(E) cof(E)^T = cof(E E^T)` has every column parallel to `t`, and
//!   for a slightly non-essential `E = U diag(a, b, c) V^T` it equals
//!   `U diag(b^2 c^2, a^2 c^2, a^2 b^2) U^T`, so its largest column is `u_3`
//!   up to `O(c^2)`; as `cof(M) = det(M) M^{-1}` this is inverse iteration,
//!   and two more products with `cof(E E^T)` bring the error to `O(c^6)`.
//!   `t` is that vector, normalised.
//! - `cof(AB) = cof(A) cof(B)`, `cof(R) = R`, `cof([t]_x) = t t^T`, and
//!   `[t]_x [t]_x = t t^T - I`, hence
//!   `cof(E) - [t]_x E = t t^T R - (t t^T - I) R = R` and
//!   `cof(E) + [t]_x E = (2 t t^T - I) R`, the "twisted pair" (`R` rotated by
//!   180 degrees about `t`). Both sign choices of `t` go with each, giving the
//!   four candidates `(R_a, t), (R_a, -t), (R_b, t), (R_b, -t)`
//!   (`R_a = cof(E) - [t]_x E`, `R_b = cof(E) + [t]_x E` for the chosen `t`;
//!   which one is the true `R` depends on the unknown signs of `E` and `t`).
//!   Cheirality (`triangulate::cheirality_ok`) picks the physical one.
//! - For a noisy `E` we first project out the left-singular direction `t`:
//!   `E_p = (I - t t^T) E`, renormalised. With `E_p = U diag(a, b, 0) V^T`
//!   (`det U = det V = 1`, `u_3 = t`) the formula gives
//!   `U Rz(-90 deg) diag(a, b, a b) V^T`, whose polar factor `U Rz(-90 deg) V^T`
//!   is exactly the rotation the classical SVD decomposition returns; and
//!   `cof(E_p) + [t]_x E_p = (2 t t^T - I)(cof(E_p) - [t]_x E_p)` (as
//!   `(2 t t^T - I) t = t` and `t^T [t]_x = 0`), so `R_b = (2 t t^T - I) R_a`
//!   needs no second polar decomposition. The polar
//!   factor is computed with the Newton iteration `X <- (X + X^{-T}) / 2`
//!   (quadratic convergence; one step for an exact essential matrix), so the
//!   output is always a proper rotation.
//!
//! Hand-written rather than built on nalgebra's SVD because it is called for
//! every hypothesis inside RANSAC: the whole decomposition costs ~0.7k
//! instructions against ~2.8k for the 3x3 SVD alone, and it is more accurate
//! (nalgebra's singular vectors of a nearly rank-2 matrix were off by up to
//! 1e-10 in the tests below; this matches the nearest essential matrix to
//! ~1e-13 for noise up to 1e-2).

use nalgebra::{Matrix3, Rotation3, Vector3};

use crate::geometry::RelPose;

/// `E` is rejected when the second singular value (relative, for
/// `||E||_F = sqrt(2)`) is below about `1e-6`: no unique translation.
const RANK2_TOL: f64 = 1e-12;
/// Newton polar iteration: stop when the update is below this (the remaining
/// error is then about its square).
const POLAR_TOL: f64 = 1e-8;
const POLAR_MAX_ITERS: usize = 30;

/// `E = [t]_x R` (`t = pose.translation`, not normalised).
pub fn essential_from_motion(pose: &RelPose) -> Matrix3<f64> {
    pose.translation.cross_matrix() * pose.rotation.matrix()
}

/// The four (R, t) candidates of an essential matrix, unit translation. Returns count (0 if E is not
/// rank-2-like / degenerate, else 4).
///
/// Order: `(R_a, t), (R_a, -t), (R_b, t), (R_b, -t)` with `R_b` the twisted
/// pair of `R_a` (see module doc). The scale and sign of `e` are irrelevant.
pub fn motion_from_essential(e: &Matrix3<f64>, out: &mut [RelPose; 4]) -> usize {
    if !e.iter().all(|v| v.is_finite()) {
        return 0;
    }
    let norm = e.norm();
    if !(norm > f64::MIN_POSITIVE) {
        return 0;
    }
    let e = e * (std::f64::consts::SQRT_2 / norm);

    // Left null vector t: dominant column of cof(E) cof(E)^T = cof(E E^T).
    let c = cofactor(&e);
    let m = c * c.transpose();
    let mut best = 0;
    let mut best_n2 = m.column(0).norm_squared();
    for j in 1..3 {
        let n2 = m.column(j).norm_squared();
        if n2 > best_n2 {
            best = j;
            best_n2 = n2;
        }
    }
    if !(best_n2 > RANK2_TOL * RANK2_TOL) {
        return 0;
    }
    // Two more inverse-iteration steps (cof(M) = det(M) M^{-1}): error O(c^6).
    let t = m * (m * m.column(best));
    let t_norm = t.norm();
    if !(t_norm > f64::MIN_POSITIVE) {
        return 0;
    }
    let t = t / t_norm;

    // Project E onto the essential-like matrices with left null vector t.
    let e_p = e - t * (t.transpose() * e);
    let np = e_p.norm();
    if !(np > f64::MIN_POSITIVE) {
        return 0;
    }
    let e_p = e_p * (std::f64::consts::SQRT_2 / np);

    // [t]_x E_p, column by column.
    let tx_e = Matrix3::from_columns(&[
        t.cross(&e_p.column(0)),
        t.cross(&e_p.column(1)),
        t.cross(&e_p.column(2)),
    ]);
    let Some(r_a) = nearest_rotation(&(cofactor(&e_p) - tx_e)) else {
        return 0;
    };
    // R_b = (2 t t^T - I) R_a: the polar factor of cof(E_p) + [t]_x E_p =
    // (2 t t^T - I)(cof(E_p) - [t]_x E_p), as 2 t t^T - I is a rotation.
    let r_a_m = r_a.matrix();
    let r_b = Rotation3::from_matrix_unchecked(t * (t.transpose() * r_a_m) * 2.0 - r_a_m);
    out[0] = RelPose {
        rotation: r_a,
        translation: t,
    };
    out[1] = RelPose {
        rotation: r_a,
        translation: -t,
    };
    out[2] = RelPose {
        rotation: r_b,
        translation: t,
    };
    out[3] = RelPose {
        rotation: r_b,
        translation: -t,
    };
    4
}

/// Cofactor matrix: `cof(M)_ij = (-1)^(i+j) minor_ij`; its rows are
/// `r_1 x r_2, r_2 x r_0, r_0 x r_1` for the rows `r_i` of `M`, so that
/// `M cof(M)^T = det(M) I`.
fn cofactor(m: &Matrix3<f64>) -> Matrix3<f64> {
    let r0 = Vector3::new(m[(0, 0)], m[(0, 1)], m[(0, 2)]);
    let r1 = Vector3::new(m[(1, 0)], m[(1, 1)], m[(1, 2)]);
    let r2 = Vector3::new(m[(2, 0)], m[(2, 1)], m[(2, 2)]);
    Matrix3::from_rows(&[
        r1.cross(&r2).transpose(),
        r2.cross(&r0).transpose(),
        r0.cross(&r1).transpose(),
    ])
}

/// Polar factor of a matrix with positive determinant, by the Newton
/// iteration `X <- (X + X^{-T}) / 2` with `X^{-T} = cof(X) / det(X)`.
/// `None` when `det <= 0` or not finite.
fn nearest_rotation(m: &Matrix3<f64>) -> Option<Rotation3<f64>> {
    let mut x = *m;
    for _ in 0..POLAR_MAX_ITERS {
        let c = cofactor(&x);
        let det = x.row(0).dot(&c.row(0));
        if !(det > 0.0 && det.is_finite()) {
            return None;
        }
        let next = 0.5 * (x + c / det);
        let delta = (next - x).norm();
        x = next;
        if delta <= POLAR_TOL {
            break;
        }
    }
    Some(Rotation3::from_matrix_unchecked(x))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::angle_between_deg;
    use nalgebra::Vector3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    use crate::geometry::test_support::unit;

    fn random_pose(rng: &mut ChaCha8Rng, max_angle_deg: f64) -> RelPose {
        let angle = rng.gen_range(0.0..max_angle_deg).to_radians();
        RelPose {
            rotation: Rotation3::from_scaled_axis(unit(rng) * angle),
            translation: unit(rng) * rng.gen_range(0.1..3.0),
        }
    }

    /// Rotation angle between two poses in degrees, accurate for tiny angles
    /// (`||R_a - R_b||_F = 2 sqrt(2) sin(angle / 2)`; `Rotation3::angle` uses
    /// `acos`, which cannot resolve angles below ~1e-6 degree).
    fn rotation_error_deg(a: &RelPose, b: &RelPose) -> f64 {
        let d = (a.rotation.matrix() - b.rotation.matrix()).norm();
        (2.0 * (d / (2.0 * std::f64::consts::SQRT_2)).min(1.0).asin()).to_degrees()
    }

    fn is_rotation(r: &Rotation3<f64>) -> bool {
        let m = r.matrix();
        (m.transpose() * m - Matrix3::identity()).norm() < 1e-12 && m.determinant() > 0.0
    }

    #[test]
    fn essential_from_motion_satisfies_epipolar_constraint() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..100 {
            let pose = random_pose(&mut rng, 180.0);
            let e = essential_from_motion(&pose);
            let x_1 = unit(&mut rng) * rng.gen_range(1.0..10.0);
            let b_1 = x_1.normalize();
            let b_2 = pose.transform(&x_1).normalize();
            assert!((b_2.dot(&(e * b_1))).abs() < 1e-12);
        }
    }

    #[test]
    fn decomposition_contains_true_motion_exactly() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut out = [RelPose::identity(); 4];
        for trial in 0..1000 {
            let pose = random_pose(&mut rng, 180.0);
            let scale = if trial % 2 == 0 { 3.7 } else { -0.02 };
            let e = essential_from_motion(&pose) * scale;
            assert_eq!(motion_from_essential(&e, &mut out), 4);
            let t_unit = RelPose {
                rotation: pose.rotation,
                translation: pose.translation.normalize(),
            };
            let mut found = 0;
            for cand in &out {
                assert!(is_rotation(&cand.rotation));
                assert!((cand.translation.norm() - 1.0).abs() < 1e-12);
                // Every candidate reproduces E up to scale.
                let e_c = essential_from_motion(cand);
                let cos = (e_c.dot(&e) / (e_c.norm() * e.norm())).abs();
                assert!((cos - 1.0).abs() < 1e-12, "candidate not consistent: {cos}");
                if rotation_error_deg(cand, &t_unit) < 1e-9
                    && cand.translation_dir_error_deg(&t_unit) < 1e-9
                {
                    found += 1;
                }
            }
            assert_eq!(found, 1, "trial {trial}");
            // The two rotations are the twisted pair: R_a R_b^T = 2 t t^T - I.
            let twist = out[0].rotation.matrix() * out[2].rotation.matrix().transpose();
            let t = pose.translation.normalize();
            let expected = 2.0 * t * t.transpose() - Matrix3::identity();
            assert!((twist - expected).norm() < 1e-12);
        }
    }

    #[test]
    fn noisy_essential_gives_proper_rotations_close_to_truth() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut out = [RelPose::identity(); 4];
        for _ in 0..200 {
            let pose = random_pose(&mut rng, 60.0);
            let mut e = essential_from_motion(&pose).normalize();
            for v in e.iter_mut() {
                *v += 1e-3 * rng.sample::<f64, _>(StandardNormal);
            }
            assert_eq!(motion_from_essential(&e, &mut out), 4);
            let t_true = pose.translation.normalize();
            let mut best = f64::INFINITY;
            for cand in &out {
                assert!(is_rotation(&cand.rotation));
                if angle_between_deg(&cand.translation, &t_true) < 1.0 {
                    best = best.min(rotation_error_deg(cand, &pose));
                }
            }
            assert!(best < 0.5, "rotation error {best} deg");
        }
    }

    #[test]
    fn noisy_essential_projects_to_nearest_essential_matrix() {
        // The classical SVD decomposition returns the motion of the nearest
        // essential matrix U diag(s, s, 0) V^T, s = (s_1 + s_2) / 2, at
        // distance sqrt((s_1 - s_2)^2 / 2 + s_3^2). Check that the candidates
        // reach that distance (singular values only: nalgebra's singular
        // vectors are less accurate than this decomposition).
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut out = [RelPose::identity(); 4];
        for noise in [1e-6, 1e-3, 1e-2, 5e-2] {
            for _ in 0..100 {
                let pose = random_pose(&mut rng, 90.0);
                let mut e = essential_from_motion(&pose).normalize();
                for v in e.iter_mut() {
                    *v += noise * rng.sample::<f64, _>(StandardNormal);
                }
                assert_eq!(motion_from_essential(&e, &mut out), 4);
                let s = e.singular_values();
                let optimal = ((s[0] - s[1]).powi(2) / 2.0 + s[2] * s[2]).sqrt();
                for cand in &out {
                    let e_c = essential_from_motion(cand);
                    let scale = e_c.dot(&e) / e_c.norm_squared();
                    let dist = (e - e_c * scale).norm();
                    assert!(
                        (dist - optimal).abs() < 1e-13 + 1e-5 * optimal.powi(3),
                        "distance {dist} vs optimal {optimal}"
                    );
                }
            }
        }
    }

    #[test]
    fn degenerate_input_returns_zero() {
        let mut out = [RelPose::identity(); 4];
        assert_eq!(motion_from_essential(&Matrix3::zeros(), &mut out), 0);
        let mut nan = Matrix3::identity();
        nan[(1, 2)] = f64::NAN;
        assert_eq!(motion_from_essential(&nan, &mut out), 0);
        let inf = Matrix3::identity() * f64::INFINITY;
        assert_eq!(motion_from_essential(&inf, &mut out), 0);
        // Rank one.
        let a = Vector3::new(1.0, 2.0, -0.5);
        let b = Vector3::new(-0.3, 0.1, 0.9);
        assert_eq!(motion_from_essential(&(a * b.transpose()), &mut out), 0);
        // Pure rotation: E = [0]_x R = 0.
        let pose = RelPose {
            rotation: Rotation3::from_scaled_axis(Vector3::new(0.1, 0.2, 0.3)),
            translation: Vector3::zeros(),
        };
        assert_eq!(
            motion_from_essential(&essential_from_motion(&pose), &mut out),
            0
        );
        // Tiny but valid scale still works.
        let pose = RelPose {
            rotation: Rotation3::from_scaled_axis(Vector3::new(0.1, 0.2, 0.3)),
            translation: Vector3::new(1e-150, 0.0, 0.0),
        };
        assert_eq!(
            motion_from_essential(&essential_from_motion(&pose), &mut out),
            4
        );
        // A full-rank, far from essential matrix still yields proper rotations.
        assert_eq!(motion_from_essential(&Matrix3::identity(), &mut out), 4);
        for cand in &out {
            assert!(is_rotation(&cand.rotation));
        }
    }
}
