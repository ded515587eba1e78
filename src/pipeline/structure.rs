//! Metric structure between a keyframe `K` and a frame set `c`: triangulation
//! with the cameras' true centres, the scale of a unit-translation motion
//! observed through known points (resection), robust weighted means, and the
//! fusion of a point's estimates over keyframes.
//!
//! # Frames
//! The motion is `X_c = R X_K + s t` (`geometry` convention; `t` unit, `s`
//! metric). Camera `k` sits at `c_k` in the rig frame and its rig-frame
//! bearings `b` start there: the point is `X = c_k + lambda b`. With the
//! spherical model every `c_k = 0`; the true offsets (centimetres on the
//! UAV) matter here because the rig's rotation moves an off-centre camera by
//! `(I - R) c_k`, several percent of a keyframe baseline.
//!
//! # Triangulation ([`triangulate_metric`])
//! Both rays in frame `c`: from `K`, origin `R c_k + s t`, direction `R b_K`;
//! from `c`, origin `c_k`, direction `b_c`. The point is the midpoint of the
//! closest points (`geometry::triangulate::closest_points_on_rays`), both
//! ray parameters positive (cheirality). With bearing noise `sigma` (rad) on
//! each ray and the angle `alpha` between the rays, the depth along the ray
//! has variance `var = 2 (d sigma / sin alpha)^2` (`d` the distance from
//! camera `c`), the weight used to fuse and to weigh scale observations.
//!
//! # Scale by resection ([`scale_observation`])
//! A point `X_K` known in frame `K` is seen from `c` along `b_c`:
//! `b_c ~ R X_K + s t - c_k = a + s t` with `a = R X_K - c_k`, so
//! `b_c x (a + s t) = 0`, linear in `s`:
//! `s = -(u . v) / |u|^2`, `u = b_c x t`, `v = b_c x a`.
//! Its variance has a bearing term `(sigma |a + s t| / |u|)^2` (`|u|` = sine
//! of the angle between the bearing and the translation: points near the
//! epipoles say nothing) and a structure term `s^2 var_X / d_K^2` (a depth
//! error of `X` is a proportional scale error). [`robust_weighted_mean`]
//! combines the observations: weighted median, rejection of normalised
//! residuals beyond 3 robust standard deviations (1.4826 MAD, at least the
//! model's 1), weighted mean
//! of the rest. Unlike the ratio of two triangulations, this is well
//! conditioned at any parallax: it is used for every frame set.
//!
//! # Fusion ([`fuse`])
//! Two estimates of one point (the previous one carried into the new frame,
//! and a new triangulation) are combined by inverse-variance weights when
//! they agree within 3 sigma, else rejected (the track is suspect).

use nalgebra::Vector3;

use crate::geometry::triangulate::closest_points_on_rays;
use crate::geometry::RelPose;

/// A point triangulated between `K` and `c`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Triangulated {
    /// In rig frame `c`, metres.
    pub x_c: Vector3<f64>,
    /// Angle between the two rays, radians.
    pub angle_rad: f64,
    /// Variance of the depth along the ray, m^2.
    pub depth_var: f64,
}

/// Triangulates `b_K <-> b_c` of the camera centred at `centre_rig` under the
/// metric motion `(pose.rotation, scale * pose.translation)`; `None` for
/// (near) parallel rays, a point behind either camera, or non-finite input.
pub fn triangulate_metric(
    pose: &RelPose,
    scale: f64,
    centre_rig: &Vector3<f64>,
    b_k: &Vector3<f64>,
    b_c: &Vector3<f64>,
    sigma_rad: f64,
) -> Option<Triangulated> {
    let o_a = pose.rotation * centre_rig + pose.translation * scale;
    let d_a = pose.rotation * b_k;
    let (l_a, l_c) = closest_points_on_rays(&o_a, &d_a, centre_rig, b_c)?;
    if !(l_a > 0.0 && l_c > 0.0) {
        return None;
    }
    let x_c = ((o_a + d_a * l_a) + (centre_rig + b_c * l_c)) * 0.5;
    let sin = d_a.cross(b_c).norm() / (d_a.norm() * b_c.norm());
    let angle_rad = sin.atan2(d_a.dot(b_c) / (d_a.norm() * b_c.norm()));
    let d = (x_c - centre_rig).norm();
    let depth_var = 2.0 * (d * sigma_rad / sin).powi(2);
    (x_c.iter().all(|v| v.is_finite()) && depth_var.is_finite() && depth_var > 0.0).then_some(
        Triangulated {
            x_c,
            angle_rad,
            depth_var,
        },
    )
}

/// Bearings within this sine of the translation direction carry no scale.
const MIN_SCALE_SIN: f64 = 0.035;

/// One point's observation `(s, var_s)` of the scale of `pose` (unit
/// translation): `x_k` known in frame `K` with depth variance `x_var`, seen
/// along `b_c` by the camera centred at `centre_rig` (see module doc).
pub fn scale_observation(
    pose: &RelPose,
    centre_rig: &Vector3<f64>,
    x_k: &Vector3<f64>,
    x_var: f64,
    b_c: &Vector3<f64>,
    sigma_rad: f64,
) -> Option<(f64, f64)> {
    let a = pose.rotation * x_k - centre_rig;
    let u = b_c.cross(&pose.translation);
    let uu = u.norm_squared();
    if !(uu > MIN_SCALE_SIN * MIN_SCALE_SIN) {
        return None;
    }
    let s = -u.dot(&b_c.cross(&a)) / uu;
    let d_c = (a + pose.translation * s).norm();
    let d_k = (x_k - centre_rig).norm();
    // The point must stay in front of the camera at c.
    if !(b_c.dot(&(a + pose.translation * s)) > 0.0 && d_k > 1e-6) {
        return None;
    }
    let var = (sigma_rad * d_c).powi(2) / uu + s * s * x_var / (d_k * d_k);
    (s.is_finite() && var.is_finite() && var > 0.0).then_some((s, var))
}

/// Result of [`robust_weighted_mean`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobustMean {
    pub value: f64,
    /// Standard deviation of `value`.
    pub sigma: f64,
    /// Observations kept.
    pub used: usize,
}

/// Fewest observations for a robust mean.
pub const MIN_OBSERVATIONS: usize = 3;

/// Robust inverse-variance mean of `(value, variance)` observations (see
/// module doc). Reorders `obs`; `scratch` is reused (no allocation once it
/// has grown). `None` with fewer than [`MIN_OBSERVATIONS`] valid ones.
pub fn robust_weighted_mean(obs: &mut [(f64, f64)], scratch: &mut Vec<f64>) -> Option<RobustMean> {
    let valid = |&(v, var): &(f64, f64)| v.is_finite() && var.is_finite() && var > 0.0;
    if obs.iter().filter(|o| valid(o)).count() < MIN_OBSERVATIONS {
        return None;
    }
    // Invalid ones sort last (NaN values compare greatest in total_cmp when
    // positive; mark them explicitly).
    for o in obs.iter_mut() {
        if !valid(o) {
            *o = (f64::INFINITY, f64::INFINITY);
        }
    }
    obs.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
    let n = obs.iter().take_while(|o| o.0.is_finite()).count();
    let obs = &obs[..n];
    let total: f64 = obs.iter().map(|o| 1.0 / o.1).sum();
    let mut acc = 0.0;
    let mut median = obs[n - 1].0;
    for o in obs {
        acc += 1.0 / o.1;
        if acc >= 0.5 * total {
            median = o.0;
            break;
        }
    }
    scratch.clear();
    scratch.extend(obs.iter().map(|o| (o.0 - median).abs() / o.1.sqrt()));
    let mid = scratch.len() / 2;
    let (_, mad, _) = scratch.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    // Never tighter than 3 model sigmas (exact data has a zero MAD).
    let tol = 3.0 * (1.4826 * *mad).max(1.0);
    let (mut sw, mut swv, mut used) = (0.0, 0.0, 0usize);
    for o in obs {
        if (o.0 - median).abs() / o.1.sqrt() <= tol {
            sw += 1.0 / o.1;
            swv += o.0 / o.1;
            used += 1;
        }
    }
    if used < MIN_OBSERVATIONS || !(sw > 0.0) {
        return None;
    }
    let value = swv / sw;
    let chi2: f64 = obs
        .iter()
        .filter(|o| (o.0 - median).abs() / o.1.sqrt() <= tol)
        .map(|o| (o.0 - value).powi(2) / o.1)
        .sum();
    let red = (chi2 / (used - 1) as f64).max(1.0);
    let sigma = (red / sw).sqrt();
    (value.is_finite() && sigma.is_finite()).then_some(RobustMean { value, sigma, used })
}

/// Inverse-variance fusion of two estimates of a point; `None` when they
/// differ by more than 3 sigma.
pub fn fuse(
    x_1: &Vector3<f64>,
    var_1: f64,
    x_2: &Vector3<f64>,
    var_2: f64,
) -> Option<(Vector3<f64>, f64)> {
    if !((x_1 - x_2).norm_squared() <= 9.0 * (var_1 + var_2)) {
        return None;
    }
    let (w_1, w_2) = (1.0 / var_1, 1.0 / var_2);
    let x = (x_1 * w_1 + x_2 * w_2) / (w_1 + w_2);
    let var = 1.0 / (w_1 + w_2);
    (x.iter().all(|v| v.is_finite()) && var.is_finite() && var > 0.0).then_some((x, var))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn motion() -> (RelPose, f64) {
        let pose = RelPose {
            rotation: Rotation3::from_scaled_axis(Vector3::new(0.02, -0.15, 0.03)),
            translation: Vector3::new(0.3, -0.1, 1.0).normalize(),
        };
        (pose, 0.37)
    }

    /// Bearings of a world point (given in frame K) seen by a camera centred
    /// at `c` in both frames.
    fn observe(
        pose: &RelPose,
        s: f64,
        c: &Vector3<f64>,
        x_k: &Vector3<f64>,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let x_c = pose.rotation * x_k + pose.translation * s;
        ((x_k - c).normalize(), (x_c - c).normalize())
    }

    #[test]
    fn triangulation_with_offsets_is_exact() {
        let (pose, s) = motion();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..200 {
            let c = Vector3::new(rng.gen_range(-0.1..0.1), 0.0, rng.gen_range(-0.1..0.1));
            let x_k = Vector3::new(
                rng.gen_range(-5.0..5.0),
                rng.gen_range(-5.0..5.0),
                rng.gen_range(-8.0..8.0),
            );
            let (b_k, b_c) = observe(&pose, s, &c, &x_k);
            let Some(t) = triangulate_metric(&pose, s, &c, &b_k, &b_c, 1e-3) else {
                continue;
            };
            let x_c = pose.rotation * x_k + pose.translation * s;
            assert!(
                (t.x_c - x_c).norm() < 1e-8 * x_c.norm(),
                "{} vs {}",
                t.x_c,
                x_c
            );
            assert!(t.angle_rad > 0.0 && t.depth_var > 0.0);
            // The centred (spherical) triangulation is biased by the offset.
            if c.norm() > 0.05 && t.angle_rad > 0.05 {
                let central = triangulate_metric(&pose, s, &Vector3::zeros(), &b_k, &b_c, 1e-3);
                if let Some(ct) = central {
                    assert!((ct.x_c - x_c).norm() > 1e-6);
                }
            }
        }
        // Behind the camera, parallel rays and NaN: no point.
        let c = Vector3::zeros();
        let b = Vector3::z();
        assert!(triangulate_metric(&pose, s, &c, &b, &-b, 1e-3).is_none());
        assert!(triangulate_metric(&RelPose::identity(), 0.0, &c, &b, &b, 1e-3).is_none());
        let nan = Vector3::new(f64::NAN, 0.0, 1.0);
        assert!(triangulate_metric(&pose, s, &c, &nan, &b, 1e-3).is_none());
    }

    #[test]
    fn resection_recovers_the_scale_with_offsets() {
        let (pose, s) = motion();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut obs = Vec::new();
        for i in 0..300 {
            let c = [
                Vector3::zeros(),
                Vector3::new(0.07, 0.0, -0.07),
                Vector3::new(0.0, 0.0, -0.1),
            ][i % 3];
            let x_k = Vector3::new(
                rng.gen_range(-5.0..5.0),
                rng.gen_range(-5.0..5.0),
                rng.gen_range(-8.0..8.0),
            );
            let (_, b_c) = observe(&pose, s, &c, &x_k);
            if let Some(o) = scale_observation(&pose, &c, &x_k, 0.01, &b_c, 1e-3) {
                assert!((o.0 - s).abs() < 1e-9, "{} vs {s}", o.0);
                obs.push(o);
            }
        }
        assert!(obs.len() > 250);
        // 20% gross outliers do not move the robust mean.
        let n = obs.len();
        for o in obs.iter_mut().take(n / 5) {
            o.0 *= 3.0;
        }
        let m = robust_weighted_mean(&mut obs, &mut Vec::new()).unwrap();
        assert!((m.value - s).abs() < 1e-9, "{m:?}");
        assert!(m.used >= n - n / 5 && m.used < n, "{m:?}");
    }

    #[test]
    fn noisy_resection_is_accurate_and_its_sigma_honest() {
        let (pose, s) = motion();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let sigma = 0.5 / 380.0;
        let mut errs = Vec::new();
        let mut sigmas = Vec::new();
        for _ in 0..50 {
            let mut obs = Vec::new();
            for _ in 0..300 {
                let x_k = Vector3::new(
                    rng.gen_range(-5.0..5.0),
                    rng.gen_range(-5.0..5.0),
                    rng.gen_range(-8.0..8.0),
                );
                let (_, b_c) = observe(&pose, s, &Vector3::zeros(), &x_k);
                let noise = Vector3::new(
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                ) * (sigma * 3f64.sqrt());
                let b_c = (b_c + noise).normalize();
                if let Some(o) = scale_observation(&pose, &Vector3::zeros(), &x_k, 0.0, &b_c, sigma)
                {
                    obs.push(o);
                }
            }
            let m = robust_weighted_mean(&mut obs, &mut Vec::new()).unwrap();
            errs.push(m.value - s);
            sigmas.push(m.sigma);
        }
        let rms = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
        let mean_sigma = sigmas.iter().sum::<f64>() / sigmas.len() as f64;
        assert!(rms < 0.005 * s, "rms {rms}");
        assert!(
            rms < 2.0 * mean_sigma && rms > 0.3 * mean_sigma,
            "{rms} vs {mean_sigma}"
        );
    }

    #[test]
    fn degenerate_scale_inputs() {
        let (pose, _) = motion();
        // Bearing along the translation: no information.
        let b = pose.translation;
        assert!(scale_observation(&pose, &Vector3::zeros(), &(b * 5.0), 0.0, &b, 1e-3).is_none());
        let nan = Vector3::new(f64::NAN, 0.0, 0.0);
        assert!(
            scale_observation(&pose, &Vector3::zeros(), &nan, 0.0, &Vector3::x(), 1e-3).is_none()
        );
        let mut scratch = Vec::new();
        assert!(robust_weighted_mean(&mut [], &mut scratch).is_none());
        assert!(robust_weighted_mean(&mut [(1.0, 1.0), (f64::NAN, 1.0)], &mut scratch).is_none());
        let mut some = [
            (1.0, 1.0),
            (1.0, 0.0),
            (2.0, 1.0),
            (1.5, f64::NAN),
            (1.2, 1.0),
        ];
        let m = robust_weighted_mean(&mut some, &mut scratch).unwrap();
        assert_eq!(m.used, 3);
    }

    #[test]
    fn fusion_weights_and_gates() {
        let a = Vector3::new(0.0, 0.0, 5.0);
        let b = Vector3::new(0.0, 0.0, 5.2);
        let (x, var) = fuse(&a, 0.01, &b, 0.03).unwrap();
        assert!((x.z - 5.05).abs() < 1e-12 && (var - 0.0075).abs() < 1e-12);
        assert!(fuse(&a, 0.0001, &b, 0.0001).is_none());
        assert!(fuse(&a, f64::NAN, &b, 1.0).is_none());
    }
}
