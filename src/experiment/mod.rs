//! The paper's experiments (Sec. V, Figs. 3-6) on the simulated hallway, as
//! commands: `spherevo experiment NAME --trials N --seed S [--json]`.
//!
//! | name | figure | swept x | compared |
//! |---|---|---|---|
//! | `calib-accuracy` | Fig. 3 | error of `R_rig_cam` (deg) | sphere rotation / translation-direction error |
//! | `calib-measurements` | Fig. 4a | number of motions | per-camera calibration error |
//! | `calib-rotation-variation` | Fig. 4b | rig rotation std (deg) | per-camera calibration error |
//! | `calib-translation-bias` | Fig. 4c | fixed forward translation (m) | per-camera calibration error |
//! | `calib-translation-variation` | Fig. 4d | translation std (m) | per-camera calibration error |
//! | `rotation` | Fig. 5a-c | pixel noise | rotation error of single, sphere, sphere_refined, generalized |
//! | `ratio` | Fig. 5d | d_r / T | rotation error, 1 px |
//! | `translation` | Fig. 6 | pixel noise | translation-direction error, incl. gyro-aided |
//!
//! Every number is measured on freshly simulated data: nothing is assumed.

pub mod methods;
pub mod report;
pub mod runner;

use nalgebra::{Rotation3, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, UnitSphere};

use crate::config::{Rig, RigConfig};
use crate::geometry::calib_rotation::calibrate_rotation;
use crate::geometry::rotation_angle_between_deg;
use crate::sim::hallway::{observe, relative_motion, Hallway, Observations, ObserveOptions};
use crate::sim::motion::{random_motion, MotionSpec};
use methods::{rot_err, tdir_err, Estimators};
use report::{Report, Row, Stats};

/// The experiments (the names of `docs/contracts.md`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExperimentName {
    CalibAccuracy,
    CalibMeasurements,
    CalibRotationVariation,
    CalibTranslationBias,
    CalibTranslationVariation,
    Rotation,
    Ratio,
    Translation,
}

impl ExperimentName {
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::CalibAccuracy => "calib-accuracy",
            Self::CalibMeasurements => "calib-measurements",
            Self::CalibRotationVariation => "calib-rotation-variation",
            Self::CalibTranslationBias => "calib-translation-bias",
            Self::CalibTranslationVariation => "calib-translation-variation",
            Self::Rotation => "rotation",
            Self::Ratio => "ratio",
            Self::Translation => "translation",
        }
    }
}

/// Gyro noise levels of Fig. 6 (degrees per axis).
pub const GYRO_NOISE_DEG: [f64; 4] = [0.1, 0.2, 0.5, 1.0];

/// Pixel noise of the calibration and ratio experiments (the paper's 1 px).
const NOISE_PX: f64 = 1.0;

/// RANSAC threshold for a given pixel noise, as an angle.
fn threshold_rad(rig: &Rig, noise_px: f64) -> f64 {
    (1.5 + 1.5 * noise_px) / rig.mean_focal_px()
}

/// One trial's scene and motion.
struct Trial {
    obs: Observations,
    truth: crate::geometry::RelPose,
}

fn simulate(
    rig: &Rig,
    assumed: &Rig,
    points: &[Vector3<f64>],
    spec: &MotionSpec,
    noise_px: f64,
    rng: &mut ChaCha8Rng,
) -> Trial {
    let (p1, p2) = random_motion(spec, rng);
    let opts = ObserveOptions {
        noise_px,
        ..Default::default()
    };
    let obs = observe(rig, assumed, points, &p1, &p2, &opts, rng);
    Trial {
        obs,
        truth: relative_motion(&p1, &p2),
    }
}

/// Runs one experiment.
pub fn run(
    name: ExperimentName,
    rig_cfg: &RigConfig,
    trials: usize,
    seed: u64,
    threads: usize,
) -> Result<Report, String> {
    let rig = Rig::from_cameras(&rig_cfg.cameras);
    if rig.cameras.len() < 2 {
        return Err("experiments need a rig of at least two cameras".into());
    }
    let hallway = Hallway::default();
    let (x_name, rows) = match name {
        ExperimentName::Rotation | ExperimentName::Translation => {
            // Translation starts above zero noise: there the front camera alone is exact
            // (it sits at the rig centre) while the sphere model keeps its bias (see `rotation`).
            let xs: &[f64] = if name == ExperimentName::Rotation {
                &[0.0, 0.25, 0.5, 1.0, 1.5, 2.0]
            } else {
                &[0.25, 0.5, 1.0, 1.5, 2.0]
            };
            let rows = xs
                .iter()
                .enumerate()
                .map(|(xi, &noise)| {
                    motion_row(&rig, &hallway, name, noise, 1.0, trials, seed, xi, threads)
                })
                .collect();
            ("noise_px", rows)
        }
        ExperimentName::Ratio => {
            let xs = [2.5, 5.0, 10.0, 20.0, 40.0, 80.0, 160.0];
            let rows = xs
                .iter()
                .enumerate()
                .map(|(xi, &ratio)| {
                    motion_row(
                        &rig, &hallway, name, NOISE_PX, ratio, trials, seed, xi, threads,
                    )
                })
                .collect();
            ("dr_over_t", rows)
        }
        ExperimentName::CalibAccuracy => {
            let xs = [0.0, 0.5, 1.0, 2.0, 3.0, 5.0];
            let rows = xs
                .iter()
                .enumerate()
                .map(|(xi, &err_deg)| {
                    calib_accuracy_row(&rig, &hallway, err_deg, trials, seed, xi, threads)
                })
                .collect();
            ("calib_error_deg", rows)
        }
        ExperimentName::CalibMeasurements
        | ExperimentName::CalibRotationVariation
        | ExperimentName::CalibTranslationBias
        | ExperimentName::CalibTranslationVariation => {
            let (x_name, xs): (&str, Vec<f64>) = match name {
                ExperimentName::CalibMeasurements => (
                    "measurements",
                    vec![5.0, 10.0, 20.0, 40.0, 60.0, 80.0, 100.0],
                ),
                ExperimentName::CalibRotationVariation => {
                    ("rotation_std_deg", vec![1.0, 2.0, 5.0, 10.0, 15.0, 20.0])
                }
                ExperimentName::CalibTranslationBias => {
                    ("translation_bias_m", vec![0.0, 0.05, 0.1, 0.2, 0.3, 0.5])
                }
                _ => ("translation_std_m", vec![0.01, 0.05, 0.1, 0.2, 0.5, 1.0]),
            };
            let rows = xs
                .iter()
                .enumerate()
                .map(|(xi, &x)| {
                    let mut cfg = CalibSetup::default();
                    match name {
                        ExperimentName::CalibMeasurements => cfg.measurements = x as usize,
                        ExperimentName::CalibRotationVariation => cfg.spec.rotation_std_deg = x,
                        ExperimentName::CalibTranslationBias => {
                            cfg.spec.rotation_std_deg = UNIFORM_10_DEG_STD;
                            cfg.spec.translation_bias_m = Vector3::new(0.0, 0.0, x);
                        }
                        _ => {
                            cfg.spec.rotation_std_deg = UNIFORM_10_DEG_STD;
                            cfg.spec.translation_std_m = x;
                        }
                    }
                    calib_row(&rig, &hallway, &cfg, x, trials, seed, xi, threads)
                })
                .collect();
            (x_name, rows)
        }
    };
    Ok(Report {
        experiment: name.as_str().to_string(),
        x_name: x_name.to_string(),
        unit: "deg".to_string(),
        trials,
        rows,
    })
}

/// Standard deviation of a uniform distribution on [-10, 10] degrees (the
/// paper's rotations of Fig. 4c-d), used as a Gaussian's.
const UNIFORM_10_DEG_STD: f64 = 5.773_502_691_896_258;

/// The rig with every camera offset scaled by `factor`.
fn scaled_rig(rig: &Rig, factor: f64) -> Rig {
    let mut r = rig.clone();
    for c in &mut r.cameras {
        c.t_rig_cam *= factor;
    }
    r
}

/// Largest camera offset from the rig centre (T of Sec. II).
fn max_offset(rig: &Rig) -> f64 {
    rig.cameras
        .iter()
        .map(|c| c.t_rig_cam.norm())
        .fold(0.0, f64::max)
}

/// Median distance of the observed points from the rig centre (d_r).
fn median_depth(obs: &Observations) -> f64 {
    let mut d: Vec<f64> = obs.x_rig_1.iter().map(|p| p.norm()).collect();
    if d.is_empty() {
        return f64::NAN;
    }
    d.sort_by(|a, b| a.total_cmp(b));
    d[d.len() / 2]
}

#[allow(clippy::too_many_arguments)]
fn motion_row(
    rig: &Rig,
    hallway: &Hallway,
    name: ExperimentName,
    noise_px: f64,
    ratio: f64,
    trials: usize,
    seed: u64,
    xi: usize,
    threads: usize,
) -> Row {
    let x = if name == ExperimentName::Ratio {
        ratio
    } else {
        noise_px
    };
    let thr = threshold_rad(rig, noise_px);
    let spec = MotionSpec::default();
    let per_trial = runner::run_trials(trials, seed, xi, threads, |trial, rng| {
        let points = hallway.points(rng);
        let mut est = Estimators::new(thr, seed ^ (trial as u64).wrapping_mul(0x9e37_79b9));
        let t = if name == ExperimentName::Ratio {
            // Measure d_r on this trial's scene, then set T = d_r / ratio.
            let mut probe_rng = rng.clone();
            let probe = simulate(rig, rig, &points, &spec, noise_px, &mut probe_rng);
            let factor = (median_depth(&probe.obs) / ratio) / max_offset(rig).max(1e-9);
            let scaled = scaled_rig(rig, factor);
            let t = simulate(&scaled, &scaled, &points, &spec, noise_px, rng);
            let centres = scaled.centres_rig();
            return vec![
                rot_err(est.single(&t.obs), &t.truth),
                rot_err(est.sphere(&t.obs), &t.truth),
                rot_err(est.sphere_refined(&t.obs, &centres), &t.truth),
                rot_err(est.generalized(&t.obs, &centres), &t.truth),
            ];
        } else {
            simulate(rig, rig, &points, &spec, noise_px, rng)
        };
        let centres = rig.centres_rig();
        if name == ExperimentName::Translation {
            let mut v = vec![
                tdir_err(est.single(&t.obs), &t.truth),
                tdir_err(est.sphere(&t.obs), &t.truth),
                tdir_err(est.sphere_refined(&t.obs, &centres), &t.truth),
                tdir_err(est.generalized(&t.obs, &centres), &t.truth),
            ];
            for g in GYRO_NOISE_DEG {
                let tdir = est.gyro(&t.obs, &t.truth.rotation, g, rng);
                v.push(tdir.map_or(f64::NAN, |d| {
                    crate::geometry::angle_between_deg(&d, &t.truth.translation)
                }));
            }
            v
        } else {
            vec![
                rot_err(est.single(&t.obs), &t.truth),
                rot_err(est.sphere(&t.obs), &t.truth),
                rot_err(est.sphere_refined(&t.obs, &centres), &t.truth),
                rot_err(est.generalized(&t.obs, &centres), &t.truth),
            ]
        }
    });
    let mut names: Vec<String> = ["single", "sphere", "sphere_refined", "generalized"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    if name == ExperimentName::Translation {
        names.extend(GYRO_NOISE_DEG.iter().map(|g| format!("gyro_{g}")));
    }
    row_from(x, &names, &per_trial)
}

fn row_from(x: f64, names: &[String], per_trial: &[Vec<f64>]) -> Row {
    let methods = names
        .iter()
        .enumerate()
        .map(|(m, n)| {
            let v: Vec<f64> = per_trial.iter().map(|t| t[m]).collect();
            (n.clone(), Stats::of(&v))
        })
        .collect();
    Row { x, methods }
}

/// A random rotation of exactly `angle_deg` about a random axis.
fn random_rotation_of<R: Rng>(angle_deg: f64, rng: &mut R) -> Rotation3<f64> {
    let axis: [f64; 3] = UnitSphere.sample(rng);
    Rotation3::from_scaled_axis(Vector3::from(axis) * angle_deg.to_radians())
}

fn calib_accuracy_row(
    rig: &Rig,
    hallway: &Hallway,
    err_deg: f64,
    trials: usize,
    seed: u64,
    xi: usize,
    threads: usize,
) -> Row {
    let thr = threshold_rad(rig, NOISE_PX);
    let spec = MotionSpec::default();
    let per_trial = runner::run_trials(trials, seed, xi, threads, |trial, rng| {
        let points = hallway.points(rng);
        // The estimator believes a rig whose non-reference cameras are off by err_deg.
        let mut assumed = rig.clone();
        for c in assumed.cameras.iter_mut().skip(1) {
            c.r_rig_cam = random_rotation_of(err_deg, rng) * c.r_rig_cam;
        }
        let t = simulate(rig, &assumed, &points, &spec, NOISE_PX, rng);
        let mut est = Estimators::new(thr, seed ^ trial as u64);
        let p = est.sphere(&t.obs);
        vec![rot_err(p, &t.truth), tdir_err(p, &t.truth)]
    });
    row_from(
        err_deg,
        &["sphere".to_string(), "sphere_translation".to_string()],
        &per_trial,
    )
}

/// Parameters of one calibration trial (Sec. III-B, V-A).
#[derive(Debug, Clone, Copy)]
struct CalibSetup {
    measurements: usize,
    spec: MotionSpec,
}

impl Default for CalibSetup {
    fn default() -> Self {
        Self {
            measurements: 100,
            spec: MotionSpec {
                rotation_std_deg: 10.0,
                translation_std_m: 0.05,
                ..MotionSpec::default()
            },
        }
    }
}

/// Calibrates every non-reference camera's `R_rig_cam` from `measurements`
/// random motions, each camera's motion estimated from its own images only.
/// Returns the rotation error (deg) per non-reference camera.
pub fn calibrate_from_motions(
    rig: &Rig,
    hallway: &Hallway,
    measurements: usize,
    spec: &MotionSpec,
    noise_px: f64,
    rng: &mut ChaCha8Rng,
    seed: u64,
) -> Vec<f64> {
    let points = hallway.points(rng);
    let mut est = Estimators::new(threshold_rad(rig, noise_px), seed);
    let ncam = rig.cameras.len();
    // Per camera k: (A_i, B_i) of the measurements where both the reference
    // camera and camera k produced a motion, each from its own images only.
    let mut meas: Vec<Vec<(Rotation3<f64>, Rotation3<f64>)>> =
        vec![Vec::with_capacity(measurements); ncam];
    for _ in 0..measurements {
        let t = simulate(rig, rig, &points, spec, noise_px, rng);
        let Some(m0) = est.single_camera(&t.obs, 0) else {
            continue;
        };
        for (k, mk) in meas.iter_mut().enumerate().skip(1) {
            if let Some(m) = est.single_camera(&t.obs, k as u8) {
                mk.push((m0.rotation, m.rotation));
            }
        }
    }
    (1..ncam)
        .map(|k| {
            let (a, b): (Vec<_>, Vec<_>) = meas[k].iter().copied().unzip();
            match calibrate_rotation(&a, &b) {
                Ok((x, _)) => rotation_angle_between_deg(&x, &rig.cameras[k].r_rig_cam),
                Err(_) => f64::NAN,
            }
        })
        .collect()
}

#[allow(clippy::too_many_arguments)]
fn calib_row(
    rig: &Rig,
    hallway: &Hallway,
    setup: &CalibSetup,
    x: f64,
    trials: usize,
    seed: u64,
    xi: usize,
    threads: usize,
) -> Row {
    let per_trial = runner::run_trials(trials, seed, xi, threads, |trial, rng| {
        calibrate_from_motions(
            rig,
            hallway,
            setup.measurements,
            &setup.spec,
            NOISE_PX,
            rng,
            seed ^ trial as u64,
        )
    });
    let names: Vec<String> = rig.cameras.iter().skip(1).map(|c| c.name.clone()).collect();
    row_from(x, &names, &per_trial)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mean_of(report: &Report, x: f64, method: &str) -> f64 {
        let row = report.rows.iter().find(|r| r.x == x).expect("row");
        row.methods
            .iter()
            .find(|(n, _)| n == method)
            .expect("method")
            .1
            .mean
    }

    #[test]
    fn rotation_experiment_shows_the_sphere_advantage() {
        let rig = RigConfig::builtin_uav();
        let r = run(ExperimentName::Rotation, &rig, 12, 3, 2).unwrap();
        assert_eq!(r.rows.len(), 6);
        // At 1 px the spherical model beats the single camera clearly.
        assert!(mean_of(&r, 1.0, "sphere") < 0.5 * mean_of(&r, 1.0, "single"));
        // Noise-free: the single central camera is exact, the sphere model
        // carries its small bias, the offset-aware refinement removes it.
        assert!(mean_of(&r, 0.0, "single") < 1e-6);
        assert!(mean_of(&r, 0.0, "sphere") > 1e-3);
        assert!(mean_of(&r, 0.0, "sphere_refined") < 1e-4);
        let j = r.to_json();
        assert_eq!(j["experiment"], "rotation");
        assert!(j["rows"][3]["sphere"]["median"].is_number());
    }

    #[test]
    fn calibration_improves_with_measurements() {
        let rig = RigConfig::builtin_uav();
        let r = run(ExperimentName::CalibMeasurements, &rig, 4, 5, 2).unwrap();
        for cam in ["side", "rear"] {
            let few = mean_of(&r, 5.0, cam);
            let many = mean_of(&r, 100.0, cam);
            assert!(many < few, "{cam}: {many} !< {few}");
            assert!(many < 1.0, "{cam}: {many}");
        }
    }

    #[test]
    fn a_one_camera_rig_is_refused() {
        let mut rig = RigConfig::builtin_uav();
        rig.cameras.truncate(1);
        assert!(run(ExperimentName::Rotation, &rig, 2, 1, 1).is_err());
    }
}
