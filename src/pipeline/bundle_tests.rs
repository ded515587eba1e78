//! Tests of the bundle-adjustment window's plausibility gate (every
//! condition accepted at its boundary and rejected just past it), of the
//! rejection count that restarts the window, and of how a result is folded
//! back (records, points, offset scale) and applied to or held from the
//! odometry's current keyframe.

use super::*;
use nalgebra::{Translation3, UnitQuaternion};

fn window() -> BaWindow {
    BaWindow::new(&BaConfig::default(), &Rig::builtin_uav())
}

fn at(x: f64) -> Isometry3<f64> {
    Isometry3::translation(x, 0.0, 0.0)
}

/// A solved job over keyframes 1, 2, 3 at x = 0, 1, 2 (window length 2):
/// the newest keyframe moved by `moved` and turned by `turn_deg` about z,
/// 100 observations, none rejected, RMS 0.5 px, offset scale 4.
fn job(epoch: u64, moved: Vector3<f64>, turn_deg: f64) -> BaJob {
    let submitted = vec![at(0.0), at(1.0), at(2.0)];
    let mut poses = submitted.clone();
    poses[2] = Isometry3::from_parts(
        Translation3::from(submitted[2].translation.vector + moved),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), turn_deg.to_radians()),
    );
    BaJob {
        epoch,
        seq: 1,
        kf_ids: vec![1, 2, 3],
        submitted,
        offset_scale: 4.0,
        problem: BaProblem {
            poses,
            ..BaProblem::default()
        },
        report: BaReport {
            initial_rms_px: 0.8,
            final_rms_px: 0.5,
            outliers: 0,
            observations: 100,
            solved: true,
            offset_scale: 1.0,
            offset_scale_sigma: 0.02,
            ..BaReport::default()
        },
        ..BaJob::default()
    }
}

fn plausible_job() -> BaJob {
    job(0, Vector3::new(0.01, 0.0, 0.0), 0.5)
}

#[test]
fn a_small_correction_with_a_good_fit_is_plausible() {
    let w = window();
    assert!(w.plausible(&plausible_job()));
}

#[test]
fn the_final_rms_may_reach_outlier_px_and_not_pass_it() {
    let w = window();
    let limit = w.config().outlier_px;
    for (rms, ok) in [
        (limit, true),
        (limit * (1.0 + 1e-9), false),
        (f64::NAN, false),
        (f64::INFINITY, false),
    ] {
        let mut j = plausible_job();
        j.report.final_rms_px = rms;
        assert_eq!(w.plausible(&j), ok, "final rms {rms} px");
    }
}

#[test]
fn at_most_a_fifth_of_the_observations_may_be_rejected() {
    let w = window();
    // 20 of 100 is the limit; 21 of 100 is past it.
    for (kept, rejected, ok) in [(80, 20, true), (79, 21, false), (100, 0, true)] {
        let mut j = plausible_job();
        j.report.observations = kept;
        j.report.outliers = rejected;
        assert_eq!(w.plausible(&j), ok, "{rejected} of {}", kept + rejected);
    }
}

#[test]
fn the_newest_keyframe_may_move_two_percent_of_the_window_length() {
    let w = window();
    // Window length 2 (the submitted poses), so the limit is 0.04.
    let limit = MAX_CORRECTION_FRACTION * 2.0;
    for (d, ok) in [(0.999 * limit, true), (1.001 * limit, false)] {
        for dir in [Vector3::x(), Vector3::y(), -Vector3::z()] {
            let j = job(0, dir * d, 0.0);
            assert_eq!(w.plausible(&j), ok, "moved {d} along {dir:?}");
        }
    }
}

#[test]
fn the_window_length_is_the_submitted_path() {
    // The same 0.03 move is within 2 % of a 2-unit window and past 2 % of
    // a 1-unit one (keyframes at 0, 0.5, 1).
    let w = window();
    let moved = Vector3::new(0.03, 0.0, 0.0);
    assert!(w.plausible(&job(0, moved, 0.0)));
    let mut short = job(0, moved, 0.0);
    for (i, x) in [0.0, 0.5, 1.0].into_iter().enumerate() {
        short.submitted[i] = at(x);
        short.problem.poses[i] = at(x);
    }
    short.problem.poses[2] = at(1.0 + moved.x);
    assert!(!w.plausible(&short));
}

#[test]
fn the_newest_keyframe_may_turn_three_degrees() {
    let w = window();
    for (deg, ok) in [
        (0.999 * MAX_CORRECTION_DEG, true),
        (1.001 * MAX_CORRECTION_DEG, false),
        (-0.999 * MAX_CORRECTION_DEG, true),
        (-1.001 * MAX_CORRECTION_DEG, false),
    ] {
        assert_eq!(w.plausible(&job(0, Vector3::zeros(), deg)), ok, "{deg} deg");
    }
}

#[test]
fn the_offset_scale_must_stay_in_its_range() {
    let w = window();
    let (lo, hi) = OFFSET_SCALE_RANGE;
    for (scale, ok) in [
        (lo, true),
        (lo * (1.0 - 1e-9), false),
        (hi, true),
        (hi * (1.0 + 1e-9), false),
        (f64::NAN, false),
        (0.0, false),
    ] {
        let mut j = plausible_job();
        j.offset_scale = scale;
        assert_eq!(w.plausible(&j), ok, "offset scale {scale}");
    }
}

#[test]
fn every_solved_pose_must_be_finite() {
    let w = window();
    for i in 0..3 {
        let mut j = plausible_job();
        j.problem.poses[i].translation.vector.y = f64::NAN;
        assert!(!w.plausible(&j), "translation of pose {i}");
        let mut j = plausible_job();
        j.problem.poses[i].rotation =
            UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(f64::INFINITY, 0.0, 0.0, 0.0));
        assert!(!w.plausible(&j), "rotation of pose {i}");
    }
}

#[test]
fn an_empty_job_is_not_plausible() {
    let w = window();
    let j = BaJob {
        report: plausible_job().report,
        offset_scale: 1.0,
        ..BaJob::default()
    };
    assert!(!w.plausible(&j));
}

/// A window holding keyframes 1..=n at x = 0, 1, ..., without features.
fn window_with(n: usize) -> BaWindow {
    let mut w = window();
    for i in 0..n {
        let id = w.add_keyframe(&at(i as f64), std::iter::empty());
        assert_eq!(id, i as u64 + 1);
    }
    w
}

/// Offers `j` to `w` as if it had been solved in place.
fn land(w: &mut BaWindow, j: BaJob) -> Option<BaJob> {
    w.ready = Some(j);
    w.poll()
}

fn implausible_job(epoch: u64) -> BaJob {
    job(epoch, Vector3::new(0.5, 0.0, 0.0), 0.0)
}

#[test]
fn two_rejections_in_a_row_restart_the_window() {
    let mut w = window_with(4);
    let epoch = w.epoch;
    assert!(land(&mut w, implausible_job(epoch)).is_none());
    assert_eq!(w.stats().rejected, 1);
    assert_eq!(w.len(), 4, "one rejection keeps the window");
    assert_eq!(w.stats().restarts, 0);
    assert!(land(&mut w, implausible_job(epoch)).is_none());
    assert_eq!(w.stats().rejected, 2);
    assert!(w.is_empty(), "the second in a row empties it");
    assert_eq!(w.stats().restarts, 1);
    assert_ne!(w.epoch, epoch, "results in flight are of the old window");
    assert!(land(&mut w, plausible_job()).is_none(), "old epoch ignored");
    assert_eq!(w.stats().rejected, 2, "an ignored result is no rejection");
}

#[test]
fn a_plausible_result_ends_the_run_of_rejections() {
    let mut w = window_with(4);
    let epoch = w.epoch;
    assert!(land(&mut w, implausible_job(epoch)).is_none());
    assert!(land(&mut w, job(epoch, Vector3::zeros(), 0.0)).is_some());
    assert!(land(&mut w, implausible_job(epoch)).is_none());
    assert_eq!(w.stats().rejected, 2);
    assert_eq!(w.stats().restarts, 0);
    assert_eq!(w.len(), 4);
}

#[test]
fn unsolved_or_stale_results_are_ignored_not_rejected() {
    let mut w = window_with(4);
    let mut unsolved = plausible_job();
    unsolved.report.solved = false;
    assert!(land(&mut w, unsolved).is_none());
    let stale = job(w.epoch + 1, Vector3::zeros(), 0.0);
    assert!(land(&mut w, stale).is_none());
    assert_eq!(w.stats().rejected, 0);
    assert_eq!(w.len(), 4);
    assert!(land(&mut w, plausible_job()).is_some());
}

#[test]
fn a_result_moves_later_keyframes_by_the_correction_once() {
    // Keyframes 1-4 in the window; the job solved 1-3, keyframe 4 came
    // later. Its correction C = T_new T_old^-1 of keyframe 3.
    let mut w = window_with(4);
    let mut j = job(w.epoch, Vector3::new(0.01, -0.02, 0.0), 1.0);
    j.problem.poses[1] = at(1.005);
    let solved = j.problem.poses.clone();
    let c_expected = solved[2] * at(2.0).inverse();
    let j = land(&mut w, j).expect("plausible");
    let c = w.apply(j).expect("a correction");
    assert_eq!(c.newest_id, 3);
    assert_eq!(c.newest_pose, solved[2]);
    assert!((c.c_world.translation.vector - c_expected.translation.vector).norm() < 1e-12);
    assert!(c.c_world.rotation.angle_to(&c_expected.rotation) < 1e-12);
    let poses: Vec<_> = w.records.iter().map(|r| r.t_world_rig).collect();
    assert_eq!(&poses[..3], &solved[..], "solved keyframes take the solve");
    let later = c_expected * at(3.0);
    assert!((poses[3].translation.vector - later.translation.vector).norm() < 1e-12);
    assert!(poses[3].rotation.angle_to(&later.rotation) < 1e-12);
    let st = w.stats();
    assert_eq!(st.applied, 1);
    assert!((st.last_correction_m - c.c_world.translation.vector.norm()).abs() < 1e-15);
    assert!((st.last.final_rms_px - 0.5).abs() < 1e-15);
}

#[test]
fn a_result_sets_the_offset_scale_of_the_cameras() {
    let mut w = window_with(4);
    let metric: Vec<_> = w.cameras().iter().map(|c| c.t_cam_rig).collect();
    let j = land(&mut w, plausible_job()).expect("plausible");
    w.apply(j).expect("a correction");
    assert_eq!(w.offset_scale(), 4.0);
    for (c, m) in w.cameras().iter().zip(&metric) {
        assert!((c.t_cam_rig - m * 4.0).norm() < 1e-12);
    }
    let st = w.stats();
    assert_eq!(st.offset_scale, 4.0);
    // Relative sigma: the report's sigma over its own factor.
    assert!((st.offset_scale_sigma - 0.02).abs() < 1e-15);
    // The rotation spread is the submitted poses' (all level here), not
    // the solved ones' (the newest turned 0.5 degrees).
    assert!(
        st.rotation_spread_deg.abs() < 1e-12,
        "{}",
        st.rotation_spread_deg
    );
    w.forget_offset_scale();
    assert_eq!(w.offset_scale(), 1.0);
    for (c, m) in w.cameras().iter().zip(&metric) {
        assert!((c.t_cam_rig - m).norm() < 1e-15);
    }
}

#[test]
fn adjusted_points_take_the_solve_and_later_points_move_with_the_correction() {
    let mut w = window();
    let front = Vector3::z();
    let p_old = Vector3::new(0.0, 0.0, 5.0);
    for i in 0..3 {
        w.add_keyframe(
            &at(i as f64),
            [(0usize, 7u64, &front, Some(&p_old))].into_iter(),
        );
    }
    // Keyframe 4 writes point 8 (after the job) and sees point 7.
    let p_8 = Vector3::new(0.0, 0.0, 6.0);
    w.add_keyframe(
        &at(3.0),
        [
            (0usize, 7u64, &front, None),
            (0usize, 8u64, &front, Some(&p_8)),
        ]
        .into_iter(),
    );
    let mut j = job(w.epoch, Vector3::new(0.01, 0.0, 0.0), 0.0);
    j.seq = 5;
    j.keys = vec![point_key(0, 7)];
    let adjusted = Vector3::new(2.1, 0.1, 5.2);
    j.problem.points = vec![adjusted];
    j.adjusted = vec![true];
    let j = land(&mut w, j).expect("plausible");
    let c = w.apply(j).expect("a correction");
    assert_eq!(c.seq, 5);
    assert_eq!(w.adjusted_point(0, 7, 5), Some(adjusted));
    assert_eq!(w.adjusted_point(0, 7, 4), None, "another job's");
    assert_eq!(w.adjusted_point(1, 7, 5), None, "another camera's");
    // Point 8 was not adjusted: moved with C, not reported as adjusted.
    assert_eq!(w.adjusted_point(0, 8, 5), None);
    let x_8 = w.points[&point_key(0, 8)].x_world;
    let expected = c.c_world * Point3::from((at(3.0) * Point3::from(p_8)).coords);
    assert!((x_8 - expected.coords).norm() < 1e-12, "{x_8:?}");
}

#[test]
fn a_point_the_solve_did_not_move_keeps_its_value() {
    let mut w = window();
    let front = Vector3::z();
    let p = Vector3::new(0.0, 0.0, 5.0);
    for i in 0..3 {
        w.add_keyframe(
            &at(i as f64),
            [(0usize, 7u64, &front, Some(&p))].into_iter(),
        );
    }
    let before = w.points[&point_key(0, 7)].x_world;
    let mut j = job(w.epoch, Vector3::zeros(), 0.0);
    j.keys = vec![point_key(0, 7)];
    j.problem.points = vec![Vector3::new(9.0, 9.0, 9.0)];
    j.adjusted = vec![false];
    let j = land(&mut w, j).expect("plausible");
    w.apply(j).expect("a correction");
    assert_eq!(w.points[&point_key(0, 7)].x_world, before);
    assert_eq!(w.adjusted_point(0, 7, 1), None);
}

#[test]
fn an_empty_result_gives_no_correction() {
    let mut w = window_with(3);
    assert!(w.apply(BaJob::default()).is_none());
    assert_eq!(w.stats().applied, 0);
}

#[test]
fn the_current_keyframe_is_corrected_or_held() {
    let old = at(2.0);
    let newest = Isometry3::from_parts(
        Translation3::new(2.01, 0.0, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.01),
    );
    let c = BaCorrection {
        c_world: newest * old.inverse(),
        newest_id: 3,
        newest_pose: newest,
        seq: 1,
    };
    let kf = at(2.5);
    // Not in a window, or older than the solved keyframe: held.
    assert_eq!(c.keyframe_pose(0, &kf), None);
    assert_eq!(c.keyframe_pose(2, &kf), None);
    // The newest solved keyframe itself: its solved pose.
    assert_eq!(c.keyframe_pose(3, &kf), Some(newest));
    // A later keyframe: moved by C.
    let moved = c.keyframe_pose(4, &kf).expect("applied");
    assert_eq!(moved, c.c_world * kf);
    assert_ne!(moved, kf);
}

#[test]
fn point_keys_keep_the_camera_apart() {
    assert_ne!(point_key(0, 7), point_key(1, 7));
    assert_eq!(point_key(2, 7) >> 56, 2);
    assert_eq!(point_key(2, 7) & ((1 << 56) - 1), 7);
    // Ids wrap below the camera byte instead of changing the camera.
    assert_eq!(point_key(1, (1 << 56) | 3) >> 56, 1);
}
