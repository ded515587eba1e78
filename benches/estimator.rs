//! Criterion bench of the whole central relative-pose estimator (five-point
//! MSAC + local optimisation + final LM refinement) at the load of the
//! acceptance check: 3 cameras x 300 correspondences, 20% outliers, 1 px
//! noise (focal 380 px), single-threaded.
//!
//! Scene (the paper's simulation, Sec. V): a hallway 10 m wide (x), 20 m
//! high (y) and 20 m deep (z), the rig near its centre; three cameras with
//! orthogonal viewing directions (front +z, right side +x, rear -z), 80 deg
//! field of view, centres 0.1 m apart (camera 0 at the rig origin).
//! Each correspondence is a ray of its camera's field of view hitting a
//! wall, displaced along the ray by N(0, 1 m) (the paper's wall-distance
//! spread), visible in the same camera after the motion. Bearings are
//! mapped to the rig frame ignoring the offsets (the spherical model), noise
//! is 1 px per image axis, outliers are a random bearing of the camera's
//! field of view. Rig motion: random axis, 2-10 deg; random direction,
//! 0.2-0.5 m.
//!
//! Before the criterion groups, the bench prints the medians over
//! `TRIALS` fresh scenes of the time per estimate and of the rotation and
//! translation-direction errors (the numbers of the acceptance check).

use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{Rotation3, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use spherevo::geometry::epipolar_error::EpipolarError;
use spherevo::geometry::ransac::{CentralRelposeEstimator, RansacOptions};
use spherevo::geometry::refine_central::tangent_basis;
use spherevo::geometry::RelPose;

const FOCAL_PX: f64 = 380.0;
const PER_CAMERA: usize = 300;
const OUTLIER_RATIO: f64 = 0.2;
const NOISE_PX: f64 = 1.0;
const TRIALS: usize = 200;
const HALF_FOV_DEG: f64 = 40.0;

struct Frame {
    truth: RelPose,
    b_1: Vec<Vector3<f64>>,
    b_2: Vec<Vector3<f64>>,
}

fn unit(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    Vector3::new(
        rng.sample(StandardNormal),
        rng.sample(StandardNormal),
        rng.sample(StandardNormal),
    )
    .normalize()
}

/// `R_rig_cam` of the front, right-side and rear cameras.
fn r_rig_cam(k: usize) -> Rotation3<f64> {
    let angle = [0.0, std::f64::consts::FRAC_PI_2, std::f64::consts::PI][k];
    Rotation3::from_scaled_axis(Vector3::new(0.0, angle, 0.0))
}

fn centre(k: usize) -> Vector3<f64> {
    [
        Vector3::zeros(),
        Vector3::new(0.07, 0.0, -0.07),
        Vector3::new(0.0, 0.0, -0.1),
    ][k]
}

/// Distance along `d` from `o` (inside) to the hallway box
/// `|x| <= 5, |y| <= 10, |z| <= 10`.
fn wall_distance(o: &Vector3<f64>, d: &Vector3<f64>) -> f64 {
    let half = Vector3::new(5.0, 10.0, 10.0);
    (0..3)
        .map(|i| {
            if d[i].abs() < 1e-12 {
                f64::INFINITY
            } else {
                (half[i] * d[i].signum() - o[i]) / d[i]
            }
        })
        .fold(f64::INFINITY, f64::min)
}

fn in_fov(d_cam: &Vector3<f64>, tan: f64) -> bool {
    d_cam.z > 0.0 && (d_cam.x / d_cam.z).abs() < tan && (d_cam.y / d_cam.z).abs() < tan
}

fn noisy(rng: &mut ChaCha8Rng, b: &Vector3<f64>, sigma: f64) -> Vector3<f64> {
    let d = Vector2::new(
        rng.sample::<f64, _>(StandardNormal),
        rng.sample(StandardNormal),
    );
    (b + tangent_basis(b) * d * sigma).normalize()
}

fn make_frame(rng: &mut ChaCha8Rng) -> Frame {
    let truth = RelPose {
        rotation: Rotation3::from_scaled_axis(unit(rng) * rng.gen_range(2f64..10.0).to_radians()),
        translation: unit(rng) * rng.gen_range(0.2..0.5),
    };
    let rig = Vector3::new(
        rng.gen_range(-1.0..1.0),
        rng.gen_range(-3.0..3.0),
        rng.gen_range(-3.0..3.0),
    );
    let tan = HALF_FOV_DEG.to_radians().tan();
    let sigma = NOISE_PX / FOCAL_PX;
    let (mut b_1, mut b_2) = (Vec::new(), Vec::new());
    for k in 0..3 {
        let (r_rc, c) = (r_rig_cam(k), centre(k));
        let mut made = 0;
        while made < PER_CAMERA {
            let d_cam =
                Vector3::new(rng.gen_range(-tan..tan), rng.gen_range(-tan..tan), 1.0).normalize();
            let d_rig = r_rc * d_cam;
            let depth = wall_distance(&(rig + c), &d_rig) + rng.sample::<f64, _>(StandardNormal);
            if depth < 0.5 {
                continue;
            }
            let x_1 = c + d_rig * depth;
            let d2_cam = r_rc.inverse() * (truth.transform(&x_1) - c);
            if !in_fov(&d2_cam, tan) {
                continue;
            }
            let b2_cam = if rng.gen_bool(OUTLIER_RATIO) {
                Vector3::new(rng.gen_range(-tan..tan), rng.gen_range(-tan..tan), 1.0).normalize()
            } else {
                noisy(rng, &d2_cam.normalize(), sigma)
            };
            b_1.push(r_rc * noisy(rng, &d_cam, sigma));
            b_2.push(r_rc * b2_cam);
            made += 1;
        }
    }
    Frame {
        truth: RelPose {
            rotation: truth.rotation,
            translation: truth.translation.normalize(),
        },
        b_1,
        b_2,
    }
}

/// Rotation difference in degrees, accurate near zero.
fn rot_err_deg(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
    let d = (a.matrix() - b.matrix()).norm() / (2.0 * std::f64::consts::SQRT_2);
    (2.0 * d.min(1.0).asin()).to_degrees()
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The hallway bench's threshold, 2.5 px at 380 px (2.5 sigma at 1 px;
/// `RansacOptions::threshold_rad`), not the daemon's 1.5 px default.
fn options(error: EpipolarError) -> RansacOptions {
    RansacOptions::default()
        .with_threshold_px(2.5, 380.0)
        .with_error(error)
}

/// Medians over fresh scenes: (ms, rotation deg, direction deg, failures).
fn summary(error: EpipolarError, trials: usize) -> (f64, f64, f64, usize) {
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    let mut est = CentralRelposeEstimator::new(options(error));
    let (mut ms, mut rot, mut tdir) = (Vec::new(), Vec::new(), Vec::new());
    let mut failures = 0;
    for _ in 0..trials {
        let f = make_frame(&mut rng);
        let t0 = Instant::now();
        let r = est.estimate(&f.b_1, &f.b_2);
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
        match r {
            Ok(r) => {
                rot.push(rot_err_deg(&r.pose.rotation, &f.truth.rotation));
                tdir.push(r.pose.translation_dir_error_deg(&f.truth));
            }
            Err(_) => {
                failures += 1;
                rot.push(180.0);
                tdir.push(180.0);
            }
        }
    }
    (
        median(&mut ms),
        median(&mut rot),
        median(&mut tdir),
        failures,
    )
}

fn bench_estimator(c: &mut Criterion) {
    for (name, error) in [
        ("angular", EpipolarError::Angular),
        ("paper", EpipolarError::PaperGeometric),
    ] {
        let (ms, rot, tdir, fail) = summary(error, TRIALS);
        println!(
            "central estimator [{name}]: {} correspondences, {OUTLIER_RATIO} outliers, {NOISE_PX} px: \
             median {ms:.3} ms, rotation error {rot:.4} deg, translation direction error {tdir:.3} deg, \
             failures {fail}/{TRIALS}",
            3 * PER_CAMERA
        );
    }
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let frames: Vec<Frame> = (0..32).map(|_| make_frame(&mut rng)).collect();
    let mut group = c.benchmark_group("central_estimator_900");
    for (name, error) in [
        ("angular", EpipolarError::Angular),
        ("paper", EpipolarError::PaperGeometric),
    ] {
        let mut est = CentralRelposeEstimator::new(options(error));
        let mut k = 0;
        group.bench_function(name, |b| {
            b.iter(|| {
                let f = &frames[k % frames.len()];
                k += 1;
                est.estimate(&f.b_1, &f.b_2).map(|r| r.num_inliers)
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_estimator);
criterion_main!(benches);
