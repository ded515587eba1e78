//! The IMU against vision alone on one rendered flight: renders the flight
//! into memory (as `spherevo sim` would, photographs or procedural walls),
//! attaches a simulated Pixhawk-class IMU (`sim::imu`) to the frame sets,
//! and runs the pipeline twice on the same frames, with and without the
//! IMU. Prints one JSON line per run (the replay object plus the gyro's
//! counters).
//!
//! ```text
//! cargo run --release --example gyro_flights -- --trajectory aggressive \
//!     --frames 600 --seed 3 --texture brick.png --texture gravel.png ...
//! cargo run --release --example gyro_flights -- --trajectory FLIGHT.tum \
//!     --trajectory-scale 0.3 --mount 0.7071068,0,0,0.7071068 --frames 600 ...
//! ```
//! `--start-frame S` renders frame sets `S..S+frames` (a later piece of the
//! flight; the IMU starts one second earlier).
//!
//! IMU figures (per axis): gyro white noise 1.7e-4 rad/s/sqrt(Hz) (0.01
//! deg/s/sqrt(Hz): ICM-20602/20689 datasheets give 0.004-0.006, vibration
//! adds to it), bias random walk 2e-5 rad/s^2/sqrt(Hz), initial bias 0.005
//! rad/s (0.3 deg/s); accelerometer 2e-3 m/s^2/sqrt(Hz), bias walk 3e-4
//! m/s^3/sqrt(Hz), initial bias 0.02 m/s^2; 200 Hz. `--ideal-imu` makes it
//! perfect. The IMU frame is FRD for the default `[publish.mavlink]` mount.

use std::path::Path;
use std::sync::Arc;

use nalgebra::{Matrix3, Rotation3};
use spherevo::config::{Config, Rig, RigConfig};
use spherevo::pipeline::{FrameSet, FrameSource, PipelineBuilder, SourceError};
use spherevo::rig_file::ImuMount;
use spherevo::sim::aggressive::Aggressive;
use spherevo::sim::flight::Flight;
use spherevo::sim::hallway::Hallway;
use spherevo::sim::imu::{split_by_frames, synthesize, ImuNoise, ImuSpec};
use spherevo::sim::render::{RenderOptions, Renderer, Scene};
use spherevo::sim::texture::Texture;
use spherevo::sim::trajectory::{parse_mount, Placement, Recorded, Trajectory};
use spherevo::track::GrayImage;

/// Frame sets of a slice, cloned one at a time (both runs share them).
struct SliceSource<'a> {
    frames: &'a [FrameSet],
    next: usize,
    strip_imu: bool,
}

impl FrameSource for SliceSource<'_> {
    fn next_frame_set(&mut self) -> Option<Result<FrameSet, SourceError>> {
        let f = self.frames.get(self.next)?;
        self.next += 1;
        let mut f = f.clone();
        if self.strip_imu {
            f.imu.clear();
        }
        Some(Ok(f))
    }

    fn recycle(&mut self, _camera: usize, _image: GrayImage) {}
}

fn value(args: &[String], key: &str) -> Option<String> {
    args.iter()
        .position(|a| a == key)
        .and_then(|i| args.get(i + 1).cloned())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let trajectory = value(&args, "--trajectory").unwrap_or_else(|| "aggressive".into());
    let frames: u64 = value(&args, "--frames").map_or(Ok(600), |s| s.parse())?;
    let start: u64 = value(&args, "--start-frame").map_or(Ok(0), |s| s.parse())?;
    let seed: u64 = value(&args, "--seed").map_or(Ok(3), |s| s.parse())?;
    let scale: f64 = value(&args, "--trajectory-scale").map_or(Ok(1.0), |s| s.parse())?;
    let fps = 30.0;
    let ideal = args.iter().any(|a| a == "--ideal-imu");
    let textures: Vec<String> = args
        .windows(2)
        .filter(|w| w[0] == "--texture")
        .map(|w| w[1].clone())
        .collect();

    let rig_cfg = RigConfig::builtin_uav();
    let rig = Rig::from_cameras(&rig_cfg.cameras);
    let hallway = Hallway::default();
    let flight: Box<dyn Trajectory> = match trajectory.as_str() {
        "builtin" => Box::new(Flight::builtin(seed)),
        "aggressive" => Box::new(Aggressive::new(seed)),
        file => {
            let placement = Placement {
                r_body_rig: match value(&args, "--mount") {
                    Some(m) => parse_mount(&m)?,
                    None => Placement::default().r_body_rig,
                },
                scale,
            };
            Box::new(Recorded::from_tum(Path::new(file), &placement)?)
        }
    };
    let scene = if textures.is_empty() {
        Scene::procedural(&hallway, seed)
    } else {
        let t = textures
            .iter()
            .map(|p| Texture::from_png(Path::new(p)).map(Arc::new))
            .collect::<Result<Vec<_>, _>>()?;
        Scene::from_textures(&hallway, &t).ok_or("no texture")?
    };
    let renderer = Renderer::new(
        &rig,
        scene,
        RenderOptions {
            seed,
            ..RenderOptions::default()
        },
    );

    // The IMU in FRD of the default mount: R_rig_imu = R_body_rig^T.
    let mav = Config::with_rig(rig_cfg.clone()).publish.mavlink;
    let r_body_rig =
        Rotation3::from_matrix_unchecked(Matrix3::from_fn(|r, c| mav.rotation_body_rig[r][c]));
    let r_rig_imu = r_body_rig.inverse();
    let noise = if ideal {
        ImuNoise::ideal()
    } else {
        ImuNoise {
            gyro_noise_density: 1.7e-4,
            gyro_bias_random_walk: 2e-5,
            accel_noise_density: 2e-3,
            accel_bias_random_walk: 3e-4,
            gyro_initial_bias: 0.005,
            accel_initial_bias: 0.02,
        }
    };
    let spec = ImuSpec {
        rate_hz: 200.0,
        r_rig_imu,
        noise,
        time_offset_s: 0.0,
        seed: seed + 100,
    };

    let t0 = std::time::Instant::now();
    let mut buffers = renderer.new_buffers();
    let mut sets = Vec::with_capacity(frames as usize);
    for n in start..start + frames {
        let (t_s, pose) = renderer.render_frame_set(&*flight, n, fps, &mut buffers);
        let images = buffers
            .iter()
            .enumerate()
            .map(|(k, b)| {
                let (w, h) = renderer.image_size(k).unwrap_or((0, 0));
                GrayImage::from_vec(w, h, w, b.clone())
            })
            .collect::<Result<Vec<_>, _>>()?;
        sets.push(FrameSet {
            sequence: n,
            timestamp_ns: (t_s * 1e9).round() as u64,
            images,
            ground_truth: Some(pose),
            imu: Vec::new(),
        });
    }
    let times: Vec<u64> = sets.iter().map(|f| f.timestamp_ns).collect();
    let t_end = *times.last().unwrap_or(&0) as f64 * 1e-9;
    // From one second before the first frame set (the IMU runs before).
    let t_start = (start as f64 / fps - 1.0).max(0.0);
    let samples = synthesize(&*flight, &spec, t_start, t_end);
    for (f, s) in sets.iter_mut().zip(split_by_frames(&samples, &times)) {
        f.imu = s;
    }
    eprintln!(
        "rendered {} frame sets ({trajectory}) in {:.1} s, {} IMU samples",
        sets.len(),
        t0.elapsed().as_secs_f64(),
        samples.len()
    );

    let cfg = Config::with_rig(rig_cfg);
    for use_imu in [true, false] {
        let mount = ImuMount {
            rotation_rig_imu: std::array::from_fn(|r| std::array::from_fn(|c| r_rig_imu[(r, c)])),
            time_offset_ms: 0.0,
        };
        let mut pipeline = PipelineBuilder::from_config(&cfg, &rig)
            .imu(use_imu.then_some(mount))
            .build()?;
        let source = SliceSource {
            frames: &sets,
            next: 0,
            strip_imu: !use_imu,
        };
        let report = pipeline.run(source, &mut [])?;
        let mut j = report.to_json();
        let o = report.odometry;
        j["trajectory"] = trajectory.clone().into();
        j["seed"] = seed.into();
        j["keyframes"] = o.keyframes.into();
        j["failures"] = o.failures.into();
        j["gyro_fused"] = o.gyro_fused.into();
        j["gyro_hypotheses"] = o.gyro_hypotheses.into();
        j["gyro_bridged"] = o.gyro_bridged.into();
        println!("{j}");
    }
    Ok(())
}
