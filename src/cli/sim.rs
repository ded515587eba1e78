//! `spherevo sim --out PATH`: renders a synthetic flight of the rig through
//! the textured hallway (`docs/contracts.md`): a bag when PATH ends in `.mcap`,
//! otherwise a folder of `cam{i}/{n:06}.png` + `groundtruth.tum` (the
//! renderer's `T_world_rig`, hallway frame) + `rig.toml`.
//!
//! With the defaults (`--seed S`, 300 frames at 30 fps, the built-in rig,
//! procedural textures) the frames are exactly those `replay` renders for
//! its built-in flight of the same seed.
//!
//! `--trajectory` picks the flight: `builtin` (the smooth loop of
//! [`crate::sim::flight`]), `aggressive` ([`crate::sim::aggressive`]:
//! hover, 1 g dashes, yaw bursts, vibration) or a TUM file of a recorded
//! flight ([`crate::sim::trajectory`]: resampled to `--fps`, mapped from z
//! up to the hallway, `--mount` = `R_body_rig`, `--trajectory-scale` on the
//! positions, centred in the hallway). A flight that brings the rig closer
//! than [`WALL_CLEARANCE_M`](crate::sim::trajectory::WALL_CLEARANCE_M) to a wall is refused with the time and the
//! position; without `--frames` the aggressive and recorded flights render
//! whole. Frames are rendered and written one
//! frame set at a time, so a 3000-frame flight needs no more memory than a
//! short one.
//!
//! # IMU
//! A bag also gets the autopilot's IMU on `/imu` ([`crate::sim::imu`]), on by
//! default (`--no-imu` turns it off): `--imu-rate-hz` samples per second
//! (default 200) of gyro and accelerometer with the noise of
//! [`ImuNoise::pixhawk_class`] (`--imu-noise none` for an ideal one), stamped
//! with a camera-IMU offset of `--imu-offset-ms` (a sample stamped `t` was
//! taken at camera time `t + d`). The IMU is in the body: `R_rig_imu =
//! R_body_rig^T` (`--mount`; the identity on the built-in and aggressive
//! flights), or the rig file's `[imu]` rotation, or `--imu-rotation`. The
//! bag's `rig.toml` gets that `[imu]` rotation with `time_offset_ms = 0`: the
//! simulated offset is what `spherevo calibrate` has to find. The samples
//! stamped in `(previous frame set, this one]` are written just before each
//! frame set, so they share its chunk. A folder output has no IMU.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use crate::bag::{BagChannels, BagWriter, ImuCovariance};
use crate::config::{rows_of, Rig, RigConfig};
use crate::pipeline::TumWriter;
use crate::rig_file::ImuMount;
use crate::sim::aggressive::Aggressive;
use crate::sim::flight::Flight;
use crate::sim::hallway::Hallway;
use crate::sim::imu::{synthesize, ImuNoise, ImuSpec};
use crate::sim::render::{RenderOptions, Renderer, Scene, BUILTIN_FPS, BUILTIN_FRAMES};
use crate::sim::texture::{write_png_mono8, Texture};
use crate::sim::trajectory::{
    check_clearance, frames_of, parse_mount, Placement, Recorded, Trajectory,
};
use crate::track::ImageView;

use super::CliError;

#[derive(Args, Debug, Clone)]
pub struct SimArgs {
    /// Output: `*.mcap` for a bag, anything else for a folder of PNGs.
    #[arg(long)]
    pub out: PathBuf,
    /// Frame sets to render (default: 300 of the built-in flight, which
    /// loops every 21-24 s; the whole aggressive or recorded flight).
    #[arg(long)]
    pub frames: Option<u64>,
    /// Frame sets per second.
    #[arg(long, default_value_t = BUILTIN_FPS)]
    pub fps: f64,
    /// Seed of the path, the procedural textures and the sensor noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Rig file (default: the built-in rig, config/rig-uav.toml).
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Photographs for the walls (PNG, grey or colour; repeatable: faces
    /// take them in turn). Default: procedural textures.
    #[arg(long)]
    pub texture: Vec<PathBuf>,
    /// Standard deviation of the sensor noise added to every pixel, in grey
    /// levels of the 8-bit image.
    #[arg(long, default_value_t = RenderOptions::default().noise_sigma)]
    pub noise_px: f64,
    /// Flight path: `builtin` (a smooth closed loop through the hallway,
    /// translating and rotating on all axes at small-UAV speeds),
    /// `aggressive` (60 s: take-off hover, 1 g dashes and stops, yaw bursts
    /// of 200-300 deg/s, vibration), or a TUM file `t x y z qx qy qz qw` of a
    /// recorded flight (world z up, any rate).
    #[arg(long, default_value = "builtin")]
    pub trajectory: String,
    /// Rig in the recorded body's frame, `R_body_rig` as `qw,qx,qy,qz`
    /// (recorded trajectories; default identity).
    #[arg(long, value_name = "QW,QX,QY,QZ", allow_hyphen_values = true)]
    pub mount: Option<String>,
    /// Factor on a recorded trajectory's positions (not its timing or
    /// rotations), to fit a large flight into the hallway.
    #[arg(long, default_value_t = 1.0)]
    pub trajectory_scale: f64,
    /// Sub-frames averaged for motion blur over the exposure (1 = none, <= 16).
    #[arg(long, default_value_t = 1)]
    pub blur: u32,
    /// Writes no `/imu` channel (bags only; a folder never has one).
    #[arg(long)]
    pub no_imu: bool,
    /// IMU samples per second.
    #[arg(long, default_value_t = 200.0)]
    pub imu_rate_hz: f64,
    /// Simulated camera-IMU time offset `d`, ms: a sample stamped `t` was
    /// taken at camera time `t + d` (the bag's rig.toml says 0).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub imu_offset_ms: f64,
    /// `R_rig_imu` as `qw,qx,qy,qz` (default: the rig file's `[imu]`, else
    /// `R_body_rig^T` of `--mount`, else the identity).
    #[arg(long, value_name = "QW,QX,QY,QZ", allow_hyphen_values = true)]
    pub imu_rotation: Option<String>,
    /// IMU noise: `pixhawk` (ICM-20689 figures, `ImuNoise::pixhawk_class`)
    /// or `none` (ideal readings).
    #[arg(long, default_value = "pixhawk")]
    pub imu_noise: String,
}

/// The IMU to simulate, from the flags (`None` with `--no-imu`).
fn imu_spec(args: &SimArgs, rig: &RigConfig) -> Result<Option<ImuSpec>, CliError> {
    if args.no_imu {
        return Ok(None);
    }
    if !(args.imu_rate_hz.is_finite() && (1.0..=10_000.0).contains(&args.imu_rate_hz)) {
        return Err(format!(
            "--imu-rate-hz {}: expected a rate in 1..=10000 Hz",
            args.imu_rate_hz
        )
        .into());
    }
    if !(args.imu_offset_ms.is_finite() && args.imu_offset_ms.abs() < 1000.0) {
        return Err(format!(
            "--imu-offset-ms {}: expected a finite offset under 1000 ms",
            args.imu_offset_ms
        )
        .into());
    }
    let noise = match args.imu_noise.as_str() {
        "pixhawk" => ImuNoise::pixhawk_class(),
        "none" => ImuNoise::ideal(),
        other => {
            return Err(format!("--imu-noise {other}: expected `pixhawk` or `none`").into());
        }
    };
    let r_rig_imu = match (&args.imu_rotation, &rig.imu, &args.mount) {
        (Some(q), _, _) => parse_mount(q)
            .map_err(|_| {
                format!("--imu-rotation {q}: expected `qw,qx,qy,qz`, four numbers of a rotation")
            })?
            .to_rotation_matrix(),
        (None, Some(mount), _) => mount.r_rig_imu(),
        (None, None, Some(m)) => parse_mount(m)?.to_rotation_matrix().transpose(),
        (None, None, None) => nalgebra::Rotation3::identity(),
    };
    Ok(Some(ImuSpec {
        rate_hz: args.imu_rate_hz,
        r_rig_imu,
        noise,
        time_offset_s: args.imu_offset_ms * 1e-3,
        seed: args.seed ^ 0x1a2b_3c4d,
    }))
}

/// Where the frames go.
enum Output {
    Bag(Box<BagWriter>),
    Folder {
        dir: PathBuf,
        tum: TumWriter<BufWriter<File>>,
    },
}

fn io_err(path: &Path, what: &str, e: impl std::fmt::Display) -> CliError {
    format!("{}: {what}: {e}", path.display()).into()
}

pub fn run(args: &SimArgs) -> Result<u64, CliError> {
    if args.frames == Some(0) {
        return Err("--frames must be at least 1".into());
    }
    if !(args.fps.is_finite() && args.fps > 0.0) {
        return Err(format!("--fps {}: expected a positive rate", args.fps).into());
    }
    if !(args.noise_px.is_finite() && args.noise_px >= 0.0) {
        return Err(format!(
            "--noise-px {}: expected a non-negative number",
            args.noise_px
        )
        .into());
    }
    if !(1..=16).contains(&args.blur) {
        return Err(format!("--blur {}: expected 1..=16 sub-frames", args.blur).into());
    }
    let mut rig_cfg = match &args.rig {
        Some(p) => RigConfig::load(p)?,
        None => RigConfig::builtin_uav(),
    };
    let is_bag = args.out.extension().is_some_and(|e| e == "mcap");
    let imu = if is_bag {
        imu_spec(args, &rig_cfg)?
    } else {
        None
    };
    if let Some(spec) = &imu {
        rig_cfg.imu = Some(ImuMount {
            rotation_rig_imu: rows_of(&spec.r_rig_imu),
            time_offset_ms: 0.0,
        });
    }
    let rig = Rig::from_cameras(&rig_cfg.cameras);
    let hallway = Hallway::default();
    let (flight, frames) = flight(args, &rig, &hallway)?;
    let scene = if args.texture.is_empty() {
        Scene::procedural(&hallway, args.seed)
    } else {
        let mut textures = Vec::with_capacity(args.texture.len());
        for p in &args.texture {
            textures.push(Arc::new(Texture::from_png(p)?));
        }
        Scene::from_textures(&hallway, &textures).ok_or("no texture given")?
    };
    let opts = RenderOptions {
        seed: args.seed,
        noise_sigma: args.noise_px,
        motion_blur_samples: args.blur,
        ..RenderOptions::default()
    };
    let renderer = Renderer::new(&rig, scene, opts);

    // The IMU over the whole flight, true times [0, last frame + |d|]
    // (stamps past the last frame set are not written).
    let last_frame_s = (frames - 1) as f64 / args.fps;
    let imu_samples = match &imu {
        Some(spec) => synthesize(&*flight, spec, 0.0, last_frame_s + spec.time_offset_s.abs()),
        None => Vec::new(),
    };
    let mut imu_next = 0usize;
    let mut out = if is_bag {
        let covariance = imu.map(|spec| {
            let (gyro_var, accel_var) = spec.noise.sample_variances(spec.rate_hz);
            ImuCovariance {
                gyro_var,
                accel_var,
            }
        });
        let channels = BagChannels {
            ground_truth: true,
            imu: covariance,
        };
        Output::Bag(Box::new(BagWriter::create_with_channels(
            &args.out, &rig_cfg, &channels,
        )?))
    } else {
        std::fs::create_dir_all(&args.out).map_err(|e| io_err(&args.out, "cannot create", e))?;
        for i in 0..rig.cameras.len() {
            let d = args.out.join(format!("cam{i}"));
            std::fs::create_dir_all(&d).map_err(|e| io_err(&d, "cannot create", e))?;
        }
        let rig_path = args.out.join("rig.toml");
        std::fs::write(&rig_path, rig_cfg.to_toml_string())
            .map_err(|e| io_err(&rig_path, "cannot write", e))?;
        let gt_path = args.out.join("groundtruth.tum");
        let f = File::create(&gt_path).map_err(|e| io_err(&gt_path, "cannot create", e))?;
        Output::Folder {
            dir: args.out.clone(),
            tum: TumWriter::new(BufWriter::new(f)),
        }
    };

    let t0 = Instant::now();
    let bar = ProgressBar::new(frames);
    if let Ok(style) = ProgressStyle::with_template("sim [{bar:40}] {pos}/{len} eta {eta}") {
        bar.set_style(style.progress_chars("=> "));
    }
    let mut buffers = renderer.new_buffers();
    for n in 0..frames {
        let (t_s, t_world_rig) = renderer.render_frame_set(&*flight, n, args.fps, &mut buffers);
        let timestamp_ns = (t_s * 1e9).round() as u64;
        match &mut out {
            Output::Bag(w) => {
                while let Some(sample) = imu_samples.get(imu_next) {
                    if sample.timestamp_ns > timestamp_ns {
                        break;
                    }
                    w.write_imu(sample)?;
                    imu_next += 1;
                }
                let mut views = Vec::with_capacity(buffers.len());
                for (k, buf) in buffers.iter().enumerate() {
                    let (w, h) = renderer.image_size(k).unwrap_or((0, 0));
                    views.push(ImageView::new(buf, w, h, w)?);
                }
                w.write_frame_set(timestamp_ns, &views, Some(&t_world_rig))?;
            }
            Output::Folder { dir, tum } => {
                for (k, buf) in buffers.iter().enumerate() {
                    let (w, h) = renderer.image_size(k).unwrap_or((0, 0));
                    let p = dir.join(format!("cam{k}")).join(format!("{n:06}.png"));
                    write_png_mono8(&p, w as u32, h as u32, buf)?;
                }
                let gt_path = dir.join("groundtruth.tum");
                tum.write(timestamp_ns, &t_world_rig)
                    .map_err(|e| io_err(&gt_path, "cannot write", e))?;
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    match out {
        Output::Bag(w) => {
            w.finish()?;
        }
        Output::Folder { dir, mut tum } => {
            let gt_path = dir.join("groundtruth.tum");
            tum.flush()
                .map_err(|e| io_err(&gt_path, "cannot write", e))?;
            let mut f = tum.into_inner();
            f.flush().map_err(|e| io_err(&gt_path, "cannot write", e))?;
        }
    }
    let imu_note = match &imu {
        Some(spec) => format!(
            " with {imu_next} IMU samples at {} Hz (offset {} ms)",
            spec.rate_hz, args.imu_offset_ms
        ),
        None => String::new(),
    };
    println!(
        "rendered {} frame sets of {} cameras to {}{imu_note} in {:.1} s",
        frames,
        rig.cameras.len(),
        args.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(frames)
}

/// The flight of `--trajectory` and the frame sets to render, checked
/// against the hallway's clearance.
fn flight(
    args: &SimArgs,
    rig: &Rig,
    hallway: &Hallway,
) -> Result<(Box<dyn Trajectory>, u64), CliError> {
    let recorded_only = args.mount.is_some() || args.trajectory_scale != 1.0;
    let (flight, recorded): (Box<dyn Trajectory>, Option<Recorded>) = match args.trajectory.as_str()
    {
        "builtin" | "aggressive" if recorded_only => {
            return Err(format!(
                "--mount and --trajectory-scale apply to a recorded trajectory (a TUM file), \
                     not to `{}`",
                args.trajectory
            )
            .into());
        }
        "builtin" => (Box::new(Flight::builtin(args.seed)), None),
        "aggressive" => (Box::new(Aggressive::new(args.seed)), None),
        file => {
            let placement = Placement {
                r_body_rig: match &args.mount {
                    Some(m) => parse_mount(m)?,
                    None => Placement::default().r_body_rig,
                },
                scale: args.trajectory_scale,
            };
            let r = Recorded::from_tum(Path::new(file), &placement)?;
            (Box::new(r.clone()), Some(r))
        }
    };
    let whole = flight.duration_s().map(|d| frames_of(d, args.fps));
    let frames = match (args.frames, whole) {
        (Some(n), Some(w)) if n > w && recorded.is_some() => {
            return Err(format!(
                "--frames {n}: {} lasts {:.3} s, {w} frame sets at {} fps",
                args.trajectory,
                flight.duration_s().unwrap_or(0.0),
                args.fps
            )
            .into());
        }
        (Some(n), _) => n,
        (None, Some(w)) => w,
        (None, None) => BUILTIN_FRAMES as u64,
    };
    let offset_s = recorded.as_ref().map_or(0.0, |r| r.start_s());
    check_clearance(
        &*flight,
        rig,
        &hallway.half_extents(),
        frames,
        args.fps,
        offset_s,
        recorded.as_ref(),
    )
    .map_err(|e| match &recorded {
        Some(_) => format!("{}: {e}", args.trajectory),
        None => format!("--trajectory {}: {e}", args.trajectory),
    })?;
    Ok((flight, frames))
}
