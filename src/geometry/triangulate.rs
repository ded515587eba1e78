//! Two-view triangulation of bearings and the cheirality test.
//!
//! Convention (see the `geometry` module doc): `X_2 = R_2_1 X_1 + t_2_1`.
//! A correspondence `(b_1, b_2)` (bearings in frames 1 and 2, any direction
//! on the sphere) defines two rays expressed in frame 2:
//! ray 1 from camera centre 1 (`t_2_1` in frame 2) along `R_2_1 b_1`, and
//! ray 2 from the origin along `b_2`. The depths `(lambda_1, lambda_2)`
//! minimise `|lambda_1 R b_1 + t - lambda_2 b_2|^2` (the closest points of the
//! two rays; the midpoint method). Depths are along the bearings, so a
//! point in front of a spherical camera has positive depth whatever the sign
//! of the bearing's z component.
//!
//! Closest points of rays `o_a + s_a d_a` and `o_b + s_b d_b`, with
//! `w = o_a - o_b`, solve the 2x2 normal equations
//! `[d_a.d_a, -d_a.d_b; d_a.d_b, -d_b.d_b] [s_a; s_b] = -[d_a.w; d_b.w]`,
//! whose determinant is `-|d_a x d_b|^2` (computed from the cross product,
//! which is accurate for nearly parallel rays):
//! `s_a = (d_a.d_b d_b.w - d_b.d_b d_a.w) / |d_a x d_b|^2`,
//! `s_b = (d_a.d_a d_b.w - d_a.d_b d_a.w) / |d_a x d_b|^2`.

use nalgebra::Vector3;

use crate::geometry::RelPose;

/// Rays whose directions make an angle with `sin < 1e-10` are treated as
/// parallel (no depth).
const PARALLEL_SIN2: f64 = 1e-20;

/// General rays (origin, direction) both expressed in one frame: parameters (s_a, s_b) of the closest points
/// origin_a + s_a dir_a, origin_b + s_b dir_b. Used by the generalized (offset-camera) model.
///
/// `None` when the rays are (near) parallel or the input is not finite.
/// Directions need not be unit (parameters are then in units of them).
pub fn closest_points_on_rays(
    o_a: &Vector3<f64>,
    d_a: &Vector3<f64>,
    o_b: &Vector3<f64>,
    d_b: &Vector3<f64>,
) -> Option<(f64, f64)> {
    let w = o_a - o_b;
    let aa = d_a.norm_squared();
    let bb = d_b.norm_squared();
    let ab = d_a.dot(d_b);
    let wa = d_a.dot(&w);
    let wb = d_b.dot(&w);
    let cross2 = d_a.cross(d_b).norm_squared();
    // Also rejects NaN and zero directions.
    if !(cross2 > PARALLEL_SIN2 * aa * bb && (aa * bb).is_finite()) {
        return None;
    }
    let s_a = (ab * wb - bb * wa) / cross2;
    let s_b = (aa * wb - ab * wa) / cross2;
    (s_a.is_finite() && s_b.is_finite()).then_some((s_a, s_b))
}

/// Depths (lambda_1, lambda_2) with lambda_2 b_2 ~= lambda_1 R b_1 + t (least squares / midpoint); None when
/// the rays are (near) parallel or inputs non-finite.
pub fn triangulate_depths(
    pose: &RelPose,
    b_1: &Vector3<f64>,
    b_2: &Vector3<f64>,
) -> Option<(f64, f64)> {
    let d_1 = pose.rotation * b_1;
    closest_points_on_rays(&pose.translation, &d_1, &Vector3::zeros(), b_2)
}

/// The point in frame-1 coordinates (midpoint of the two rays).
pub fn triangulate_point(
    pose: &RelPose,
    b_1: &Vector3<f64>,
    b_2: &Vector3<f64>,
) -> Option<Vector3<f64>> {
    let (lambda_1, lambda_2) = triangulate_depths(pose, b_1, b_2)?;
    // Closest point on ray 2, mapped to frame 1: X_1 = R^T (X_2 - t).
    let on_ray_2 = pose.rotation.inverse() * (b_2 * lambda_2 - pose.translation);
    Some((b_1 * lambda_1 + on_ray_2) * 0.5)
}

/// Both depths positive (> 0).
pub fn cheirality_ok(pose: &RelPose, b_1: &Vector3<f64>, b_2: &Vector3<f64>) -> bool {
    matches!(triangulate_depths(pose, b_1, b_2), Some((l_1, l_2)) if l_1 > 0.0 && l_2 > 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use crate::geometry::test_support::unit;

    fn random_pose(rng: &mut ChaCha8Rng) -> RelPose {
        let angle = rng.gen_range(0.0..30.0_f64).to_radians();
        RelPose {
            rotation: Rotation3::from_scaled_axis(unit(rng) * angle),
            translation: unit(rng) * rng.gen_range(0.1..1.0),
        }
    }

    #[test]
    fn exact_depths_and_points_all_around_the_sphere() {
        let mut rng = ChaCha8Rng::seed_from_u64(10);
        let mut backward = 0;
        for _ in 0..2000 {
            let pose = random_pose(&mut rng);
            let x_1 = unit(&mut rng) * rng.gen_range(2.0..20.0);
            let x_2 = pose.transform(&x_1);
            let (b_1, b_2) = (x_1.normalize(), x_2.normalize());
            if b_1.z < 0.0 {
                backward += 1;
            }
            let Some((l_1, l_2)) = triangulate_depths(&pose, &b_1, &b_2) else {
                panic!("no depth");
            };
            assert!((l_1 - x_1.norm()).abs() < 1e-9 * x_1.norm());
            assert!((l_2 - x_2.norm()).abs() < 1e-9 * x_2.norm());
            let Some(p) = triangulate_point(&pose, &b_1, &b_2) else {
                panic!("no point");
            };
            assert!((p - x_1).norm() < 1e-9 * x_1.norm());
            assert!(cheirality_ok(&pose, &b_1, &b_2));
            // Behind camera 1 or 2 (or both): flipped bearings fail.
            assert!(!cheirality_ok(&pose, &-b_1, &b_2));
            assert!(!cheirality_ok(&pose, &b_1, &-b_2));
            assert!(!cheirality_ok(&pose, &-b_1, &-b_2));
            // Wrong translation sign: the point is behind.
            let flipped = RelPose {
                rotation: pose.rotation,
                translation: -pose.translation,
            };
            assert!(!cheirality_ok(&flipped, &b_1, &b_2));
        }
        assert!(backward > 800, "backward bearings were exercised");
    }

    #[test]
    fn noisy_midpoint_is_close() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut worst_rel = 0.0_f64;
        for _ in 0..1000 {
            let pose = RelPose {
                rotation: Rotation3::from_scaled_axis(unit(&mut rng) * 0.3),
                translation: unit(&mut rng),
            };
            let x_1 = unit(&mut rng) * rng.gen_range(2.0..5.0);
            let noise = |rng: &mut ChaCha8Rng| unit(rng) * 1e-4;
            let b_1 = (x_1.normalize() + noise(&mut rng)).normalize();
            let b_2 = (pose.transform(&x_1).normalize() + noise(&mut rng)).normalize();
            let ray_sin = (pose.rotation * x_1.normalize())
                .cross(&pose.transform(&x_1).normalize())
                .norm();
            if ray_sin < 0.1 {
                continue;
            }
            let Some(p) = triangulate_point(&pose, &b_1, &b_2) else {
                panic!("no point");
            };
            worst_rel = worst_rel.max((p - x_1).norm() / x_1.norm());
        }
        assert!(worst_rel < 1e-2, "worst relative error {worst_rel}");
    }

    #[test]
    fn general_rays_closest_points() {
        let o_a = Vector3::new(0.0, 0.0, 0.0);
        let d_a = Vector3::new(2.0, 0.0, 0.0);
        let o_b = Vector3::new(5.0, -3.0, 1.0);
        let d_b = Vector3::new(0.0, 1.0, 0.0);
        let Some((s_a, s_b)) = closest_points_on_rays(&o_a, &d_a, &o_b, &d_b) else {
            panic!("no solution");
        };
        assert!((s_a - 2.5).abs() < 1e-14 && (s_b - 3.0).abs() < 1e-14);
        // Symmetric in the role of the rays.
        let Some((t_b, t_a)) = closest_points_on_rays(&o_b, &d_b, &o_a, &d_a) else {
            panic!("no solution");
        };
        assert!((t_a - s_a).abs() < 1e-14 && (t_b - s_b).abs() < 1e-14);
        // Random skew rays: the connecting segment is perpendicular to both.
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        for _ in 0..100 {
            let (o_a, d_a, o_b, d_b) = (
                unit(&mut rng) * 3.0,
                unit(&mut rng),
                unit(&mut rng),
                unit(&mut rng) * 0.5,
            );
            let Some((s_a, s_b)) = closest_points_on_rays(&o_a, &d_a, &o_b, &d_b) else {
                continue;
            };
            let seg = (o_a + d_a * s_a) - (o_b + d_b * s_b);
            assert!(seg.dot(&d_a).abs() < 1e-10 && seg.dot(&d_b).abs() < 1e-10);
        }
    }

    #[test]
    fn degenerate_input() {
        let pose = RelPose {
            rotation: Rotation3::identity(),
            translation: Vector3::new(1.0, 0.0, 0.0),
        };
        let b = Vector3::new(0.0, 0.0, 1.0);
        let nan = Vector3::new(f64::NAN, 0.0, 1.0);
        let inf = Vector3::new(f64::INFINITY, 0.0, 1.0);
        // Parallel rays.
        assert_eq!(triangulate_depths(&pose, &b, &b), None);
        assert!(!cheirality_ok(&pose, &b, &b));
        // Pure rotation: parallel rays from one centre.
        assert_eq!(triangulate_depths(&RelPose::identity(), &b, &b), None);
        // Non-finite or zero bearings.
        assert_eq!(triangulate_depths(&pose, &nan, &b), None);
        assert_eq!(triangulate_depths(&pose, &b, &inf), None);
        assert_eq!(triangulate_depths(&pose, &Vector3::zeros(), &b), None);
        assert_eq!(triangulate_point(&pose, &b, &Vector3::zeros()), None);
        assert!(!cheirality_ok(&pose, &nan, &nan));
        let bad_pose = RelPose {
            rotation: Rotation3::identity(),
            translation: Vector3::new(f64::NAN, 0.0, 0.0),
        };
        let b_2 = Vector3::new(0.0, 1.0, 0.0);
        assert_eq!(triangulate_depths(&bad_pose, &b, &b_2), None);
        assert_eq!(
            closest_points_on_rays(&b, &b, &Vector3::zeros(), &(b * -2.0)),
            None
        );
    }
}
