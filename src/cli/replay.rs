//! `spherevo replay [BAG]`: the whole pipeline on a bag, or with no bag on
//! the built-in synthetic flight (300 frame sets of the paper's three-camera
//! rig in the textured hallway, rendered into memory first so that the
//! reported rate is the pipeline's alone).
//!
//! The rig is the source's: the bag's `rig.toml`, or the built-in rig for
//! the built-in flight. `--config` supplies every other table (estimator,
//! tracker, odometry, threads); its `[[cameras]]` blocks are only compared
//! with the source's rig (a mismatch is a warning).
//!
//! `--realtime` runs through the service machinery the daemon uses
//! (`crate::service`): `[threads]` pinning and priorities, one health line
//! per second on stderr, SIGTERM/SIGINT stop the replay with the sinks
//! flushed and the partial report printed.
//!
//! `--ipc` and `--mavlink URL` add the publishers of [`crate::publish`]
//! (the same ones the daemon uses) as pose sinks.
//!
//! Output: a short human summary (ATE, path length, rate, resets, drops,
//! latency), `--tum`/`--tum-gt` trajectories, `--plot` a top and side view of
//! both trajectories (SVG), and with `--json` the replay object of `docs/contracts.md` as
//! the last line of stdout.
//!
//! A damaged bag (cut off, chunks failing their CRC) is salvaged: every
//! complete, intact frame set is replayed, each skipped part is a warning,
//! and `skipped_frames` (summary and JSON) counts the frame sets lost.
//! `--strict` refuses such a bag instead.
//!
//! IMU: when the frame sets carry IMU samples and the rig file has an
//! `[imu]` block, the pipeline uses them (`crate::pipeline::gyro`) and the
//! JSON's `imu` is `true`; `--no-imu` ignores them (everything as without
//! an IMU). The world is then gravity-aligned for the `[publish.mavlink]`
//! mount (its body z axis in the rig is the down axis).

use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::Instant;

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use crate::bag::BagSource;
use crate::bag::Recovery;
use crate::config::{Config, Rig, RigConfig};
use crate::pipeline::{
    eval::write_tum_file, FrameSource, Mode, PipelineBuilder, PoseEstimate, PoseSink, ReplayReport,
    SinkError, TumFileSink,
};
use crate::sim::render::BUILTIN_FRAMES;
use crate::sim::sources::{MemorySource, RenderedSource};

use super::{opt, CliError};

#[derive(Args, Debug, Clone)]
pub struct ReplayArgs {
    /// MCAP bag to replay (default: the built-in flight, rendered in memory).
    pub bag: Option<PathBuf>,
    /// Service configuration (default: built-in defaults).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Writes the estimated trajectory (TUM format: t x y z qx qy qz qw).
    #[arg(long)]
    pub tum: Option<PathBuf>,
    /// Writes the ground truth, relative to the first frame set (TUM).
    #[arg(long)]
    pub tum_gt: Option<PathBuf>,
    /// Prints the replay JSON object as the last line of stdout.
    #[arg(long)]
    pub json: bool,
    /// Paces the frame sets at their recorded rate; latency is then measured
    /// from each frame set's timestamp to its publication, and late stages
    /// drop the oldest work instead of queueing it.
    #[arg(long)]
    pub realtime: bool,
    /// Writes an SVG plot of the estimated and true trajectories.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Seed of the built-in flight (textures, path, sensor noise).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Frame sets of the built-in flight.
    #[arg(long, default_value_t = BUILTIN_FRAMES as u64)]
    pub frames: u64,
    /// Publishes every pose over MAVLink: `serial:/dev/ttyS1:921600`,
    /// `udpout:127.0.0.1:14550`, `udpin:0.0.0.0:14550` (overrides
    /// `[publish.mavlink] url`).
    #[arg(long, value_name = "URL")]
    pub mavlink: Option<String>,
    /// Publishes every pose on the iceoryx2 service `spherevo/pose`
    /// (`[publish.ipc]`).
    #[arg(long)]
    pub ipc: bool,
    /// Turns the bundle adjustment off (`[estimator.ba] enabled = false`),
    /// for comparison.
    #[arg(long)]
    pub no_ba: bool,
    /// Refuses a damaged bag (no footer, a chunk failing its CRC) instead
    /// of salvaging what can be read of it.
    #[arg(long)]
    pub strict: bool,
    /// Ignores the frame sets' IMU samples (for comparison).
    #[arg(long)]
    pub no_imu: bool,
}

/// A pose sink that advances the progress bar.
struct ProgressSink(ProgressBar);

impl PoseSink for ProgressSink {
    fn publish(&mut self, _pose: &PoseEstimate) -> Result<(), SinkError> {
        self.0.inc(1);
        Ok(())
    }
}

fn progress_bar(len: u64, what: &str) -> ProgressBar {
    // Hidden automatically when stderr is not a terminal.
    let bar = ProgressBar::new(len);
    let style = ProgressStyle::with_template("{prefix} [{bar:40}] {pos}/{len} {per_sec} eta {eta}")
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
    bar.set_style(style);
    bar.set_prefix(what.to_string());
    bar
}

/// Warns when `--config` describes other cameras than the source.
fn check_rig(cfg: &Config, source_rig: &RigConfig, explicit: bool) {
    if explicit && cfg.cameras != source_rig.cameras {
        eprintln!(
            "spherevo: warning: the cameras of --config differ from the source's rig; \
             using the source's rig (its rig.toml, or the built-in rig)"
        );
    }
}

pub fn run(args: &ReplayArgs) -> Result<ReplayReport, CliError> {
    let explicit = args.config.is_some();
    let mut cfg = match &args.config {
        Some(p) => Config::load(p)?,
        None => Config::with_rig(RigConfig::builtin_uav()),
    };
    if args.no_ba {
        cfg.estimator.ba.enabled = false;
    }
    let mut skipped_frames = 0;
    let report = match &args.bag {
        Some(path) => {
            let source = BagSource::open_with(path, recovery(args.strict))?;
            let rig_cfg = source.rig().clone();
            check_rig(&cfg, &rig_cfg, explicit);
            cfg.cameras = rig_cfg.cameras.clone();
            let n = source.frame_set_count();
            let skipped = source.skipped_counter();
            let imu = rig_cfg.imu.filter(|_| !args.no_imu);
            let rig = Rig::from_cameras(&rig_cfg.cameras);
            let report = run_source(args, &cfg, &rig, imu, source, n)?;
            skipped_frames = skipped.load(Ordering::Relaxed);
            report
        }
        None => {
            if args.frames < 2 {
                return Err("--frames must be at least 2".into());
            }
            let rig_cfg = RigConfig::builtin_uav();
            check_rig(&cfg, &rig_cfg, explicit);
            let t0 = Instant::now();
            let bar = progress_bar(args.frames, "render");
            let mut rendered = RenderedSource::builtin_flight(args.seed, args.frames);
            let mut frames = Vec::with_capacity(args.frames as usize);
            while let Some(f) = rendered.next_frame_set() {
                frames.push(f?);
                bar.inc(1);
            }
            bar.finish_and_clear();
            eprintln!(
                "rendered the built-in flight (seed {}): {} frame sets in {:.1} s",
                args.seed,
                frames.len(),
                t0.elapsed().as_secs_f64()
            );
            let n = frames.len() as u64;
            let rig = rendered.renderer().rig().clone();
            run_source(args, &cfg, &rig, None, MemorySource::new(frames), n)?
        }
    };
    if let Some(p) = &args.tum_gt {
        if report.ground_truth.is_empty() {
            return Err(format!("--tum-gt {}: the source has no ground truth", p.display()).into());
        }
        write_tum_file(
            p,
            report
                .ground_truth
                .iter()
                .map(|g| (g.timestamp_ns, &g.t_world_rig)),
        )
        .map_err(|e| format!("{}: cannot write: {e}", p.display()))?;
    }
    if let Some(p) = &args.plot {
        super::plot::write_svg(p, &report)
            .map_err(|e| format!("{}: cannot write the plot: {e}", p.display()))?;
    }
    print!("{}", summary(&report, args.realtime));
    if args.bag.is_some() {
        println!("skipped frame sets (damaged bag): {skipped_frames}");
    }
    if args.json {
        let mut json = report.to_json();
        json["skipped_frames"] = skipped_frames.into();
        println!("{json}");
    }
    Ok(report)
}

/// `--strict` refuses a damaged bag; otherwise it is salvaged.
pub(crate) fn recovery(strict: bool) -> Recovery {
    if strict {
        Recovery::Strict
    } else {
        Recovery::Salvage
    }
}

fn run_source(
    args: &ReplayArgs,
    cfg: &Config,
    rig: &Rig,
    imu: Option<crate::rig_file::ImuMount>,
    source: impl FrameSource,
    frames_hint: u64,
) -> Result<ReplayReport, CliError> {
    let mode = if args.realtime {
        Mode::Realtime
    } else {
        Mode::Offline
    };
    // The rig axis along the mount's body z (down when level).
    let r = &cfg.publish.mavlink.rotation_body_rig;
    let down_rig = nalgebra::Vector3::new(r[2][0], r[2][1], r[2][2]);
    let builder = PipelineBuilder::from_config(cfg, rig)
        .mode(mode)
        .pace_source(args.realtime)
        .imu(imu)
        .gravity_down_rig(down_rig);
    let mut tum = match &args.tum {
        Some(p) => Some(
            TumFileSink::create(p).map_err(|e| format!("{}: cannot create: {e}", p.display()))?,
        ),
        None => None,
    };
    // Before the publishers open, so that their warnings (an iceoryx2
    // service taken with other settings, a degraded publisher) are seen.
    if args.realtime {
        crate::service::logging::init("info");
    } else if args.ipc || args.mavlink.is_some() {
        crate::service::logging::init("warn");
    }
    let (mut publishers, ipc_status) =
        crate::publish::sinks_with_status(&cfg.publish, args.mavlink.as_deref(), args.ipc)?;
    let bar = progress_bar(frames_hint, "replay");
    let mut progress = ProgressSink(bar.clone());
    let mut sinks: Vec<&mut (dyn PoseSink + Send)> = vec![&mut progress];
    if let Some(t) = tum.as_mut() {
        sinks.push(t);
    }
    for p in publishers.iter_mut() {
        sinks.push(p.as_mut());
    }
    let result: Result<ReplayReport, CliError> = if args.realtime {
        match crate::service::Service::builder().pipeline(builder).build() {
            Ok(mut service) => {
                service.watch_ipc(ipc_status);
                service.run(source, &mut sinks).map_err(Into::into)
            }
            Err(e) => Err(e.into()),
        }
    } else {
        builder
            .build()
            .and_then(|mut p| p.run(source, &mut sinks))
            .map_err(Into::into)
    };
    bar.finish_and_clear();
    result
}

/// The human summary printed before the JSON line.
pub fn summary(r: &ReplayReport, realtime: bool) -> String {
    let mut s = String::new();
    s.push_str(&format!(
        "frame sets: {} read, {} published, {} dropped, {} resets, {} keyframes\n",
        r.frames, r.published, r.dropped, r.resets, r.odometry.keyframes
    ));
    s.push_str(&format!(
        "rate: {:.0} frame sets/s ({:.2} s wall)\n",
        r.frame_sets_per_s, r.wall_s
    ));
    s.push_str(&format!(
        "latency ({}): p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms\n",
        if realtime {
            "frame-set timestamp to publication"
        } else {
            "processing per frame set"
        },
        r.latency_ms.p50,
        r.latency_ms.p99,
        r.latency_ms.max
    ));
    if let Some(b) = &r.ba {
        s.push_str(&format!(
            "bundle adjustment: {} solves applied of {} handed over ({} rejected, {} window restarts, \
             {} keyframes coalesced), \
             mean solve {:.1} ms; last: {} points, rms {:.2} -> {:.2} px, {} outliers; \
             {} frame sets refined; trajectory units per metre of the camera offsets {:.4}\n",
            b.applied,
            b.submitted,
            b.rejected,
            b.restarts,
            b.coalesced,
            b.total_solve_ms / (b.applied.max(1) as f64),
            b.last.points,
            b.last.initial_rms_px,
            b.last.final_rms_px,
            b.last.outliers,
            r.odometry.refined,
            b.offset_scale
        ));
    }
    let m = &r.metric;
    s.push_str(&format!(
        "metric scale: {} ({} of {} windows fused, {} without enough rotation, {} rejected, \
         {} restarts, {} corrections, lost {} times); {:.4} units per metre, sigma {:.2} %\n",
        if r.metric_known { "known" } else { "NOT known" },
        m.fused,
        m.windows,
        m.ungated,
        m.rejected,
        m.restarts,
        m.corrections,
        m.lost,
        r.units_per_m,
        100.0 * r.scale_sigma
    ));
    match r.path_length_m {
        Some(len) => s.push_str(&format!(
            "accuracy vs ground truth (after a 7-DoF similarity alignment): ATE {} m RMSE = {} % \
             of the {len:.2} m path, RPE {} deg/m\n",
            opt(r.ate_rmse_m, 4),
            opt(r.ate_percent, 3),
            opt(r.rpe_rot_deg_per_m, 3)
        )),
        None => s.push_str("accuracy: no ground truth in the source\n"),
    }
    if r.path_length_m.is_some() {
        s.push_str(&format!(
            "metric accuracy (rigid 6-DoF alignment, no scale): ATE {} % of the path; \
             scale error {} % (median over 10-s segments)\n",
            opt(r.ate_se3_percent, 3),
            opt(r.scale_error_percent, 2)
        ));
    }
    s.push_str(&format!(
        "flagged frame sets (scale unobserved or degraded): {} of {}\n",
        r.flagged_frames, r.published
    ));
    s.push_str(&format!(
        "tracking: {} of the features kept frame to frame; IMU {}\n",
        r.track_survival
            .map_or("-".to_string(), |v| format!("{:.1} %", 100.0 * v)),
        if r.imu { "used" } else { "not used" }
    ));
    let st = &r.stage_ms;
    s.push_str(&format!(
        "stages per frame set, p50 / p99 ms (wall, CPU): read {:.1} / {:.1}; \
         tracking {:.1} / {:.1}, {:.1} / {:.1}; estimation {:.1} / {:.1}, {:.1} / {:.1}\n",
        st.read.p50,
        st.read.p99,
        st.tracking.p50,
        st.tracking.p99,
        st.tracking_cpu.p50,
        st.tracking_cpu.p99,
        st.estimation.p50,
        st.estimation.p99,
        st.estimation_cpu.p50,
        st.estimation_cpu.p99
    ));
    if let Some(g) = &r.scale_segments {
        s.push_str(&format!(
            "10-s segments: {} of {} with the scale within 5 %, {} flagged, {} unflagged outside 5 %\n",
            g.within_5_percent, g.count, g.flagged, g.unflagged_outside_5_percent
        ));
    }
    if let Some(n) = &r.nees_position {
        s.push_str(&format!(
            "position NEES (published covariance vs true error, no alignment): mean {:.2}, \
             {:.1} % of {} frame sets inside the 95 % bound; mean {:.2} over the {} unflagged\n",
            n.mean,
            100.0 * n.within_95,
            n.frames,
            n.unflagged_mean,
            n.unflagged_frames
        ));
    }
    s
}
