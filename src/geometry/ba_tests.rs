//! Tests of the bundle adjustment: Jacobians against finite differences,
//! convergence on synthetic windows, the offset scale, robustness to noise,
//! outliers and degenerate windows, and the motion-only refinement.

use super::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn cams() -> Vec<BaCamera> {
    BaCamera::from_rig(&Rig::builtin_uav())
}

fn rms_all(cams: &[BaCamera], prob: &BaProblem) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for o in prob.observations.iter().filter(|o| o.inlier) {
        if let Some(e2) = reprojection_error2(
            cams,
            &prob.poses[o.pose as usize],
            &prob.points[o.point as usize],
            o,
        ) {
            s += e2;
            n += 1;
        }
    }
    (s / n.max(1) as f64).sqrt()
}

#[test]
fn jacobians_match_finite_differences() {
    let cams = cams();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut checked = 0;
    for _ in 0..2000 {
        let r = Rotation3::new(Vector3::new(
            rng.gen_range(-0.3..0.3),
            rng.gen_range(-0.3..0.3),
            rng.gen_range(-0.3..0.3),
        ));
        let t = Vector3::new(
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
        );
        let x = Vector3::new(
            rng.gen_range(-5.0..5.0),
            rng.gen_range(-5.0..5.0),
            rng.gen_range(-5.0..5.0),
        );
        let k = rng.gen_range(0..cams.len());
        let f = |r: &Rotation3<f64>, t: &Vector3<f64>, x: &Vector3<f64>| {
            cams[k].project_rig(&(r * x + t)).map(|p| p.0)
        };
        let x_rig = r * x + t;
        let Some((_, a)) = cams[k].project_rig(&x_rig) else {
            continue;
        };
        if f(&r, &t, &x).is_none_or(|p| !cams[k].model.in_image(&p)) {
            continue;
        }
        let jp_rot = a * -x_rig.cross_matrix();
        let jl = a * r.matrix();
        let h = 1e-6;
        for d in 0..3 {
            let mut e = Vector3::zeros();
            e[d] = h;
            // Rotation (left perturbation).
            let (rp, rm) = (Rotation3::new(e) * r, Rotation3::new(-e) * r);
            let (tp, tm) = (Rotation3::new(e) * t, Rotation3::new(-e) * t);
            let (Some(p1), Some(p2)) = (f(&rp, &tp, &x), f(&rm, &tm, &x)) else {
                continue;
            };
            let num = (p1 - p2) / (2.0 * h);
            let ana = jp_rot.column(d);
            assert!(
                (num - ana).norm() < 1e-4 * (1.0 + ana.norm()),
                "rot {d}: {num} vs {ana}"
            );
            // Translation.
            let (Some(p1), Some(p2)) = (f(&r, &(t + e), &x), f(&r, &(t - e), &x)) else {
                continue;
            };
            let num = (p1 - p2) / (2.0 * h);
            assert!((num - a.column(d)).norm() < 1e-4 * (1.0 + a.column(d).norm()));
            // Point.
            let (Some(p1), Some(p2)) = (f(&r, &t, &(x + e)), f(&r, &t, &(x - e))) else {
                continue;
            };
            let num = (p1 - p2) / (2.0 * h);
            assert!((num - jl.column(d)).norm() < 1e-4 * (1.0 + jl.column(d).norm()));
        }
        checked += 1;
    }
    assert!(checked > 30, "{checked}");
}

#[test]
fn noise_free_window_converges_to_the_truth() {
    let cams = cams();
    let truth = synthetic_window(&cams, 8, 300, 0.0, 1);
    let mut prob = truth.clone();
    perturb_window(&mut prob, 2, 0.05, 0.1, 2);
    let before = rms_all(&cams, &prob);
    let mut ba = BundleAdjuster::new(BaOptions {
        iterations: 30,
        ..BaOptions::default()
    });
    let rep = ba.solve(&cams, &mut prob);
    assert!(rep.solved, "{rep:?}");
    let after = rms_all(&cams, &prob);
    assert!(
        before > 1.0 && after < 1e-6,
        "{before} -> {after} ({rep:?})"
    );
    for (p, q) in prob.poses.iter().zip(&truth.poses) {
        assert!((p.translation.vector - q.translation.vector).norm() < 1e-6);
        assert!(p.rotation.angle_to(&q.rotation) < 1e-7);
    }
    let worst = prob
        .points
        .iter()
        .zip(&truth.points)
        .map(|(a, b)| (a - b).norm())
        .fold(0.0, f64::max);
    assert!(worst < 1e-4, "{worst}");
    // The gauge: pose 0 fixed, pose 1 at its distance from pose 0.
    assert_eq!(prob.poses[0], truth.poses[0]);
    let dist =
        |p: &BaProblem| (p.poses[1].translation.vector - p.poses[0].translation.vector).norm();
    assert!((dist(&prob) - dist(&truth)).abs() < 1e-12);
    // Both fixed without the distance gauge; a perturbed pose 1 stays.
    let mut prob = truth.clone();
    perturb_window(&mut prob, 1, 0.05, 0.1, 3);
    let start = prob.poses[1];
    let mut ba = BundleAdjuster::new(BaOptions {
        iterations: 30,
        distance_gauge: false,
        ..BaOptions::default()
    });
    assert!(ba.solve(&cams, &mut prob).solved);
    assert_eq!(prob.poses[..2], [truth.poses[0], start]);
}

/// The cameras with their offsets `t_cam_rig` multiplied by `k`.
fn with_offsets_scaled(cams: &[BaCamera], k: f64) -> Vec<BaCamera> {
    cams.iter()
        .map(|c| BaCamera {
            t_cam_rig: c.t_cam_rig * k,
            ..*c
        })
        .collect()
}

#[test]
fn offset_scale_is_recovered() {
    // The window is in units of 1/3 m: its cameras sit 3x farther from
    // the rig origin (in window units) than the metric offsets say.
    let metric = cams();
    let truth_scale = 3.0;
    let scaled = with_offsets_scaled(&metric, truth_scale);
    let truth = synthetic_window(&scaled, 8, 300, 0.0, 11);
    let opts = BaOptions {
        iterations: 40,
        estimate_offset_scale: true,
        ..BaOptions::default()
    };
    // Noise-free, started from the metric offsets and perturbed poses:
    // exact scale, exact poses.
    let mut prob = truth.clone();
    perturb_window(&mut prob, 2, 0.02, 0.05, 12);
    let rep = BundleAdjuster::new(opts).solve(&metric, &mut prob);
    assert!(rep.solved, "{rep:?}");
    assert!(
        (rep.offset_scale - truth_scale).abs() < 1e-6,
        "{}",
        rep.offset_scale
    );
    assert!(rep.final_rms_px < 1e-6, "{rep:?}");
    for (p, q) in prob.poses.iter().zip(&truth.poses) {
        assert!((p.translation.vector - q.translation.vector).norm() < 1e-6);
    }
    // With 0.5 px noise: within 5 %, and the plain solve (offsets held at
    // their metric value) fits worse.
    let noisy = synthetic_window(&scaled, 8, 300, 0.5, 13);
    let mut a = noisy.clone();
    let rep = BundleAdjuster::new(opts).solve(&metric, &mut a);
    assert!(
        (rep.offset_scale / truth_scale - 1.0).abs() < 0.05,
        "{}",
        rep.offset_scale
    );
    // Its standard deviation is finite, small, and covers the error.
    let sigma = rep.offset_scale_sigma;
    assert!(sigma > 0.0 && sigma < 0.05 * truth_scale, "{rep:?}");
    assert!(
        (rep.offset_scale - truth_scale).abs() < 4.0 * sigma,
        "{rep:?}"
    );
    let mut b = noisy.clone();
    let plain = BundleAdjuster::new(BaOptions {
        estimate_offset_scale: false,
        ..opts
    })
    .solve(&metric, &mut b);
    assert_eq!(plain.offset_scale, 1.0);
    assert!(rep.final_rms_px < plain.final_rms_px, "{rep:?} {plain:?}");
    // A central rig (no offsets) says nothing about the scale: it stays.
    let central: Vec<BaCamera> = metric
        .iter()
        .map(|c| BaCamera {
            t_cam_rig: Vector3::zeros(),
            ..*c
        })
        .collect();
    let mut c = synthetic_window(&central, 6, 200, 0.3, 14);
    let rep = BundleAdjuster::new(opts).solve(&central, &mut c);
    assert!(rep.solved && rep.offset_scale == 1.0, "{rep:?}");
    assert!(rep.offset_scale_sigma > 1.0, "{rep:?}");
}

#[test]
fn offset_scale_sigma_is_consistent_over_seeds() {
    // NEES of the offset scale over noisy windows: the mean of
    // ((s - s_true) / sigma)^2 is 1 for a consistent sigma (chi-square,
    // 1 dof; 30 samples: 0.45-1.8 at about 99 %).
    let metric = cams();
    let truth_scale = 3.0;
    let scaled = with_offsets_scaled(&metric, truth_scale);
    let opts = BaOptions {
        iterations: 40,
        estimate_offset_scale: true,
        ..BaOptions::default()
    };
    let mut nees = 0.0;
    let n = 30;
    for seed in 0..n {
        let mut prob = synthetic_window(&scaled, 8, 300, 0.5, 100 + seed);
        let rep = BundleAdjuster::new(opts).solve(&metric, &mut prob);
        assert!(rep.solved, "{rep:?}");
        let z = (rep.offset_scale - truth_scale) / rep.offset_scale_sigma;
        nees += z * z;
    }
    nees /= n as f64;
    eprintln!("offset-scale NEES {nees:.2} over {n} windows");
    assert!((0.45..=1.8).contains(&nees), "offset-scale NEES {nees}");
}

#[test]
fn noise_lowers_the_error_and_a_gross_outlier_is_rejected() {
    let cams = cams();
    let truth = synthetic_window(&cams, 10, 400, 0.5, 3);
    let mut prob = truth.clone();
    // Noisy observations of the true geometry; perturb the estimates.
    perturb_window(&mut prob, 2, 0.03, 0.05, 4);
    // One gross outlier.
    prob.observations[17].pixel += Vector2::new(40.0, -25.0);
    let before = rms_all(&cams, &prob);
    let mut ba = BundleAdjuster::new(BaOptions::default());
    let rep = ba.solve(&cams, &mut prob);
    assert!(rep.solved);
    assert!(!prob.observations[17].inlier, "{rep:?}");
    assert!(rep.outliers >= 1 && rep.outliers < 20, "{rep:?}");
    let after = rms_all(&cams, &prob);
    assert!(after < 0.75 && after < 0.2 * before, "{before} -> {after}");
    assert!(rep.final_rms_px < rep.initial_rms_px);
    // Poses near the truth (0.5 px noise): millimetres.
    for (p, q) in prob.poses.iter().zip(&truth.poses) {
        assert!((p.translation.vector - q.translation.vector).norm() < 0.01);
    }
}

#[test]
fn degenerate_windows_do_not_diverge_or_panic() {
    let cams = cams();
    let mut ba = BundleAdjuster::new(BaOptions::default());
    // One pose; two poses (both fixed); no points.
    let truth = synthetic_window(&cams, 6, 100, 0.3, 6);
    for n in [1usize, 2] {
        let mut p = truth.clone();
        p.poses.truncate(n);
        p.observations.retain(|o| (o.pose as usize) < n);
        let before = p.clone();
        assert!(!ba.solve(&cams, &mut p).solved);
        assert_eq!(p.poses, before.poses);
    }
    let mut empty = BaProblem {
        poses: truth.poses.clone(),
        ..BaProblem::default()
    };
    assert!(!ba.solve(&cams, &mut empty).solved);
    // Too few points.
    let mut few = truth.clone();
    few.observations.retain(|o| o.point < 2);
    assert!(!ba.solve(&cams, &mut few).solved);
    assert_eq!(few.poses, truth.poses);
    // Every point at (near) infinity: the poses must not run away.
    let mut far = truth.clone();
    for x in far.points.iter_mut() {
        *x *= 1e6;
    }
    for o in far.observations.iter_mut() {
        let x = far.points[o.point as usize];
        let pose = far.poses[o.pose as usize];
        let x_rig = pose.inverse_transform_point(&x.into()).coords;
        let c = &cams[o.camera as usize];
        match c.model.project(&(c.r_cam_rig * x_rig + c.t_cam_rig)) {
            Some(px) => o.pixel = px,
            None => o.inlier = false,
        }
    }
    let rep = ba.solve(&cams, &mut far);
    for (p, q) in far.poses.iter().zip(&truth.poses) {
        assert!(p.translation.vector.iter().all(|v| v.is_finite()));
        assert!(
            (p.translation.vector - q.translation.vector).norm() < 0.5,
            "{rep:?}"
        );
    }
    // NaN input.
    let mut nan = truth.clone();
    nan.points[3] = Vector3::new(f64::NAN, 0.0, 1.0);
    nan.observations[0].pixel.x = f64::NAN;
    let rep = ba.solve(&cams, &mut nan);
    assert!(rep.solved);
    assert!(nan
        .poses
        .iter()
        .all(|p| p.translation.vector.iter().all(|v| v.is_finite())));
    // Bad indices.
    let mut bad = truth.clone();
    bad.observations[0].pose = 99;
    bad.observations[1].camera = 9;
    let _ = ba.solve(&cams, &mut bad);
}

#[test]
fn motion_only_refinement_recovers_a_pose() {
    let cams = cams();
    let truth = synthetic_window(&cams, 3, 300, 0.0, 8);
    let p = 2usize;
    let obs: Vec<PoseObservation> = truth
        .observations
        .iter()
        .filter(|o| o.pose as usize == p)
        .map(|o| PoseObservation {
            camera: o.camera,
            point: truth.points[o.point as usize],
            pixel: o.pixel,
        })
        .collect();
    let gt = truth.poses[p].inverse();
    let start = Isometry3::from_parts(
        Translation3::new(0.05, -0.03, 0.04),
        UnitQuaternion::from_scaled_axis(Vector3::new(0.01, -0.01, 0.005)),
    ) * gt;
    let opts = BaOptions::default();
    let r = refine_pose(&cams, &start, &obs, &opts).unwrap();
    assert!(
        (r.t_rig_ref.translation.vector - gt.translation.vector).norm() < 1e-8,
        "{r:?}"
    );
    assert!(r.final_rms_px < 1e-6 && r.initial_rms_px > 1.0);
    // With outliers among the observations.
    let mut bad = obs.clone();
    for o in bad.iter_mut().step_by(10) {
        o.pixel += Vector2::new(30.0, 20.0);
    }
    let r = refine_pose(&cams, &start, &bad, &opts).unwrap();
    assert!(
        (r.t_rig_ref.translation.vector - gt.translation.vector).norm() < 1e-6,
        "{r:?}"
    );
    // Too few observations.
    assert!(refine_pose(&cams, &start, &obs[..5], &opts).is_none());
}
