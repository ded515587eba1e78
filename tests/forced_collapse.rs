//! A collapse, forced: the walls lose their texture for 3 s in the middle of
//! a 20-s built-in flight (every pixel a flat grey with a little sensor
//! noise). The odometry must say so while it cannot see (LOST), and after it
//! re-initialises it must not publish a position as metric before the scale
//! is re-observed: every pose it publishes unflagged has the right scale.

use spherevo::config::{Config, RigConfig};
use spherevo::pipeline::{run_offline, FrameSource, PoseEstimate, PoseSink, PoseStatus, VecSink};
use spherevo::sim::sources::{MemorySource, RenderedSource};

const FRAMES: u64 = 600;
/// Frame sets 270..360 (9 s to 12 s at 30 fps) see textureless walls.
const BLANK: std::ops::Range<u64> = 270..360;

fn flagged(p: &PoseEstimate) -> bool {
    let flags = PoseStatus::LOST.bits() | PoseStatus::DEGRADED.bits();
    p.status.bits() & (flags | PoseStatus::SCALE_UNOBSERVED.bits()) != 0
}

#[test]
fn textureless_walls_for_3_s_are_flagged_and_no_unflagged_pose_has_a_wrong_scale() {
    let mut rendered = RenderedSource::builtin_flight(1, FRAMES);
    let mut frames = Vec::new();
    while let Some(f) = rendered.next_frame_set() {
        frames.push(f.unwrap());
    }
    let rig = rendered.renderer().rig().clone();
    for f in frames.iter_mut().filter(|f| BLANK.contains(&f.sequence)) {
        let seq = f.sequence as usize;
        for img in &mut f.images {
            for y in 0..img.height() {
                for (x, p) in img.row_mut(y).iter_mut().enumerate() {
                    *p = 126 + ((x * 7919 + y * 104_729 + seq * 31) % 5) as u8;
                }
            }
        }
    }
    let truth: Vec<_> = frames.iter().map(|f| f.ground_truth.unwrap()).collect();
    let cfg = Config::with_rig(RigConfig::builtin_uav());
    let mut sink = VecSink::default();
    let sinks: &mut [&mut (dyn PoseSink + Send)] = &mut [&mut sink];
    let report = run_offline(&cfg, &rig, MemorySource::new(frames), sinks).unwrap();
    let poses = &sink.poses;
    assert_eq!(poses.len() as u64, FRAMES);
    assert!(report.resets >= 1, "resets {}", report.resets);
    for p in poses {
        assert!(p
            .t_world_rig
            .translation
            .vector
            .iter()
            .all(|v| v.is_finite()));
        assert!(p.covariance.iter().all(|v| v.is_finite()));
    }

    // Metric before the walls went blank.
    let before = &poses[BLANK.start as usize - 1];
    assert!(
        !flagged(before),
        "status before the blank {:?}",
        before.status
    );
    // Blind: every pose flagged, lost, the position variance growing.
    let blind = &poses[BLANK.start as usize..BLANK.end as usize];
    assert!(blind.iter().all(|p| p.status.contains(PoseStatus::LOST)));
    let var_x = |p: &PoseEstimate| p.covariance[0];
    assert!(var_x(&blind[blind.len() - 1]) > 2.0 * var_x(before));

    // After the re-initialisation: tracked again, the scale unknown until
    // re-observed, and every unflagged stretch at the true scale (5 %).
    let after = &poses[BLANK.end as usize..];
    assert!(after.iter().any(|p| p.inliers > 0));
    assert!(
        after[..10].iter().all(flagged),
        "unflagged right after the gap"
    );
    let first_unflagged = after
        .iter()
        .position(|p| !flagged(p))
        .expect("the scale is re-observed before the flight ends");
    let (mut est, mut tru, mut checked) = (0.0, 0.0, 0);
    for w in after[first_unflagged..].windows(2) {
        if flagged(&w[0]) || flagged(&w[1]) {
            continue;
        }
        let (a, b) = (w[0].sequence as usize, w[1].sequence as usize);
        est += (w[1].t_world_rig.translation.vector - w[0].t_world_rig.translation.vector).norm();
        tru += (truth[b].translation.vector - truth[a].translation.vector).norm();
        checked += 1;
    }
    assert!(
        checked >= 60,
        "only {checked} unflagged steps after the gap"
    );
    let ratio = est / tru;
    assert!(
        (ratio - 1.0).abs() < 0.05,
        "unflagged path after the gap: {est:.3} m estimated, {tru:.3} m true ({checked} steps)"
    );
}
