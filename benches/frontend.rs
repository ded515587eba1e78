//! Front-end timings on 640x480 synthetic textured images (single thread):
//! Shi-Tomasi corners (300), pyramid build, and KLT of 300 features (21x21, 3 levels) including
//! the new image's pyramid, for small (2 px) and large (15 px + 3 deg) motion, forward only and
//! with the forward-backward check. Prints the median endpoint error of each KLT case once, and
//! checks (with a counting allocator) that a `Tracker` allocates nothing per frame in steady
//! state, replenishment included.

use criterion::{criterion_group, criterion_main, Criterion};
use spherevo::track::synth::{BlobTexture, RigidMotion};
use spherevo::track::{
    CornerDetector, CornerOptions, GrayImage, Klt, KltOptions, KltResult, TrackStatus,
};
use spherevo::track::{Tracker, TrackerOptions};
use std::alloc::{GlobalAlloc, Layout, System};
use std::hint::black_box;
use std::sync::atomic::{AtomicUsize, Ordering};

/// System allocator that counts allocations.
struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        System.alloc(layout)
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

const W: usize = 640;
const H: usize = 480;

struct Scene {
    name: &'static str,
    motion: RigidMotion,
    prev: GrayImage,
    curr: GrayImage,
}

fn scenes() -> Vec<Scene> {
    let tex = BlobTexture::new(2024, W, H, 80.0);
    let small = RigidMotion::translation(1.43, -1.37);
    let large = RigidMotion {
        angle_rad: 3f64.to_radians(),
        center: [W as f64 / 2.0, H as f64 / 2.0],
        translation: [15.0, 0.0],
    };
    [("small_2px", small), ("large_15px_3deg", large)]
        .into_iter()
        .map(|(name, motion)| {
            let (prev, curr) = tex.render_pair(W, H, &motion);
            Scene {
                name,
                motion,
                prev,
                curr,
            }
        })
        .collect()
}

fn corners(img: &GrayImage) -> Vec<[f32; 2]> {
    let mut det = CornerDetector::new(W, H, CornerOptions::default()).expect("detector");
    det.detect(img.view(), &[], 300)
        .expect("detect")
        .iter()
        .map(|c| c.pos)
        .collect()
}

fn median_epe(pts: &[[f32; 2]], out: &[KltResult], motion: &RigidMotion) -> (f64, usize) {
    let mut errs: Vec<f64> = pts
        .iter()
        .zip(out)
        .filter(|(_, r)| r.status == TrackStatus::Tracked)
        .map(|(p, r)| {
            let q = motion.apply([f64::from(p[0]), f64::from(p[1])]);
            (f64::from(r.pos[0]) - q[0]).hypot(f64::from(r.pos[1]) - q[1])
        })
        .collect();
    errs.sort_by(f64::total_cmp);
    (
        errs.get(errs.len() / 2).copied().unwrap_or(f64::NAN),
        errs.len(),
    )
}

/// Runs a tracker over a sequence and returns the allocations made after its first frames.
fn steady_state_allocations() -> usize {
    let tex = BlobTexture::new(7, W, H, 120.0);
    let frames: Vec<GrayImage> = (0..8)
        .map(|k| {
            let m = RigidMotion::translation(3.0 * k as f64, 1.0 * k as f64);
            tex.render(W, H, |q| m.inverse(q))
        })
        .collect();
    // Replenish whenever a feature is lost, so the corner detector runs every frame too.
    let opts = TrackerOptions {
        min_features: 300,
        ..TrackerOptions::default()
    };
    let mut tracker = Tracker::new(W, H, opts).expect("tracker");
    for f in &frames[..2] {
        tracker.process(f.view()).expect("process");
    }
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    for f in &frames[2..] {
        black_box(tracker.process(f.view()).expect("process").len());
    }
    ALLOCATIONS.load(Ordering::Relaxed) - before
}

fn bench_frontend(c: &mut Criterion) {
    let allocations = steady_state_allocations();
    eprintln!("tracker: {allocations} heap allocations over 6 steady-state frames");
    assert_eq!(allocations, 0, "the tracker allocates per frame");
    let scenes = scenes();
    let mut group = c.benchmark_group("frontend");
    group.sample_size(60);

    let img = &scenes[0].prev;
    let mut det = CornerDetector::new(W, H, CornerOptions::default()).expect("detector");
    group.bench_function("corners_300_640x480", |b| {
        b.iter(|| black_box(det.detect(black_box(img.view()), &[], 300).map(|c| c.len())))
    });

    let opts = KltOptions::default();
    let mut pyr = opts.pyramid(W, H).expect("pyramid");
    group.bench_function("pyramid_640x480_3_levels", |b| {
        b.iter(|| pyr.build(black_box(img.view())))
    });

    for scene in &scenes {
        let pts = corners(&scene.prev);
        for fb in [false, true] {
            let opts = KltOptions {
                fb_threshold_px: fb.then_some(0.5),
                ..KltOptions::default()
            };
            let mut prev = opts.pyramid(W, H).expect("pyramid");
            let mut curr = opts.pyramid(W, H).expect("pyramid");
            prev.build(scene.prev.view()).expect("build");
            let mut klt = Klt::new(opts).expect("klt");
            let mut out = vec![KltResult::default(); pts.len()];
            curr.build(scene.curr.view()).expect("build");
            klt.track(&prev, &curr, &pts, None, &mut out)
                .expect("track");
            let (epe, n) = median_epe(&pts, &out, &scene.motion);
            let label = format!(
                "klt_{}_21x21_3lv_incl_pyramid_{}{}",
                pts.len(),
                scene.name,
                if fb { "_fb" } else { "" }
            );
            eprintln!("{label}: tracked {n}/{}, median EPE {epe:.4} px", pts.len());
            group.bench_function(label.as_str(), |b| {
                b.iter(|| {
                    curr.build(black_box(scene.curr.view())).expect("build");
                    klt.track(&prev, &curr, &pts, None, &mut out)
                        .expect("track");
                    black_box(out[0].pos)
                })
            });
        }
    }
    // A whole tracker frame (pyramid, KLT, anchored refinement or not), steady state: the
    // frames alternate between two views 2 px apart, so every feature stays alive.
    let scene = &scenes[0];
    for anchored in [true, false] {
        let mut opts = TrackerOptions::default();
        opts.anchor.enabled = anchored;
        let mut tracker = Tracker::new(W, H, opts).expect("tracker");
        tracker.process(scene.prev.view()).expect("process");
        let mut flip = false;
        let label = format!(
            "tracker_frame_300_{}",
            if anchored {
                "anchored"
            } else {
                "frame_to_frame"
            }
        );
        group.bench_function(label.as_str(), |b| {
            b.iter(|| {
                flip = !flip;
                let img = if flip { &scene.curr } else { &scene.prev };
                black_box(tracker.process(img.view()).expect("process").len())
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_frontend);
criterion_main!(benches);
