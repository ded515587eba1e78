//! The published pose covariance, propagated to first order from the motion
//! estimator's information matrix along the keyframe chain.
//!
//! # Parameterisation
//! A world pose `(p, R_world_rig)` is perturbed as `p <- p + dp`,
//! `R_world_rig <- exp([dtheta]_x) R_world_rig` (small rotations about the
//! **world** x, y, z axes, ROS's "fixed axis" convention for the roll, pitch,
//! yaw entries of a pose covariance). The state order is
//! `(dp_x, dp_y, dp_z, dtheta_x, dtheta_y, dtheta_z)`. A publisher in
//! another frame (NED) rotates both 3x3 blocks with its frame change.
//!
//! # Relative motion
//! `refine_central` reports the information `I` (5x5) of `(eps, d)`: the
//! left rotation perturbation `R_c_K <- exp([eps]_x) R_c_K` and the
//! translation direction `t <- normalize(t + B d)` (`B` = tangent basis of
//! `t`). With the metric translation `s t` and a scale variance `var_s`, the
//! translation perturbation is `dt = s B d + t ds`.
//!
//! # Propagation (`T_world_c = T_world_K (R_c_K, s t)^-1`)
//! `R_world_c = R_world_K R_c_K^T`, `p_c = p_K - R_world_c (s t)`. With
//! `g = R_world_c s t`:
//! ```text
//! keyframe:  dp_c = dp_K + [g]_x dtheta_K          dtheta_c = dtheta_K
//! rotation:  dp_c = -R_world_c [s t]_x eps          dtheta_c = -R_world_c eps
//! translation: dp_c = -R_world_c dt
//! ```
//! so `Sigma_c = J_K Sigma_K J_K^T + J_m Sigma_m J_m^T` with `Sigma_m` the
//! 6x6 covariance of `(eps, dt)`. Keyframe and motion errors are taken as
//! independent (the keyframe's own error came from earlier images).
//!
//! When the information is not positive definite (a pure rotation has no
//! translation information; a failed refinement reports zero), an isotropic
//! fallback from the inlier threshold is used: `sigma_rot = thr / sqrt(n)`,
//! `sigma_dir = 10 sigma_rot`. The output is always finite.

use nalgebra::{Isometry3, Matrix6, SMatrix};

use crate::geometry::refine_central::tangent_basis;
use crate::geometry::RelPose;

/// Variance used in place of anything non-finite (m^2 or rad^2).
pub const LARGE_VARIANCE: f64 = 1e6;

/// Covariance of `(eps, d)` from the estimator's information; the fallback
/// (module doc) when it is not positive definite or not finite.
pub fn relative_covariance(
    information: &SMatrix<f64, 5, 5>,
    inliers: usize,
    threshold_rad: f64,
) -> SMatrix<f64, 5, 5> {
    if information.iter().all(|v| v.is_finite()) {
        let sym = (information + information.transpose()) * 0.5;
        if let Some(ch) = sym.cholesky() {
            let cov = ch.inverse();
            if cov.iter().all(|v| v.is_finite()) && (0..5).all(|i| cov[(i, i)] > 0.0) {
                return cov;
            }
        }
    }
    let sigma_rot = threshold_rad / (inliers.max(1) as f64).sqrt();
    let sigma_dir = 10.0 * sigma_rot;
    let mut cov = SMatrix::<f64, 5, 5>::zeros();
    for i in 0..3 {
        cov[(i, i)] = sigma_rot * sigma_rot;
    }
    for i in 3..5 {
        cov[(i, i)] = sigma_dir * sigma_dir;
    }
    cov
}

/// `Sigma_c` of `T_world_c = T_world_K (pose.rotation, scale pose.translation)^-1`
/// (module doc). `pose.translation` is unit (or zero for a pure rotation).
pub fn propagate(
    cov_k: &Matrix6<f64>,
    t_world_k: &Isometry3<f64>,
    pose: &RelPose,
    scale: f64,
    scale_var: f64,
    cov_rel: &SMatrix<f64, 5, 5>,
) -> Matrix6<f64> {
    let r_world_c = t_world_k.rotation.to_rotation_matrix() * pose.rotation.inverse();
    let r = *r_world_c.matrix();
    let t_m = pose.translation * scale;
    let g = r * t_m;

    let mut j_k = Matrix6::<f64>::identity();
    j_k.fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&g.cross_matrix());

    // Covariance of (eps, dt).
    let mut cov_m = Matrix6::<f64>::zeros();
    let c_ee = cov_rel.fixed_view::<3, 3>(0, 0).into_owned();
    cov_m.fixed_view_mut::<3, 3>(0, 0).copy_from(&c_ee);
    let t_norm = pose.translation.norm();
    if t_norm > 0.5 {
        let t_unit = pose.translation / t_norm;
        let b = tangent_basis(&t_unit) * scale;
        let c_ed = cov_rel.fixed_view::<3, 2>(0, 3).into_owned();
        let c_dd = cov_rel.fixed_view::<2, 2>(3, 3).into_owned();
        let c_et = c_ed * b.transpose();
        let c_tt = b * c_dd * b.transpose() + t_unit * t_unit.transpose() * scale_var.max(0.0);
        cov_m.fixed_view_mut::<3, 3>(0, 3).copy_from(&c_et);
        cov_m
            .fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&c_et.transpose());
        cov_m.fixed_view_mut::<3, 3>(3, 3).copy_from(&c_tt);
    }
    let mut j_m = Matrix6::<f64>::zeros();
    j_m.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(-r * t_m.cross_matrix()));
    j_m.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-r));
    j_m.fixed_view_mut::<3, 3>(3, 0).copy_from(&(-r));
    let out = j_k * cov_k * j_k.transpose() + j_m * cov_m * j_m.transpose();
    sanitize(&((out + out.transpose()) * 0.5))
}

/// Adds `var_p` (m^2) and `var_r` (rad^2) to the diagonal (a held pose grows
/// uncertain).
pub fn inflate(cov: &Matrix6<f64>, var_p: f64, var_r: f64) -> Matrix6<f64> {
    let mut out = *cov;
    for i in 0..3 {
        out[(i, i)] += var_p;
        out[(i + 3, i + 3)] += var_r;
    }
    sanitize(&out)
}

/// Replaces non-finite entries: off-diagonal by 0, diagonal by
/// [`LARGE_VARIANCE`]; negative diagonal entries by their magnitude.
pub fn sanitize(cov: &Matrix6<f64>) -> Matrix6<f64> {
    let mut out = *cov;
    for i in 0..6 {
        for j in 0..6 {
            let v = out[(i, j)];
            if !v.is_finite() {
                out[(i, j)] = if i == j { LARGE_VARIANCE } else { 0.0 };
            }
        }
        out[(i, i)] = out[(i, i)].abs().min(LARGE_VARIANCE);
    }
    out
}

/// Upper triangle, row-major (MAVLink / iceoryx2 layout).
pub fn upper_triangle(cov: &Matrix6<f64>) -> [f64; 21] {
    let cov = sanitize(cov);
    let mut out = [0.0; 21];
    let mut k = 0;
    for i in 0..6 {
        for j in i..6 {
            out[k] = cov[(i, j)];
            k += 1;
        }
    }
    out
}

/// The symmetric matrix of an [`upper_triangle`].
pub fn from_upper_triangle(v: &[f64; 21]) -> Matrix6<f64> {
    let mut m = Matrix6::zeros();
    let mut k = 0;
    for i in 0..6 {
        for j in i..6 {
            m[(i, j)] = v[k];
            m[(j, i)] = v[k];
            k += 1;
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    /// Pose composition as in the pipeline.
    fn compose(t_world_k: &Isometry3<f64>, pose: &RelPose, s: f64) -> Isometry3<f64> {
        crate::geometry::scale::integrate(t_world_k, pose, s)
    }

    /// The linear propagation matches a Monte-Carlo over perturbed inputs.
    #[test]
    fn propagation_matches_monte_carlo() {
        let t_world_k = Isometry3::from_parts(
            Translation3::new(1.0, -2.0, 0.5),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.3, 1.0, -0.2)),
        );
        let pose = RelPose {
            rotation: Rotation3::from_scaled_axis(Vector3::new(0.05, -0.2, 0.1)),
            translation: Vector3::new(0.2, 0.1, -1.0).normalize(),
        };
        let (s, var_s) = (0.4, 0.02f64.powi(2));
        let mut cov_rel = SMatrix::<f64, 5, 5>::zeros();
        for (i, v) in [1e-4, 2e-4, 1.5e-4, 3e-3, 1e-3].into_iter().enumerate() {
            cov_rel[(i, i)] = v;
        }
        cov_rel[(0, 3)] = 2e-4;
        cov_rel[(3, 0)] = 2e-4;
        let mut cov_k = Matrix6::<f64>::zeros();
        for i in 0..6 {
            cov_k[(i, i)] = if i < 3 { 0.01 } else { 1e-3 };
        }
        let pred = propagate(&cov_k, &t_world_k, &pose, s, var_s, &cov_rel);
        let nominal = compose(&t_world_k, &pose, s);

        let l_rel = cov_rel.cholesky().unwrap().l();
        let l_k = cov_k.cholesky().unwrap().l();
        let b = tangent_basis(&pose.translation);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let n = 20000;
        let mut acc = Matrix6::<f64>::zeros();
        for _ in 0..n {
            let z5 = SMatrix::<f64, 5, 1>::from_fn(|_, _| StandardNormal.sample(&mut rng));
            let z6 = Vector6::<f64>::from_fn(|_, _| StandardNormal.sample(&mut rng));
            let zs: f64 = StandardNormal.sample(&mut rng);
            let e = l_rel * z5;
            let ek = l_k * z6;
            let eps = Vector3::new(e[0], e[1], e[2]);
            let d = nalgebra::Vector2::new(e[3], e[4]);
            let pert = RelPose {
                rotation: Rotation3::from_scaled_axis(eps) * pose.rotation,
                translation: (pose.translation + b * d).normalize(),
            };
            let k = Isometry3::from_parts(
                Translation3::from(
                    t_world_k.translation.vector + Vector3::new(ek[0], ek[1], ek[2]),
                ),
                UnitQuaternion::from_scaled_axis(Vector3::new(ek[3], ek[4], ek[5]))
                    * t_world_k.rotation,
            );
            let out = compose(&k, &pert, s + zs * var_s.sqrt());
            let dp = out.translation.vector - nominal.translation.vector;
            let dth = (out.rotation * nominal.rotation.inverse()).scaled_axis();
            let x = Vector6::new(dp.x, dp.y, dp.z, dth.x, dth.y, dth.z);
            acc += x * x.transpose();
        }
        let mc = acc / n as f64;
        for i in 0..6 {
            for j in 0..6 {
                let scale = (pred[(i, i)] * pred[(j, j)]).sqrt();
                assert!(
                    (mc[(i, j)] - pred[(i, j)]).abs() < 0.05 * scale,
                    "({i},{j}): mc {} pred {}",
                    mc[(i, j)],
                    pred[(i, j)]
                );
            }
        }
    }

    #[test]
    fn fallback_and_sanitising_never_give_nan() {
        let zero = SMatrix::<f64, 5, 5>::zeros();
        let c = relative_covariance(&zero, 100, 0.004);
        assert!((c[(0, 0)] - 0.0004f64.powi(2)).abs() < 1e-18);
        let nan = SMatrix::<f64, 5, 5>::from_element(f64::NAN);
        let c = relative_covariance(&nan, 0, 0.004);
        assert!(c.iter().all(|v| v.is_finite()));
        let mut m = Matrix6::<f64>::identity();
        m[(1, 1)] = f64::NAN;
        m[(0, 2)] = f64::INFINITY;
        let tri = upper_triangle(&m);
        assert!(tri.iter().all(|v| v.is_finite()));
        assert_eq!(tri[6], LARGE_VARIANCE); // (1,1)
        assert_eq!(tri[2], 0.0); // (0,2)
        assert_eq!(tri[0], 1.0);
        assert_eq!(tri[20], 1.0); // (5,5)
                                  // Pure rotation: no translation block from the motion.
        let pose = RelPose {
            rotation: Rotation3::from_scaled_axis(Vector3::new(0.0, 0.1, 0.0)),
            translation: Vector3::zeros(),
        };
        let cov = propagate(
            &Matrix6::zeros(),
            &Isometry3::identity(),
            &pose,
            0.0,
            0.0,
            &c,
        );
        assert!(cov.iter().all(|v| v.is_finite()));
        assert!(cov[(0, 0)].abs() < 1e-18 && cov[(3, 3)] > 0.0);
    }
}
