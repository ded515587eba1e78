//! Scale propagation and trajectory integration (paper Sec. IV-B).
//!
//! Each two-view motion is known up to scale: its translation has unit
//! length. Consecutive motions are tied together through structure: a point
//! triangulated from motion (i, j) at unit scale, `Y_n`, and the same point
//! from the previous reconstruction, `X_n`, both expressed in the same rig
//! frame, satisfy `X_n = s Y_n` for the ratio `s` of travelled distances.
//! The paper minimises `sum_n || X_n - s Y_n ||^2` with Levenberg-Marquardt;
//! that cost is quadratic in the single unknown `s`, so its minimiser is the
//! closed form `s = sum X_n . Y_n / sum Y_n . Y_n`, used here after a robust
//! start (median of log depth ratios) that rejects points whose ratio is
//! inconsistent (bad tracks, points near the epipoles with unstable depth).
//!
//! Integration (Eq. 2): with `X_j = R_j_i X_i + s t_j_i`, the rig pose in the
//! world is `T_world_rig_j = T_world_rig_i * (R_j_i, s t_j_i)^-1`.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use super::{EstimateError, RelPose};

/// The ratio between two reconstructions of the same points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScaleEstimate {
    /// `s` such that `X_prev ~= s Y_new`.
    pub scale: f64,
    /// Points used in the final least-squares fit.
    pub inliers: usize,
    /// Median absolute deviation of the log ratios (dimensionless spread).
    pub log_mad: f64,
}

/// Points needed for a scale estimate.
pub const MIN_SCALE_POINTS: usize = 3;

/// Estimates `s` minimising `sum || x_prev_n - s y_new_n ||^2` over the
/// consistent points. `scratch` is reused between calls (no allocation once
/// it has grown to the number of points).
pub fn scale_ratio(
    x_prev: &[Vector3<f64>],
    y_new: &[Vector3<f64>],
    scratch: &mut Vec<f64>,
) -> Result<ScaleEstimate, EstimateError> {
    if x_prev.len() != y_new.len() {
        return Err(EstimateError::LengthMismatch {
            len_1: x_prev.len(),
            len_2: y_new.len(),
        });
    }
    scratch.clear();
    for (x, y) in x_prev.iter().zip(y_new) {
        let (nx, ny) = (x.norm(), y.norm());
        // Same direction (both reconstructions see the point on the same side).
        if nx.is_finite() && ny.is_finite() && nx > 1e-9 && ny > 1e-9 && x.dot(y) > 0.0 {
            scratch.push((nx / ny).ln());
        }
    }
    if scratch.len() < MIN_SCALE_POINTS {
        return Err(EstimateError::TooFewPoints {
            got: scratch.len(),
            need: MIN_SCALE_POINTS,
        });
    }
    let med = median_in_place(scratch);
    for v in scratch.iter_mut() {
        *v = (*v - med).abs();
    }
    let mad = median_in_place(scratch).max(1e-3);
    // Keep points within 3 robust standard deviations (1.4826 MAD) of the median.
    let tol = 3.0 * 1.4826 * mad;
    let (mut num, mut den, mut used) = (0.0, 0.0, 0usize);
    for (x, y) in x_prev.iter().zip(y_new) {
        let (nx, ny) = (x.norm(), y.norm());
        if !(nx > 1e-9 && ny > 1e-9 && nx.is_finite() && ny.is_finite() && x.dot(y) > 0.0) {
            continue;
        }
        if ((nx / ny).ln() - med).abs() <= tol {
            num += x.dot(y);
            den += y.dot(y);
            used += 1;
        }
    }
    if used < MIN_SCALE_POINTS || den <= 0.0 {
        return Err(EstimateError::Degenerate("scale: no consistent points"));
    }
    let scale = num / den;
    if !(scale.is_finite() && scale > 0.0) {
        return Err(EstimateError::Degenerate("scale: non-positive ratio"));
    }
    Ok(ScaleEstimate {
        scale,
        inliers: used,
        log_mad: mad,
    })
}

/// Median by selection; reorders `v`. `v` must be non-empty.
fn median_in_place(v: &mut [f64]) -> f64 {
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    *m
}

/// Eq. 2: the rig pose at frame set j from the pose at i and the motion
/// `X_j = R_j_i X_i + scale * t_j_i`.
pub fn integrate(
    t_world_rig_i: &Isometry3<f64>,
    motion_j_i: &RelPose,
    scale: f64,
) -> Isometry3<f64> {
    let t_rig_j_rig_i = Isometry3::from_parts(
        Translation3::from(motion_j_i.translation * scale),
        UnitQuaternion::from_rotation_matrix(&motion_j_i.rotation),
    );
    t_world_rig_i * t_rig_j_rig_i.inverse()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_scale_is_recovered() {
        let y: Vec<Vector3<f64>> = (0..50)
            .map(|i| {
                Vector3::new(
                    i as f64 * 0.3 - 7.0,
                    (i % 7) as f64 - 3.0,
                    4.0 + (i % 5) as f64,
                )
            })
            .collect();
        let x: Vec<Vector3<f64>> = y.iter().map(|p| p * 2.5).collect();
        let s = scale_ratio(&x, &y, &mut Vec::new()).unwrap();
        assert!((s.scale - 2.5).abs() < 1e-12);
        assert_eq!(s.inliers, 50);
    }

    #[test]
    fn outliers_do_not_move_the_scale() {
        let y: Vec<Vector3<f64>> = (0..100)
            .map(|i| Vector3::new((i as f64 * 0.37).sin() * 5.0, (i as f64 * 0.11).cos(), 6.0))
            .collect();
        let mut x: Vec<Vector3<f64>> = y
            .iter()
            .enumerate()
            .map(|(i, p)| p * 0.8 * (1.0 + 0.01 * ((i as f64) * 1.7).sin()))
            .collect();
        for p in x.iter_mut().take(20) {
            *p *= 5.0;
        }
        let s = scale_ratio(&x, &y, &mut Vec::new()).unwrap();
        assert!((s.scale - 0.8).abs() < 0.01, "{}", s.scale);
        assert!(s.inliers >= 75 && s.inliers <= 80, "{}", s.inliers);
    }

    #[test]
    fn degenerate_inputs_are_errors() {
        let mut scratch = Vec::new();
        assert!(scale_ratio(&[], &[], &mut scratch).is_err());
        let a = vec![Vector3::new(1.0, 0.0, 0.0); 2];
        assert!(scale_ratio(&a, &a[..1], &mut scratch).is_err());
        let nan = vec![Vector3::new(f64::NAN, 0.0, 0.0); 10];
        assert!(scale_ratio(&nan, &nan, &mut scratch).is_err());
        let zero = vec![Vector3::zeros(); 10];
        assert!(scale_ratio(&zero, &a.repeat(5), &mut scratch).is_err());
    }

    #[test]
    fn integration_composes_motions() {
        // Rig moves forward 1 m along its z then turns 90 degrees about y.
        let step = Isometry3::new(Vector3::new(0.0, 0.0, 1.0), Vector3::new(0.0, 0.5, 0.0));
        let motion = RelPose {
            rotation: step.inverse().rotation.to_rotation_matrix(),
            translation: step.inverse().translation.vector,
        };
        let mut t = Isometry3::identity();
        for _ in 0..4 {
            t = integrate(&t, &motion, 1.0);
        }
        let expected = step * step * step * step;
        assert!((t.translation.vector - expected.translation.vector).norm() < 1e-12);
        assert!(
            t.rotation
                .rotation_to(&expected.rotation)
                .scaled_axis()
                .norm()
                < 1e-12
        );
        // Scale doubles the travelled distance.
        let t2 = integrate(&Isometry3::identity(), &motion, 2.0);
        assert!((t2.translation.vector.norm() - 2.0).abs() < 1e-12);
    }
}
