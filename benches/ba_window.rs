//! Criterion bench of one sliding-window bundle-adjustment solve
//! (`geometry::ba`) at the onboard window size: 10 keyframes of the built-in
//! three-camera rig, 600 points around them (each seen by every keyframe
//! camera that images it), 0.5 px pixel noise, poses perturbed by up to 3 cm
//! and points by up to 5 cm, 10 LM iterations, Huber loss, outlier rejection
//! and the short re-solve included, with the pipeline's default options
//! (`[estimator.ba]`, so the offset scale is estimated too). Single-threaded.
//!
//! Before the criterion group the bench prints the window's size and the
//! solve's report (reprojection RMS before and after).

use criterion::{criterion_group, criterion_main, Criterion};
use spherevo::config::Rig;
use spherevo::geometry::ba::{perturb_window, synthetic_window, BaCamera, BundleAdjuster};
use spherevo::pipeline::bundle::BaConfig;

const KEYFRAMES: usize = 10;
const POINTS: usize = 600;

fn bench(c: &mut Criterion) {
    let cams = BaCamera::from_rig(&Rig::builtin_uav());
    let mut start = synthetic_window(&cams, KEYFRAMES, POINTS, 0.5, 11);
    perturb_window(&mut start, 2, 0.03, 0.05, 12);
    let mut ba = BundleAdjuster::new(BaConfig::default().options());
    let mut p = start.clone();
    let rep = ba.solve(&cams, &mut p);
    println!(
        "ba_window: {} keyframes, {} points, {} observations, {} cameras; \
         rms {:.2} -> {:.2} px, {} LM steps, {} outliers, offset scale {:.4}",
        start.poses.len(),
        start.points.len(),
        start.observations.len(),
        cams.len(),
        rep.initial_rms_px,
        rep.final_rms_px,
        rep.iterations,
        rep.outliers,
        rep.offset_scale
    );
    c.bench_function("ba_window_10kf_600pts", |b| {
        b.iter_batched_ref(
            || start.clone(),
            |p| ba.solve(&cams, p),
            criterion::BatchSize::SmallInput,
        )
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
