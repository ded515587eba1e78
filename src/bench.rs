//! `spherevo bench`: stage timings as medians over many runs.
//!
//! `estimator`: the configured motion estimator on the point simulator at
//! the fixed load of DESIGN.md — three cameras x 300 correspondences, 20 %
//! outliers, 1 px noise, the paper's hallway and rig — single-threaded.
//! The hallway is sampled more densely than the paper's 300 points per wall
//! so that every camera sees 300 points; the geometry is the paper's.

use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

use crate::config::{Config, RefineKind, Rig};
use crate::experiment::report::Stats;
use crate::geometry::rig_motion::RigMotionEstimator;
use crate::sim::hallway::{observe, relative_motion, Hallway, ObserveOptions};
use crate::sim::motion::{random_motion, MotionSpec};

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
