//! `spherevo run --config FILE`: the daemon. The configured V4L2 cameras
//! ([`CameraSource`], assembled by `[trigger]`) feed the pipeline in
//! realtime mode (late work is dropped, never queued) under the service
//! ([`crate::service`]: thread pinning/priorities, health lines, systemd
//! READY/WATCHDOG/STOPPING, SIGTERM/SIGINT); poses go to the sinks.
//!
//! Publishers: the iceoryx2 service `spherevo/pose` and MAVLink to the
//! autopilot, as `[publish.ipc]` and `[publish.mavlink]` configure them
//! ([`crate::publish::sinks`], the same ones `replay --ipc --mavlink` uses).
//!
//! The autopilot's IMU (`[publish.mavlink.imu]`, on by default) comes over
//! the same MAVLink link: its samples, mapped onto `CLOCK_MONOTONIC` by
//! TIMESYNC, fill each frame set's `imu` ([`ImuFillSource`]); the health
//! line says `imu=ok|absent|stale|off`. Without it the run is as before.
//!
//! Other sinks: `--tum FILE` (TUM trajectory) and `--pose-log FILE` (one CSV line
//! per pose: time, sequence, status bits, cameras used, inliers, position;
//! what the field log and the HIL checks read).
//!
//! Stops cleanly on SIGTERM/SIGINT (or after `--duration`): the service
//! sets the pipeline's stop flag, a watcher forwards it to the cameras
//! (whose source may be waiting for frames), the camera threads close
//! their devices within one poll slice, the sinks are flushed, and a
//! summary (with `--json`, one JSON object as the last stdout line) is
//! printed.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use clap::Args;

use super::CliError;
use crate::camera::{CameraSource, CaptureOptions};
use crate::config::{Config, Rig};
use crate::pipeline::{
    Mode, PipelineBuilder, PoseEstimate, PoseSink, PoseStatus, SinkError, TumFileSink,
};
use crate::publish::ImuFillSource;
use crate::service::Service;
use crate::stream::monotonic_ns;

#[derive(Args, Debug, Clone)]
pub struct RunArgs {
    /// Service configuration (`config/spherevo.toml`).
    #[arg(long)]
    pub config: PathBuf,
    /// Write the estimated trajectory (TUM format).
    #[arg(long)]
    pub tum: Option<PathBuf>,
    /// Write one CSV line per pose (time, status, cameras used, position).
    #[arg(long)]
    pub pose_log: Option<PathBuf>,
    /// Stop after this many seconds.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Print a JSON summary as the last line of stdout.
    #[arg(long)]
    pub json: bool,
}

/// `--pose-log`: `timestamp_ns,sequence,status,cameras_used,inliers,reset_counter,x,y,z`.
pub struct PoseLogSink {
    out: BufWriter<File>,
}

impl PoseLogSink {
    pub fn create(path: &std::path::Path) -> std::io::Result<Self> {
        let mut out = BufWriter::new(File::create(path)?);
        writeln!(
            out,
            "timestamp_ns,sequence,status,cameras_used,inliers,reset_counter,x,y,z"
        )?;
        Ok(Self { out })
    }
}

impl PoseSink for PoseLogSink {
    fn publish(&mut self, p: &PoseEstimate) -> Result<(), SinkError> {
        let t = p.t_world_rig.translation.vector;
        writeln!(
            self.out,
            "{},{},{},{},{},{},{:.6},{:.6},{:.6}",
            p.timestamp_ns,
            p.sequence,
            p.status.bits(),
            p.cameras_used,
            p.inliers,
            p.reset_counter,
            t.x,
            t.y,
            t.z
        )?;
        // Small and line-oriented: flushed per pose so a killed run keeps it.
        self.out.flush()?;
        Ok(())
    }

    fn finish(&mut self) -> Result<(), SinkError> {
        Ok(self.out.flush()?)
    }
}

/// Counts poses by status (the summary).
#[derive(Default)]
struct StatusCounter {
    ok: u64,
    degraded: u64,
    lost: u64,
    /// Poses without a known metric scale (no position went to MAVLink).
    scale_unobserved: u64,
}

impl PoseSink for StatusCounter {
    fn publish(&mut self, p: &PoseEstimate) -> Result<(), SinkError> {
        if p.status.contains(PoseStatus::LOST) {
            self.lost += 1;
        } else if p.status.contains(PoseStatus::DEGRADED) {
            self.degraded += 1;
        } else {
            self.ok += 1;
        }
        if p.status.contains(PoseStatus::SCALE_UNOBSERVED) {
            self.scale_unobserved += 1;
        }
        Ok(())
    }
}

pub fn run(args: &RunArgs) -> Result<serde_json::Value, CliError> {
    let cfg = Config::load(&args.config)?;
    let rig = Rig::from_cameras(&cfg.cameras);
    crate::service::logging::init("info");
    // The rig axis along the mount's body z (down when level), as in replay.
    let r = &cfg.publish.mavlink.rotation_body_rig;
    let down_rig = nalgebra::Vector3::new(r[2][0], r[2][1], r[2][2]);
    let builder = PipelineBuilder::from_config(&cfg, &rig)
        .mode(Mode::Realtime)
        .record_trajectory(false)
        .monotonic_clock(monotonic_ns)
        .imu(cfg.imu)
        .gravity_down_rig(down_rig);
    let mut service = Service::builder().pipeline(builder).build()?;
    let mut tum = match &args.tum {
        Some(p) => Some(TumFileSink::create(p).map_err(|e| format!("{}: {e}", p.display()))?),
        None => None,
    };
    let mut pose_log = match &args.pose_log {
        Some(p) => Some(PoseLogSink::create(p).map_err(|e| format!("{}: {e}", p.display()))?),
        None => None,
    };
    let mut counter = StatusCounter::default();
    let source = CameraSource::start(
        &cfg.cameras,
        &cfg.trigger,
        CaptureOptions::from_trigger(&cfg.trigger),
    )
    .map_err(|e| format!("{}: {e}", args.config.display()))?;

    // The service stops the pipeline (signals); the camera source may be
    // waiting for frames, so a watcher forwards the stop to it, and ends
    // the run after `--duration`.
    let done = Arc::new(AtomicBool::new(false));
    let watcher = {
        let done = done.clone();
        let (p_stop, s_stop) = (service.stop_handle(), source.stop_handle());
        let end = args
            .duration
            .map(|d| Instant::now() + Duration::from_secs_f64(d.max(0.0)));
        std::thread::spawn(move || {
            while !done.load(Ordering::Relaxed) {
                if end.is_some_and(|e| Instant::now() >= e) {
                    p_stop.store(true, Ordering::SeqCst);
                }
                if p_stop.load(Ordering::SeqCst) {
                    s_stop.store(true, Ordering::SeqCst);
                    return;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
        })
    };
    tracing::info!(
        cameras = cfg.cameras.len(),
        trigger = ?cfg.trigger.mode,
        "spherevo run: starting"
    );
    let opened = crate::publish::publishers(&cfg.publish, None, false)
        .map_err(|e| format!("{}: {e}", args.config.display()))?;
    let mut publishers = opened.sinks;
    service.watch_ipc(opened.ipc);
    if let Some(st) = opened.imu_status.clone() {
        service.watch_imu(st);
    }
    let imu_status = opened.imu_status;
    let mut source = ImuFillSource::new(source, opened.imu);
    let started = Instant::now();
    let result = {
        let mut sinks: Vec<&mut (dyn PoseSink + Send)> = vec![&mut counter];
        if let Some(t) = tum.as_mut() {
            sinks.push(t);
        }
        if let Some(l) = pose_log.as_mut() {
            sinks.push(l);
        }
        for p in publishers.iter_mut() {
            sinks.push(p.as_mut());
        }
        service.run(&mut source, &mut sinks)
    };
    let stopping = Instant::now();
    let late_imu = source.receiver().map_or(0, |r| r.late());
    let mut source = source.into_inner();
    source.shutdown();
    done.store(true, Ordering::Relaxed);
    let _ = watcher.join();
    let report = result?;
    let cameras = source.camera_stats();
    let assembly = source.assembly_stats();
    let summary = serde_json::json!({
        "frame_sets": report.frames,
        "published": report.published,
        "ok": counter.ok,
        "degraded": counter.degraded,
        "lost": counter.lost,
        "scale_unobserved": counter.scale_unobserved,
        "dropped": report.dropped,
        "resets": report.resets,
        "wall_s": started.elapsed().as_secs_f64(),
        "shutdown_ms": stopping.elapsed().as_secs_f64() * 1e3,
        "latency_ms": {
            "p50": report.latency_ms.p50,
            "p99": report.latency_ms.p99,
            "max": report.latency_ms.max,
        },
        "assembly": {
            "complete": assembly.complete,
            "degraded": assembly.degraded,
            "dropped": assembly.dropped,
            "frames_discarded": assembly.frames_discarded,
        },
        "cameras": cameras.iter().map(|c| c.to_json()).collect::<Vec<_>>(),
        "imu": imu_status.as_ref().map(|s| serde_json::json!({
            "state": s.state().as_str(),
            "stats": s.stats(),
            "late": late_imu,
        })),
    });
    println!(
        "run: {} frame sets, {} poses ({} ok, {} degraded, {} lost), {} dropped, {} resets",
        report.frames,
        report.published,
        counter.ok,
        counter.degraded,
        counter.lost,
        report.dropped,
        report.resets
    );
    if args.json {
        println!("{summary}");
    }
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_config_is_an_error_naming_it() {
        let args = RunArgs {
            config: PathBuf::from("/nonexistent/spherevo.toml"),
            tum: None,
            pose_log: None,
            duration: Some(0.1),
            json: false,
        };
        let e = run(&args).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/spherevo.toml"), "{e}");
    }

    #[test]
    fn pose_log_writes_one_line_per_pose() {
        let path =
            std::env::temp_dir().join(format!("spherevo-poselog-{}.csv", std::process::id()));
        let mut s = PoseLogSink::create(&path).unwrap();
        let p = PoseEstimate {
            sequence: 7,
            timestamp_ns: 123,
            t_world_rig: nalgebra::Isometry3::translation(1.0, 2.0, 3.0),
            status: PoseStatus::OK | PoseStatus::DEGRADED,
            inliers: 50,
            cameras_used: 2,
            reset_counter: 0,
            covariance: [0.0; 21],
        };
        s.publish(&p).unwrap();
        s.finish().unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let _ = std::fs::remove_file(&path);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 2);
        assert_eq!(lines[1], "123,7,3,2,50,0,1.000000,2.000000,3.000000");
    }
}
