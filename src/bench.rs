//! `spherevo bench`: stage timings as medians over many runs.
//!
//! `estimator`: the configured motion estimator on the point simulator at
//! the fixed load of `docs/contracts.md` — three cameras x 300 correspondences, 20 %
//! outliers, 1 px noise, the paper's hallway and rig — single-threaded.
//! The hallway is sampled more densely than the paper's 300 points per wall
//! so that every camera sees 300 points; the geometry is the paper's.
//!
//! `frontend`: the image front end on the built-in flight's images (the
//! renderer of `RenderedSource::builtin_flight`): [`PAIRS`] pairs of
//! consecutive frame sets spread over the flight, three cameras each, so
//! 3 x [`PAIRS`] image pairs of 640x480. Per image pair, single-threaded:
//! - `corners_ms`: Shi-Tomasi with non-maximum suppression on the first
//!   image ([`CornerDetector::detect`], 300 corners, quality 0.01, minimum
//!   distance 10 px);
//! - `klt_ms_per_image`: building the second image's pyramid plus the
//!   forward KLT of those corners into it (21x21, 3 levels, at most 30
//!   iterations, epsilon 0.01 px), as one call of OpenCV's
//!   `calcOpticalFlowPyrLK` builds its pyramids and tracks; the previous
//!   image's pyramid is built outside the timing (a tracker keeps it from
//!   the frame before). `klt_fb_ms_per_image` adds the forward-backward
//!   check the tracker runs by default;
//! - `epe_px_median`: the median endpoint error of the tracked features
//!   against the renderer's ground-truth correspondences
//!   ([`Renderer::correspondence`]), over all image pairs.
//!
//! Times are medians over every image pair and repetition.
//!
//! `frame_set_ms`: the whole offline pipeline (`run_offline`, its tracking
//! workers and estimator) on the pre-rendered built-in flight: the wall
//! time of a run divided by its frame sets, median over runs (the renderer
//! is not timed). This one is not single-threaded: it is the pipeline as it
//! runs, one tracking worker per camera.

use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

use nalgebra::{Isometry3, Vector2};

use crate::config::{Config, RefineKind, Rig};
use crate::experiment::report::Stats;
use crate::pipeline::rig_motion::RigMotionEstimator;
use crate::pipeline::runner::run_offline;
use crate::sim::flight::Flight;
use crate::sim::hallway::{observe, relative_motion, Hallway, ObserveOptions};
use crate::sim::motion::{random_motion, MotionSpec};
use crate::sim::render::{builtin_renderer, Renderer, BUILTIN_FPS, BUILTIN_FRAMES};
use crate::sim::sources::{MemorySource, RenderedSource};
use crate::track::{
    CornerDetector, CornerOptions, GrayImage, Klt, KltOptions, KltResult, TrackStatus,
};

/// Correspondences per camera of the estimator load.
pub const PER_CAMERA: usize = 300;

/// Result of the estimator bench.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimatorBench {
    pub correspondences: usize,
    pub outlier_ratio: f64,
    pub noise_px: f64,
    /// The configured refinement.
    pub refine: RefineKind,
    pub ms: Stats,
    pub rot_err_deg: Stats,
    pub tdir_err_deg: Stats,
    pub failures: usize,
    /// The other refinement on the same problems, for comparison.
    pub alternative: Option<(RefineKind, Stats, Stats)>,
}

impl EstimatorBench {
    pub fn to_json(&self) -> Value {
        let mut v = json!({
            "correspondences": self.correspondences,
            "outlier_ratio": self.outlier_ratio,
            "noise_px": self.noise_px,
            "ms_median": self.ms.median,
            "rot_err_deg_median": self.rot_err_deg.median,
            "tdir_err_deg_median": self.tdir_err_deg.median,
            "refine": refine_name(self.refine),
        });
        if let Some((kind, ms, rot)) = &self.alternative {
            v[format!("{}_ms_median", refine_name(*kind))] = json!(ms.median);
            v[format!("{}_rot_err_deg_median", refine_name(*kind))] = json!(rot.median);
        }
        v
    }

    pub fn to_table(&self) -> String {
        let alt = match &self.alternative {
            Some((kind, ms, rot)) => format!(
                "\n  with refine = \"{}\": time median {:.3} ms, rotation median {:.4} deg",
                refine_name(*kind),
                ms.median,
                rot.median
            ),
            None => String::new(),
        };
        format!(
            "estimator: {} correspondences, {:.0}% outliers, {} px noise, {} problems ({} failed)\n  \
             time       median {:.3} ms  (mean {:.3})\n  \
             rotation   median {:.4} deg (mean {:.4})\n  \
             t direction median {:.4} deg (mean {:.4}){}",
            self.correspondences,
            self.outlier_ratio * 100.0,
            self.noise_px,
            self.ms.count + self.failures,
            self.failures,
            self.ms.median,
            self.ms.mean,
            self.rot_err_deg.median,
            self.rot_err_deg.mean,
            self.tdir_err_deg.median,
            self.tdir_err_deg.mean,
            alt,
        )
    }
}

/// Times the configured estimator on `problems` random problems.
pub fn estimator(cfg: &Config, problems: usize, seed: u64) -> Result<EstimatorBench, String> {
    let rig = Rig::from_cameras(&cfg.cameras);
    let hallway = Hallway {
        points_per_wall: 900,
        ..Hallway::default()
    };
    let opts = ObserveOptions {
        noise_px: 1.0,
        outlier_ratio: 0.2,
        ..ObserveOptions::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut est = RigMotionEstimator::new(&cfg.estimator, &rig);
    let alt_kind = match cfg.estimator.refine {
        RefineKind::Sphere => RefineKind::Generalized,
        RefineKind::Generalized => RefineKind::Sphere,
    };
    let mut alt_cfg = cfg.estimator.clone();
    alt_cfg.refine = alt_kind;
    let mut alt = RigMotionEstimator::new(&alt_cfg, &rig);
    let (mut alt_ms, mut alt_rot) = (Vec::new(), Vec::new());
    let (mut ms, mut rot, mut tdir) = (Vec::new(), Vec::new(), Vec::new());
    let mut failures = 0;
    let mut n_corr = 0;
    while ms.len() + failures < problems {
        let points = hallway.points(&mut rng);
        let (p1, p2) = random_motion(&MotionSpec::default(), &mut rng);
        let mut obs = observe(&rig, &rig, &points, &p1, &p2, &opts, &mut rng);
        obs.truncate_per_camera(PER_CAMERA);
        if (0..rig.cameras.len()).any(|k| obs.of_camera(k as u8).count() < PER_CAMERA) {
            continue; // a camera saw too little of the hallway: not the fixed load
        }
        n_corr = obs.len();
        let truth = relative_motion(&p1, &p2);
        let t0 = Instant::now();
        let r = est.estimate(&obs.b_1, &obs.b_2, &obs.cam);
        let dt = t0.elapsed().as_secs_f64() * 1e3;
        match r {
            Ok(m) => {
                ms.push(dt);
                rot.push(m.pose.rotation_error_deg(&truth));
                tdir.push(m.pose.translation_dir_error_deg(&truth));
            }
            Err(_) => failures += 1,
        }
        let t0 = Instant::now();
        let r = alt.estimate(&obs.b_1, &obs.b_2, &obs.cam);
        let dt = t0.elapsed().as_secs_f64() * 1e3;
        if let Ok(m) = r {
            alt_ms.push(dt);
            alt_rot.push(m.pose.rotation_error_deg(&truth));
        }
    }
    Ok(EstimatorBench {
        correspondences: n_corr,
        outlier_ratio: opts.outlier_ratio,
        noise_px: opts.noise_px,
        ms: Stats::of(&ms),
        rot_err_deg: Stats::of(&rot),
        tdir_err_deg: Stats::of(&tdir),
        failures,
        refine: cfg.estimator.refine,
        alternative: Some((alt_kind, Stats::of(&alt_ms), Stats::of(&alt_rot))),
    })
}

fn refine_name(kind: RefineKind) -> &'static str {
    match kind {
        RefineKind::Sphere => "sphere",
        RefineKind::Generalized => "generalized",
    }
}

/// Frame-set pairs of the front-end bench.
pub const PAIRS: usize = 20;
/// Repetitions of every timing.
pub const REPS: usize = 5;

/// Two consecutive images of one camera of the built-in flight, with their
/// ground-truth poses.
#[derive(Debug, Clone)]
pub struct FlightPair {
    pub camera: usize,
    pub frame_a: u64,
    pub frame_b: u64,
    pub image_a: GrayImage,
    pub image_b: GrayImage,
    pub t_world_rig_a: Isometry3<f64>,
    pub t_world_rig_b: Isometry3<f64>,
}

/// First frames of the `pairs` frame-set pairs `(n, n + 1)`, evenly spread
/// over the built-in flight.
pub fn pair_frames(pairs: usize) -> Vec<u64> {
    let last = BUILTIN_FRAMES as u64 - 2;
    let n = pairs.max(1) as u64;
    (0..n)
        .map(|i| if n == 1 { 0 } else { i * last / (n - 1) })
        .collect()
}

/// The built-in flight's renderer for `seed` and its image pairs at
/// [`pair_frames`] (every camera), rendered as `RenderedSource` renders them.
pub fn flight_pairs(seed: u64, pairs: usize) -> (Renderer, Vec<FlightPair>) {
    let renderer = builtin_renderer(seed);
    let flight = Flight::builtin(seed);
    let mut buf_a = renderer.new_buffers();
    let mut buf_b = renderer.new_buffers();
    let mut out = Vec::new();
    for n in pair_frames(pairs) {
        let (_, pose_a) = renderer.render_frame_set(&flight, n, BUILTIN_FPS, &mut buf_a);
        let (_, pose_b) = renderer.render_frame_set(&flight, n + 1, BUILTIN_FPS, &mut buf_b);
        for (k, (a, b)) in buf_a.iter().zip(&buf_b).enumerate() {
            let Some((w, h)) = renderer.image_size(k) else {
                continue;
            };
            let (Ok(image_a), Ok(image_b)) = (
                GrayImage::from_vec(w, h, w, a.clone()),
                GrayImage::from_vec(w, h, w, b.clone()),
            ) else {
                continue;
            };
            out.push(FlightPair {
                camera: k,
                frame_a: n,
                frame_b: n + 1,
                image_a,
                image_b,
                t_world_rig_a: pose_a,
                t_world_rig_b: pose_b,
            });
        }
    }
    (renderer, out)
}

/// Ground truth of `pts` (pixels of `pair.image_a`) in `pair.image_b`.
pub fn ground_truth(
    renderer: &Renderer,
    pair: &FlightPair,
    pts: &[[f32; 2]],
) -> Vec<Option<[f64; 2]>> {
    pts.iter()
        .map(|p| {
            let px = Vector2::new(f64::from(p[0]), f64::from(p[1]));
            renderer
                .correspondence(pair.camera, &px, &pair.t_world_rig_a, &pair.t_world_rig_b)
                .map(|q| [q.x, q.y])
        })
        .collect()
}

/// Corner options of the bench (OpenCV's `goodFeaturesToTrack(300, 0.01, 10)`).
pub fn bench_corner_options() -> CornerOptions {
    CornerOptions {
        max_corners: 300,
        quality_level: 0.01,
        min_distance: 10.0,
        ..CornerOptions::default()
    }
}

/// KLT options of the bench (OpenCV's `calcOpticalFlowPyrLK` with 21x21,
/// `maxLevel = 2`, 30 iterations, epsilon 0.01), forward only.
pub fn bench_klt_options() -> KltOptions {
    KltOptions {
        window: 21,
        levels: 3,
        max_iterations: 30,
        epsilon_px: 0.01,
        fb_threshold_px: None,
        ..KltOptions::default()
    }
}

/// Result of the front-end bench.
#[derive(Debug, Clone, PartialEq)]
pub struct FrontendBench {
    pub image: (usize, usize),
    pub image_pairs: usize,
    pub features_per_image: usize,
    /// Mean corners found per image (at most `features_per_image`).
    pub features_found_mean: f64,
    pub klt_window: usize,
    pub pyramid_levels: usize,
    pub corners_ms: Stats,
    pub pyramid_ms: Stats,
    pub klt_ms_per_image: Stats,
    pub klt_fb_ms_per_image: Stats,
    pub epe_px: Stats,
    /// Tracked features (forward) over features with ground truth.
    pub tracked_fraction: f64,
}

impl FrontendBench {
    pub fn to_json(&self) -> Value {
        json!({
            "image": [self.image.0, self.image.1],
            "image_pairs": self.image_pairs,
            "features_per_image": self.features_per_image,
            "features_found_mean": self.features_found_mean,
            "klt_window": self.klt_window,
            "pyramid_levels": self.pyramid_levels,
            "corners_ms": self.corners_ms.median,
            "pyramid_ms": self.pyramid_ms.median,
            "klt_ms_per_image": self.klt_ms_per_image.median,
            "klt_fb_ms_per_image": self.klt_fb_ms_per_image.median,
            "epe_px_median": self.epe_px.median,
            "tracked_fraction": self.tracked_fraction,
        })
    }

    pub fn to_table(&self) -> String {
        format!(
            "frontend: {} image pairs of {}x{} from the built-in flight, {} features ({:.0} found), \
             {}x{} window, {} levels\n  \
             corners     median {:.3} ms\n  \
             pyramid     median {:.3} ms\n  \
             klt         median {:.3} ms per image (incl. pyramid; {:.3} ms with forward-backward)\n  \
             endpoint    median {:.4} px over {} features ({:.1}% tracked)",
            self.image_pairs,
            self.image.0,
            self.image.1,
            self.features_per_image,
            self.features_found_mean,
            self.klt_window,
            self.klt_window,
            self.pyramid_levels,
            self.corners_ms.median,
            self.pyramid_ms.median,
            self.klt_ms_per_image.median,
            self.klt_fb_ms_per_image.median,
            self.epe_px.median,
            self.epe_px.count,
            100.0 * self.tracked_fraction,
        )
    }
}

/// Times the front end on `pairs` frame-set pairs of the built-in flight of
/// `seed`, `reps` times each (module doc).
pub fn frontend(seed: u64, pairs: usize, reps: usize) -> Result<FrontendBench, String> {
    let (renderer, pairs) = flight_pairs(seed, pairs);
    let first = pairs
        .first()
        .ok_or("the built-in flight rendered no images")?;
    let (w, h) = (first.image_a.width(), first.image_a.height());
    let copts = bench_corner_options();
    let kopts = bench_klt_options();
    let fb_opts = KltOptions {
        fb_threshold_px: KltOptions::default().fb_threshold_px,
        ..kopts
    };
    let err = |e: crate::track::TrackError| e.to_string();
    let mut det = CornerDetector::new(w, h, copts).map_err(err)?;
    let mut klt = Klt::new(kopts).map_err(err)?;
    let mut klt_fb = Klt::new(fb_opts).map_err(err)?;
    let mut prev = kopts.pyramid(w, h).map_err(err)?;
    let mut curr = kopts.pyramid(w, h).map_err(err)?;
    let mut out = vec![KltResult::default(); copts.max_corners];
    let (mut corners_ms, mut pyr_ms, mut klt_ms, mut fb_ms) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut epe, mut found, mut with_truth) = (Vec::new(), 0usize, 0usize);
    let mut pts: Vec<[f32; 2]> = Vec::with_capacity(copts.max_corners);
    for pair in &pairs {
        if pair.image_a.width() != w || pair.image_a.height() != h {
            continue;
        }
        pts.clear();
        let corners = det.detect(pair.image_a.view(), &[], copts.max_corners);
        pts.extend(corners.map_err(err)?.iter().map(|c| c.pos));
        found += pts.len();
        let out = &mut out[..pts.len()];
        prev.build(pair.image_a.view()).map_err(err)?;
        for _ in 0..reps.max(1) {
            let t0 = Instant::now();
            let n = det
                .detect(pair.image_a.view(), &[], copts.max_corners)
                .map(|c| c.len());
            corners_ms.push(ms_since(t0));
            std::hint::black_box(n.map_err(err)?);
            let t0 = Instant::now();
            curr.build(pair.image_b.view()).map_err(err)?;
            pyr_ms.push(ms_since(t0));
            let t0 = Instant::now();
            curr.build(pair.image_b.view()).map_err(err)?;
            klt.track(&prev, &curr, &pts, None, out).map_err(err)?;
            klt_ms.push(ms_since(t0));
            let t0 = Instant::now();
            curr.build(pair.image_b.view()).map_err(err)?;
            klt_fb.track(&prev, &curr, &pts, None, out).map_err(err)?;
            fb_ms.push(ms_since(t0));
        }
        klt.track(&prev, &curr, &pts, None, out).map_err(err)?;
        for (r, t) in out.iter().zip(ground_truth(&renderer, pair, &pts)) {
            let Some(t) = t else { continue };
            with_truth += 1;
            if r.status == TrackStatus::Tracked {
                epe.push((f64::from(r.pos[0]) - t[0]).hypot(f64::from(r.pos[1]) - t[1]));
            }
        }
    }
    let images = pairs.len().max(1);
    Ok(FrontendBench {
        image: (w, h),
        image_pairs: pairs.len(),
        features_per_image: copts.max_corners,
        features_found_mean: found as f64 / images as f64,
        klt_window: kopts.window,
        pyramid_levels: kopts.levels,
        corners_ms: Stats::of(&corners_ms),
        pyramid_ms: Stats::of(&pyr_ms),
        klt_ms_per_image: Stats::of(&klt_ms),
        klt_fb_ms_per_image: Stats::of(&fb_ms),
        tracked_fraction: epe.len() as f64 / with_truth.max(1) as f64,
        epe_px: Stats::of(&epe),
    })
}

fn ms_since(t0: Instant) -> f64 {
    t0.elapsed().as_secs_f64() * 1e3
}

/// Result of the whole-pipeline bench.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSetBench {
    pub frames: u64,
    pub runs: usize,
    /// Wall milliseconds per frame set, one value per run.
    pub frame_set_ms: Stats,
    pub ate_percent: Option<f64>,
}

impl FrameSetBench {
    pub fn to_table(&self) -> String {
        let ate = self
            .ate_percent
            .map_or_else(|| "n/a".to_string(), |a| format!("{a:.3}%"));
        format!(
            "pipeline: {} frame sets of the built-in flight, {} runs\n  \
             frame set  median {:.3} ms wall ({:.0} frame sets/s), ATE {ate}",
            self.frames,
            self.runs,
            self.frame_set_ms.median,
            1e3 / self.frame_set_ms.median,
        )
    }
}

/// Runs the offline pipeline `runs` times on `frames` pre-rendered frame
/// sets of the built-in flight of `seed` (module doc).
pub fn frame_set(
    cfg: &Config,
    seed: u64,
    frames: u64,
    runs: usize,
) -> Result<FrameSetBench, String> {
    let rendered = RenderedSource::builtin_flight(seed, frames).render_all();
    let rig = Rig::from_cameras(&cfg.cameras);
    let mut ms = Vec::new();
    let mut ate = None;
    let mut n = 0;
    for _ in 0..runs.max(1) {
        let report = run_offline(cfg, &rig, MemorySource::new(rendered.clone()), &mut [])
            .map_err(|e| e.to_string())?;
        n = report.frames;
        if report.frames > 0 {
            ms.push(report.wall_s * 1e3 / report.frames as f64);
        }
        ate = report.ate_percent;
    }
    Ok(FrameSetBench {
        frames: n,
        runs: runs.max(1),
        frame_set_ms: Stats::of(&ms),
        ate_percent: ate,
    })
}
