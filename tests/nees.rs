//! The published covariance against the true error on a generated flight:
//! the position NEES of `replay --json` (`pipeline::eval` module doc). The
//! error is the published position minus the ground truth, both in the world
//! frame of the first frame set, without any alignment; a consistent
//! covariance gives a mean `e^T P^-1 e / 3` near 1 and keeps about 95 % of
//! the frame sets inside the chi-square bound. An overconfident covariance
//! (the autopilot's EKF would trust a wrong position) fails the upper bound,
//! a useless one (so large the EKF ignores it) the lower.

use spherevo::config::{Config, RigConfig};
use spherevo::pipeline::{run_offline, FrameSource, PoseSink, VecSink};
use spherevo::sim::sources::{MemorySource, RenderedSource};

#[test]
fn published_position_covariance_is_consistent_with_the_true_error() {
    let mut rendered = RenderedSource::builtin_flight(0, 300);
    let mut frames = Vec::new();
    while let Some(f) = rendered.next_frame_set() {
        frames.push(f.unwrap());
    }
    let rig = rendered.renderer().rig().clone();
    let cfg = Config::with_rig(RigConfig::builtin_uav());
    let mut sink = VecSink::default();
    let sinks: &mut [&mut (dyn PoseSink + Send)] = &mut [&mut sink];
    let report = run_offline(&cfg, &rig, MemorySource::new(frames), sinks).unwrap();
    assert!(report.metric_known, "the scale never became known");
    let nees = report.nees_position.expect("no NEES: no usable covariance");
    // Every metric frame set but the anchor has a covariance.
    assert!(nees.frames >= 200, "{nees:?}");
    assert!(
        nees.mean > 0.25 && nees.mean < 4.0,
        "position NEES / 3 = {:.2} (1 is consistent): {nees:?}",
        nees.mean
    );
    assert!(nees.within_95 >= 0.85, "{nees:?}");
    // The JSON carries it, and the per-segment check found no unflagged error.
    let j = report.to_json();
    assert_eq!(j["nees_position"]["frames"], nees.frames);
    let seg = report.scale_segments.expect("no usable segment");
    assert!(seg.count >= 1);
    assert_eq!(seg.unflagged_outside_5_percent, 0, "{seg:?}");
}
