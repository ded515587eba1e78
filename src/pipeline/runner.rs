//! Threads, queues and the replay report. Each thread's work is a stage
//! type in `stages` (source, tracking, estimation, publish); [`Pipeline::run`]
//! builds them, starts their threads and gathers what they hand back.
//!
//! # Threads (all scoped: they borrow the [`Pipeline`]'s state, no globals)
//! - **driver** (the calling thread): pulls frame sets from the source,
//!   announces each to the estimation stage (`Announce`), hands image `k` to
//!   tracking worker `k`, returns recycled images to the source, paces a
//!   replay if asked.
//! - **tracking worker k**: [`CameraFrontend::process`], sends the bearings
//!   (`Tracked`) to the estimation stage, the image back to the driver.
//! - **estimation**: assembles frame sets (a frame set is complete when
//!   every worker has reported it or a later one: a worker that skipped it
//!   in realtime mode never will), runs [`Odometry::process`], returns the
//!   feature buffers to their workers, sends the pose to the sink thread.
//! - **sink**: publishes to every [`PoseSink`], measures latency, records
//!   the trajectory.
//!
//! # Queues and drops
//! Every queue is a bounded crossbeam channel. **Offline**: sends block
//! (back-pressure), every frame set is processed and published in order.
//! **Realtime**: a tracking queue holds one waiting image; a new image
//! displaces the waiting one (the oldest work), counted in
//! `dropped_tracking` (the tracker then tracks over two frame intervals,
//! which the keyframe-based estimation does not mind). When several frame
//! sets are complete at once, the estimation stage processes only the newest
//! (`dropped_estimation`); a full sink queue loses its oldest pose
//! (`dropped_publish`). Latency therefore never piles up in a queue. Each
//! stage's time per frame set is compared with its `[threads]` budget
//! (`over_budget_*`).
//!
//! # Keeping work off the critical path (realtime)
//! The latency's critical path is the slowest camera's tracking plus the
//! estimation. A paced source reads (decodes) the next frame set only once
//! the trackers gave the last images back or half a frame interval passed,
//! so decoding does not take a core from them. The bundle-adjustment thread
//! (a solve is 100-250 ms of CPU) keeps the pipeline's priority: niced, it
//! cut the V2_03 flight's realtime p99 from 18.8 to 16.9 ms on an idle
//! machine, but under saturation (a slow guest, a loaded companion) a niced
//! solver starves and the metric scale is late; `[threads]` can give the
//! tracking threads a real-time priority instead. `stage_ms` in the report shows each stage's wall and CPU
//! time per frame set; wall above CPU is waiting for a core.
//!
//! # Latency
//! Offline: the processing latency of a frame set, excluding queueing: its
//! slowest camera's tracking time plus its estimation and publishing time
//! (the critical path on an idle machine). Realtime:
//! from the frame set's timestamp to publication when a monotonic clock in
//! the timestamps' time base is given ([`PipelineBuilder::monotonic_clock`]),
//! else from the frame set's arrival from the source.
//!
//! # Hooks for a service (`crate::service`)
//! - [`PipelineBuilder::on_thread_start`]: called first in every stage
//!   thread (CPU pinning, real-time priority).
//! - [`PipelineBuilder::on_pose`]: called by the publish thread after every
//!   pose went to all sinks, with its latency as the report measures it
//!   (health lines, the systemd watchdog).
//! - [`Pipeline::live_counters`]: the drop and budget counters while a run
//!   is going on.
//!
//! A late stage (over its budget, or displacing work) is also logged: one
//! `tracing` warning per stage and second at most, with the stage's totals.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, Receiver, Sender};
use nalgebra::{Isometry3, Matrix3, Vector3};
use serde_json::{json, Value};

use super::bundle::{BaConfig, BaJob, BaStats, BaWorker};
use super::eval::{
    ate, ate_se3, nees_position, path_length, rpe_rot_deg_per_m, scale_error_percent,
    scale_segments, Nees, ScaleSegments,
};
use super::frontend::CameraFrontend;
use super::gyro::GyroIntegrator;
use super::metric_scale::MetricStats;
use super::odometry::{Odometry, OdometryStats};
use super::options::PipelineOptions;
use super::{FrameSource, PipelineError, PoseEstimate, PoseSink, PoseStatus, MAX_CAMERAS};
use crate::geometry::rig::Rig;
use crate::rig_file::ImuMount;

#[path = "stages.rs"]
mod stages;
use stages::{
    channels, Budgets, EstimationStage, PublishStage, SinkOutcome, SourceStage, StageTimes,
    TrackingStage,
};

/// How the pipeline treats time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Mode {
    /// Every frame set, back-pressure on the source.
    #[default]
    Offline,
    /// Never queue: late work is dropped and counted.
    Realtime,
}

/// A pipeline thread, as passed to [`PipelineBuilder::on_thread_start`]
/// (to pin CPUs or set real-time priorities).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    Tracking(usize),
    Estimation,
    Publish,
    /// The bundle-adjustment solver (`[estimator.ba]`).
    BundleAdjustment,
}

/// A pose of a trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimedPose {
    pub sequence: u64,
    pub timestamp_ns: u64,
    pub t_world_rig: Isometry3<f64>,
    pub status: PoseStatus,
    /// The published position covariance (m^2; zero for the ground truth).
    pub cov_position: Matrix3<f64>,
}

/// Latency percentiles, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LatencyMs {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

/// Percentiles of each stage's time per frame set, over the same frame sets
/// as the latency: the slowest camera's tracking and the estimation, wall
/// time and the thread's CPU time (wall above CPU: waiting for a core).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StageMs {
    /// Reading the frame set from the source (not part of the latency).
    pub read: LatencyMs,
    pub tracking: LatencyMs,
    pub tracking_cpu: LatencyMs,
    pub estimation: LatencyMs,
    pub estimation_cpu: LatencyMs,
}

impl StageMs {
    fn from_times(times: &[StageTimes]) -> Self {
        let ms = |f: fn(&StageTimes) -> std::time::Duration| {
            percentiles(times.iter().map(|t| f(t).as_secs_f64() * 1e3).collect())
        };
        Self {
            read: ms(|t| t.read),
            tracking: ms(|t| t.track_wall),
            tracking_cpu: ms(|t| t.track_cpu),
            estimation: ms(|t| t.estimate_wall),
            estimation_cpu: ms(|t| t.estimate_cpu),
        }
    }

    pub fn to_json(&self) -> Value {
        let p = |l: &LatencyMs| json!({"p50": l.p50, "p99": l.p99, "max": l.max});
        json!({
            "read": p(&self.read),
            "tracking": p(&self.tracking),
            "tracking_cpu": p(&self.tracking_cpu),
            "estimation": p(&self.estimation),
            "estimation_cpu": p(&self.estimation_cpu),
        })
    }
}

/// Drop and budget counters of the stages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StageCounters {
    /// Camera images displaced from a tracking queue (realtime).
    pub dropped_tracking: u64,
    /// Complete frame sets skipped by the estimation stage (realtime).
    pub dropped_estimation: u64,
    /// Poses displaced from the sink queue (realtime).
    pub dropped_publish: u64,
    pub over_budget_tracking: u64,
    pub over_budget_estimation: u64,
    pub over_budget_publish: u64,
    /// Failed `publish` calls (realtime mode continues after them).
    pub sink_errors: u64,
}

/// What a run produced (the replay JSON of `docs/contracts.md` plus the trajectories).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ReplayReport {
    /// Frame sets read from the source.
    pub frames: u64,
    /// Poses published.
    pub published: u64,
    /// Published poses per second of wall time of the run.
    pub frame_sets_per_s: f64,
    pub wall_s: f64,
    /// Ground-truth path length (None without ground truth).
    pub path_length_m: Option<f64>,
    pub ate_rmse_m: Option<f64>,
    pub ate_percent: Option<f64>,
    pub rpe_rot_deg_per_m: Option<f64>,
    /// Similarity scale of the ATE alignment (true metres per estimated one).
    pub ate_scale: Option<f64>,
    /// ATE after a rigid 6-DoF alignment (no scale), percent of the path.
    pub ate_se3_percent: Option<f64>,
    /// Median over 10-s segments of |estimated / true length - 1|, percent.
    pub scale_error_percent: Option<f64>,
    /// Poses published with the SCALE_UNOBSERVED or DEGRADED bit.
    pub flagged_frames: u64,
    pub resets: u32,
    /// Frame sets read but not published.
    pub dropped: u64,
    pub latency_ms: LatencyMs,
    /// Where the latency went, per stage (`StageMs`).
    pub stage_ms: StageMs,
    /// The per-segment scale check (`eval` module doc); None without ground truth.
    pub scale_segments: Option<ScaleSegments>,
    /// NEES of the published position covariance (`eval` module doc).
    pub nees_position: Option<Nees>,
    pub counters: StageCounters,
    pub odometry: OdometryStats,
    /// Bundle-adjustment counters (None: disabled).
    pub ba: Option<BaStats>,
    /// The metric scale's fusion (`metric_scale` module doc) at the end.
    pub metric: MetricStats,
    pub metric_known: bool,
    /// Trajectory units per metre in use at the end, and its relative sigma.
    pub units_per_m: f64,
    pub scale_sigma: f64,
    /// The IMU was used (a mount was given and samples arrived).
    pub imu: bool,
    /// Mean over cameras and frames of the fraction of tracked features
    /// kept from one frame to the next (None before two frames).
    pub track_survival: Option<f64>,
    /// Published poses (if recorded).
    pub estimated: Vec<TimedPose>,
    /// Ground truth of every frame set read, relative to the first one.
    pub ground_truth: Vec<TimedPose>,
}

impl ReplayReport {
    /// The replay JSON object of `docs/contracts.md`.
    pub fn to_json(&self) -> Value {
        json!({
            "frames": self.frames,
            "frame_sets_per_s": self.frame_sets_per_s,
            "path_length_m": self.path_length_m,
            "ate_rmse_m": self.ate_rmse_m,
            "ate_percent": self.ate_percent,
            "ate_se3_percent": self.ate_se3_percent,
            "scale_error_percent": self.scale_error_percent,
            "rpe_rot_deg_per_m": self.rpe_rot_deg_per_m,
            "resets": self.resets,
            "dropped": self.dropped,
            "flagged_frames": self.flagged_frames,
            "imu": self.imu,
            "track_survival": self.track_survival,
            "latency_ms": {
                "p50": self.latency_ms.p50,
                "p99": self.latency_ms.p99,
                "max": self.latency_ms.max,
            },
            "stage_ms": self.stage_ms.to_json(),
            "scale_segments": self.scale_segments.map(|s| s.to_json()),
            "nees_position": self.nees_position.map(|n| n.to_json()),
        })
    }

    /// Fills the ground-truth metrics from `estimated` and `ground_truth`
    /// (matched by sequence).
    pub fn evaluate(&mut self) {
        let (mut est, mut gt, mut ts) = (Vec::new(), Vec::new(), Vec::new());
        let (mut cov, mut flagged) = (Vec::new(), Vec::new());
        let mut j = 0;
        let first = super::eval::first_metric(self.estimated.iter().map(|e| e.status));
        for e in &self.estimated[first..] {
            while j < self.ground_truth.len() && self.ground_truth[j].sequence < e.sequence {
                j += 1;
            }
            if j < self.ground_truth.len() && self.ground_truth[j].sequence == e.sequence {
                est.push(e.t_world_rig);
                gt.push(self.ground_truth[j].t_world_rig);
                ts.push(e.timestamp_ns);
                cov.push(e.cov_position);
                flagged.push(
                    e.status.contains(PoseStatus::SCALE_UNOBSERVED)
                        || e.status.contains(PoseStatus::DEGRADED),
                );
            }
        }
        if gt.len() < 3 {
            return;
        }
        let len = path_length(&gt);
        self.path_length_m = Some(len);
        if let Some(a) = ate(&est, &gt) {
            self.ate_rmse_m = Some(a.rmse_m);
            self.ate_scale = Some(a.scale);
            self.ate_percent = (len > 0.0).then(|| 100.0 * a.rmse_m / len);
        }
        self.ate_se3_percent = ate_se3(&est, &gt)
            .filter(|_| len > 0.0)
            .map(|rmse| 100.0 * rmse / len);
        self.scale_error_percent = scale_error_percent(&ts, &est, &gt);
        self.rpe_rot_deg_per_m = rpe_rot_deg_per_m(&est, &gt, 1.0);
        self.scale_segments = scale_segments(&ts, &est, &gt, &flagged);
        self.nees_position = nees_position(&est, &cov, &gt, &flagged);
    }
}

/// Builds a [`Pipeline`].
pub struct PipelineBuilder {
    rig: Rig,
    opts: PipelineOptions,
    mode: Mode,
    pace: bool,
    record: bool,
    clock_ns: Option<fn() -> u64>,
    hook: Option<Box<dyn Fn(Stage) + Send + Sync>>,
    pose_hook: Option<Box<PoseHook>>,
    /// Where the IMU sits (`[imu]` of the rig file); None: samples ignored.
    imu: Option<ImuMount>,
    /// The rig axis that is down when the vehicle is level (gravity
    /// alignment, `gyro` module doc).
    down_rig: Vector3<f64>,
}

/// See [`PipelineBuilder::on_pose`].
type PoseHook = dyn FnMut(&PoseEstimate, f64) + Send;

impl PipelineBuilder {
    pub fn new(rig: Rig, opts: PipelineOptions) -> Self {
        Self {
            rig,
            opts,
            mode: Mode::Offline,
            pace: false,
            record: true,
            clock_ns: None,
            hook: None,
            pose_hook: None,
            imu: None,
            down_rig: Vector3::y(),
        }
    }

    /// Uses the frame sets' IMU samples with this mount (`[imu]` of the rig
    /// file): gyro-predicted tracking, a gyro rotation prior, the bias from
    /// vision, gravity alignment. `None` (the default): the samples are
    /// ignored and everything is as without an IMU.
    pub fn imu(mut self, mount: Option<ImuMount>) -> Self {
        self.imu = mount;
        self
    }

    /// The rig axis that points down when the vehicle is level (default
    /// `+y`: camera 0's y, the default `[publish.mavlink]` mount's body z).
    /// With the IMU, the world is rotated at start so that gravity lies
    /// along this axis (`crate::publish::rig_pose` module doc).
    pub fn gravity_down_rig(mut self, down_rig: Vector3<f64>) -> Self {
        if down_rig.iter().all(|v| v.is_finite()) && down_rig.norm() > 1e-9 {
            self.down_rig = down_rig.normalize();
        }
        self
    }

    /// The options of a service configuration (`&config::Config` converts
    /// into [`PipelineOptions`]).
    pub fn from_config(cfg: impl Into<PipelineOptions>, rig: &Rig) -> Self {
        Self::new(rig.clone(), cfg.into())
    }

    /// The options the pipeline will run with.
    pub fn options(&self) -> &PipelineOptions {
        &self.opts
    }

    pub fn mode(mut self, mode: Mode) -> Self {
        self.mode = mode;
        self
    }

    /// Sleep so that frame sets enter at the pace of their timestamps
    /// (`replay --realtime`).
    pub fn pace_source(mut self, pace: bool) -> Self {
        self.pace = pace;
        self
    }

    /// Keep every published pose and the ground truth for the report
    /// (default on; off for the long-running service).
    pub fn record_trajectory(mut self, record: bool) -> Self {
        self.record = record;
        self
    }

    /// A clock in the time base of the frame sets' timestamps
    /// (CLOCK_MONOTONIC for live cameras), for realtime latency.
    pub fn monotonic_clock(mut self, clock_ns: fn() -> u64) -> Self {
        self.clock_ns = Some(clock_ns);
        self
    }

    /// Called at the start of every pipeline thread.
    pub fn on_thread_start(mut self, hook: impl Fn(Stage) + Send + Sync + 'static) -> Self {
        self.hook = Some(Box::new(hook));
        self
    }

    /// Called by the publish thread after every pose went to all sinks, with
    /// the pose's latency in milliseconds (as the report measures it). Keep
    /// it short: it runs on the publish path.
    pub fn on_pose(mut self, hook: impl FnMut(&PoseEstimate, f64) + Send + 'static) -> Self {
        self.pose_hook = Some(Box::new(hook));
        self
    }

    pub fn build(self) -> Result<Pipeline, PipelineError> {
        self.opts
            .validate()
            .map_err(|(k, m)| PipelineError::Config(format!("key `{k}`: {m}")))?;
        if self.rig.cameras.is_empty() || self.rig.cameras.len() > MAX_CAMERAS {
            return Err(PipelineError::Config(format!(
                "expected 1..={MAX_CAMERAS} cameras, got {}",
                self.rig.cameras.len()
            )));
        }
        let topts = self.opts.tracker.tracker_options();
        let frontends = self
            .rig
            .cameras
            .iter()
            .enumerate()
            .map(|(k, c)| {
                CameraFrontend::new(k, c, topts)
                    .map_err(|source| PipelineError::Tracker { camera: k, source })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut odometry = Odometry::new(&self.opts, &self.rig);
        if let Some(m) = &self.imu {
            odometry.set_imu(m, self.down_rig);
        }
        Ok(Pipeline {
            frontends,
            odometry,
            stop: Arc::new(AtomicBool::new(false)),
            counters: Arc::default(),
            b: self,
        })
    }
}

/// The built pipeline: trackers and estimator, reusable across runs (each
/// run starts a new trajectory).
pub struct Pipeline {
    b: PipelineBuilder,
    frontends: Vec<CameraFrontend>,
    odometry: Odometry,
    stop: Arc<AtomicBool>,
    counters: Arc<Counters>,
}

#[derive(Default)]
struct Counters {
    dropped_tracking: AtomicU64,
    dropped_estimation: AtomicU64,
    dropped_publish: AtomicU64,
    over_tracking: AtomicU64,
    over_estimation: AtomicU64,
    over_publish: AtomicU64,
    sink_errors: AtomicU64,
    /// Time base of `warned_ms` (first warning of the pipeline).
    epoch: std::sync::OnceLock<Instant>,
    /// Per stage (tracking, estimation, publish): milliseconds after `epoch`
    /// of the last warning, +1 (0: never warned).
    warned_ms: [AtomicU64; 3],
}

/// A stage that was late, for [`Counters::warn_late`].
#[derive(Debug, Clone, Copy)]
enum Late {
    Tracking,
    Estimation,
    Publish,
}

/// Live view of a running pipeline's counters ([`Pipeline::live_counters`]).
#[derive(Clone)]
pub struct LiveCounters(Arc<Counters>);

impl LiveCounters {
    /// The counters of the current (or last) run so far.
    pub fn snapshot(&self) -> StageCounters {
        self.0.snapshot()
    }
}

impl std::fmt::Debug for LiveCounters {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.snapshot().fmt(f)
    }
}

impl Counters {
    fn reset(&self) {
        for a in [
            &self.dropped_tracking,
            &self.dropped_estimation,
            &self.dropped_publish,
            &self.over_tracking,
            &self.over_estimation,
            &self.over_publish,
            &self.sink_errors,
        ] {
            a.store(0, Ordering::Relaxed);
        }
    }

    /// Logs a late stage (over budget, or work dropped): at most one warning
    /// per stage and second, carrying the stage's totals so far.
    fn warn_late(&self, stage: Late, busy: Option<Duration>, budget: Duration) {
        let now_ms = self.epoch.get_or_init(Instant::now).elapsed().as_millis() as u64 + 1;
        let last = &self.warned_ms[stage as usize];
        let prev = last.load(Ordering::Relaxed);
        if prev != 0 && now_ms < prev + 1000 {
            return;
        }
        if last
            .compare_exchange(prev, now_ms, Ordering::Relaxed, Ordering::Relaxed)
            .is_err()
        {
            return;
        }
        let c = self.snapshot();
        let (dropped, over_budget) = match stage {
            Late::Tracking => (c.dropped_tracking, c.over_budget_tracking),
            Late::Estimation => (c.dropped_estimation, c.over_budget_estimation),
            Late::Publish => (c.dropped_publish, c.over_budget_publish),
        };
        tracing::warn!(
            stage = ?stage,
            busy_ms = busy.map(|b| b.as_secs_f64() * 1e3),
            budget_ms = budget.as_secs_f64() * 1e3,
            dropped,
            over_budget,
            "stage late: over its budget or displacing its oldest work (totals of this run)"
        );
    }

    fn snapshot(&self) -> StageCounters {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        StageCounters {
            dropped_tracking: g(&self.dropped_tracking),
            dropped_estimation: g(&self.dropped_estimation),
            dropped_publish: g(&self.dropped_publish),
            over_budget_tracking: g(&self.over_tracking),
            over_budget_estimation: g(&self.over_estimation),
            over_budget_publish: g(&self.over_publish),
            sink_errors: g(&self.sink_errors),
        }
    }
}

impl Pipeline {
    /// A flag that stops a running pipeline (from a signal handler thread).
    pub fn stop_handle(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.stop)
    }

    pub fn options(&self) -> &PipelineOptions {
        &self.b.opts
    }

    /// Replaces the [`PipelineBuilder::on_pose`] hook (a hook that needs
    /// [`Pipeline::live_counters`] is made after the build).
    pub fn set_pose_hook(&mut self, hook: impl FnMut(&PoseEstimate, f64) + Send + 'static) {
        self.b.pose_hook = Some(Box::new(hook));
    }

    /// The drop and budget counters, readable from another thread while
    /// [`Pipeline::run`] goes on (reset at the start of every run).
    pub fn live_counters(&self) -> LiveCounters {
        LiveCounters(Arc::clone(&self.counters))
    }

    /// Runs until the source ends, fails, or the stop flag is set: one
    /// thread per stage (`stages`), the driver on this one.
    pub fn run<S: FrameSource>(
        &mut self,
        mut source: S,
        sinks: &mut [&mut (dyn PoseSink + Send)],
    ) -> Result<ReplayReport, PipelineError> {
        self.stop.store(false, Ordering::SeqCst);
        self.odometry.restart();
        for f in &mut self.frontends {
            f.reset();
        }
        let n_cams = self.frontends.len();
        let realtime = self.b.mode == Mode::Realtime;
        let t = &self.b.opts.threads;
        let depth = if realtime { 1 } else { t.queue_depth as usize };
        let ms = |v: f64| Duration::try_from_secs_f64(v * 1e-3).unwrap_or(Duration::MAX);
        let budgets = Budgets {
            tracking: ms(t.tracking_budget_ms),
            estimation: ms(t.estimation_budget_ms),
            publish: ms(t.publish_budget_ms),
        };
        let max_features = self
            .frontends
            .iter()
            .map(|f| f.max_features())
            .max()
            .unwrap_or(0);
        let counters: &Counters = &self.counters;
        counters.reset();
        let hook = self.b.hook.as_deref();
        let on_start = |stage: Stage| {
            if let Some(h) = hook {
                h(stage);
            }
        };
        let stop = &*self.stop;
        let (driver, workers, estimation_ends, sink_rx) =
            channels(n_cams, depth, realtime, max_features);
        let mut source_stage = SourceStage::new(
            realtime,
            self.b.pace,
            self.b.record,
            budgets.tracking,
            counters,
        );
        source_stage.gyro = self
            .b
            .imu
            .as_ref()
            .map(|m| GyroIntegrator::new(m.r_rig_imu(), m.time_offset_ms));
        let publish = PublishStage::new(
            realtime,
            self.b.record,
            self.b.clock_ns,
            budgets.publish,
            counters,
            stop,
            self.b.pose_hook.as_deref_mut(),
        );
        let ba_worker = connect_ba(
            &self.b.opts.estimator.ba,
            &self.b.rig,
            &mut self.odometry,
            realtime,
        );
        let mut estimation = EstimationStage::new(
            &mut self.odometry,
            n_cams,
            realtime,
            budgets,
            counters,
            stop,
        );
        let frontends = &mut self.frontends;

        let start = Instant::now();
        let outcome = std::thread::scope(|scope| {
            if let Some((mut worker, jobs, results)) = ba_worker {
                scope.spawn(move || {
                    on_start(Stage::BundleAdjustment);
                    worker.run(&jobs, &results);
                });
            }
            let workers: Vec<_> = frontends
                .iter_mut()
                .zip(workers)
                .enumerate()
                .map(|(k, (frontend, ends))| {
                    let mut stage = TrackingStage {
                        k,
                        frontend,
                        max_features,
                        budget: budgets.tracking,
                        counters,
                    };
                    scope.spawn(move || {
                        on_start(Stage::Tracking(k));
                        stage.run(ends);
                    })
                })
                .collect();
            let estimation = scope.spawn(move || {
                on_start(Stage::Estimation);
                estimation.run(estimation_ends);
            });
            let sink = scope.spawn(move || {
                on_start(Stage::Publish);
                publish.run(sinks, &sink_rx)
            });

            while !stop.load(Ordering::Relaxed) && source_stage.step(&mut source, &driver) {}
            let recycle_rx = driver.close();
            let mut panicked = None;
            for w in workers {
                if w.join().is_err() {
                    panicked = Some("tracking worker");
                }
            }
            if estimation.join().is_err() {
                panicked = Some("estimation");
            }
            let out = sink.join();
            while let Ok((k, img)) = recycle_rx.try_recv() {
                source.recycle(k, img);
            }
            match (out, panicked) {
                (Ok(o), None) => Ok(o),
                (Err(_), _) => Err(PipelineError::Thread("sink")),
                (_, Some(p)) => Err(PipelineError::Thread(p)),
            }
        });
        let wall_s = start.elapsed().as_secs_f64();
        let mut outcome = outcome?;
        let frames = source_stage.frames;
        if let Some(source) = source_stage.error {
            return Err(PipelineError::Source {
                after_frames: frames,
                source,
            });
        }
        if let Some((index, source)) = outcome.error.take() {
            if !realtime {
                return Err(PipelineError::Sink { index, source });
            }
        }
        Ok(self.report(frames, wall_s, outcome, source_stage.ground_truth))
    }

    /// The report of a run that read `frames` frame sets in `wall_s`,
    /// evaluated against `ground_truth`.
    fn report(
        &self,
        frames: u64,
        wall_s: f64,
        outcome: SinkOutcome,
        ground_truth: Vec<TimedPose>,
    ) -> ReplayReport {
        let mut report = ReplayReport {
            frames,
            published: outcome.published,
            frame_sets_per_s: if wall_s > 0.0 {
                outcome.published as f64 / wall_s
            } else {
                0.0
            },
            wall_s,
            // Re-initialisations of the odometry (the poses' reset_counter also
            // counts the one rescale to metres: `metric_scale` module doc).
            resets: self.odometry.reset_counter(),
            dropped: frames.saturating_sub(outcome.published),
            flagged_frames: outcome.flagged,
            stage_ms: StageMs::from_times(&outcome.stage_times),
            latency_ms: percentiles(outcome.latencies_ms),
            counters: self.counters.snapshot(),
            odometry: self.odometry.stats(),
            ba: self.odometry.ba_stats(),
            metric: self.odometry.metric_stats(),
            metric_known: self.odometry.metric().is_metric(),
            units_per_m: self.odometry.metric().units_per_m(),
            scale_sigma: self.odometry.metric().sigma_rel(),
            imu: self.odometry.imu_used(),
            track_survival: {
                let (sum, n) = self
                    .frontends
                    .iter()
                    .filter_map(|f| f.survival())
                    .fold((0.0, 0u64), |(s, n), (a, b)| (s + a, n + b));
                (n > 0).then(|| sum / n as f64)
            },
            estimated: outcome.estimated,
            ground_truth,
            ..ReplayReport::default()
        };
        report.evaluate();
        report
    }
}

/// Bundle adjustment on its own thread: one job in flight, one result
/// waiting (`bundle` module doc); it never blocks the estimation stage in
/// realtime mode and waits for the job in flight offline (reproducible).
/// The solver and its ends, when enabled.
fn connect_ba(
    cfg: &BaConfig,
    rig: &Rig,
    odometry: &mut Odometry,
    realtime: bool,
) -> Option<(BaWorker, Receiver<BaJob>, Sender<BaJob>)> {
    if !cfg.enabled {
        return None;
    }
    let window = odometry.bundle_adjustment()?;
    let (job_tx, job_rx) = bounded::<BaJob>(1);
    let (res_tx, res_rx) = bounded::<BaJob>(1);
    window.connect(job_tx, res_rx, !realtime);
    Some((BaWorker::new(cfg, rig), job_rx, res_tx))
}

/// p50, p99 and max of samples (nearest-rank).
fn percentiles(mut v: Vec<f64>) -> LatencyMs {
    if v.is_empty() {
        return LatencyMs::default();
    }
    v.sort_unstable_by(|a, b| a.total_cmp(b));
    let at = |q: f64| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
    LatencyMs {
        p50: at(0.5),
        p99: at(0.99),
        max: v[v.len() - 1],
    }
}

/// `replay`: the whole pipeline on a source in offline mode (every frame
/// set), with the configuration's options.
pub fn run_offline(
    cfg: impl Into<PipelineOptions>,
    rig: &Rig,
    source: impl FrameSource,
    sinks: &mut [&mut (dyn PoseSink + Send)],
) -> Result<ReplayReport, PipelineError> {
    PipelineBuilder::from_config(cfg, rig)
        .mode(Mode::Offline)
        .build()?
        .run(source, sinks)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::FrameSet;
    use crate::pipeline::SinkError;
    use crate::pipeline::VecSink;
    use crate::sim::sources::{MemorySource, RotatingSky};
    use crate::track::GrayImage;

    fn black_frames(rig: &Rig, n: usize) -> Vec<FrameSet> {
        (0..n)
            .map(|i| FrameSet {
                sequence: i as u64,
                timestamp_ns: i as u64 * 33_333_333,
                images: rig
                    .cameras
                    .iter()
                    .map(|c| GrayImage::new(c.model.width as usize, c.model.height as usize))
                    .collect(),
                ground_truth: Some(Isometry3::translation(0.0, 0.0, i as f64 * 0.04)),
                imu: Vec::new(),
            })
            .collect()
    }

    #[test]
    fn percentiles_nearest_rank() {
        let l = percentiles((1..=100).map(f64::from).collect());
        assert_eq!((l.p50, l.p99, l.max), (50.0, 99.0, 100.0));
        assert_eq!(percentiles(vec![]), LatencyMs::default());
    }

    #[test]
    fn black_frames_are_lost_not_a_panic() {
        let rig = Rig::builtin_uav();
        let mut sink = VecSink::default();
        let mut pipeline = PipelineBuilder::new(rig.clone(), PipelineOptions::default())
            .build()
            .unwrap();
        let src = MemorySource::new(black_frames(&rig, 12));
        let report = pipeline.run(src, &mut [&mut sink]).unwrap();
        assert_eq!(report.frames, 12);
        assert_eq!(report.published, 12);
        assert_eq!(report.dropped, 0);
        assert!(sink.finished);
        assert!(sink
            .poses
            .iter()
            .all(|p| p.status.contains(PoseStatus::LOST)));
        assert!(sink.poses.windows(2).all(|w| w[0].sequence < w[1].sequence));
        assert_eq!(report.ground_truth.len(), 12);
        // Ground-truth metrics exist (the estimate never moved).
        assert!(report.ate_rmse_m.is_some_and(|a| a > 0.05));
        let j = report.to_json();
        assert_eq!(j["frames"], 12);
        assert!(j["latency_ms"]["p99"].is_number());
    }

    #[test]
    fn source_and_sink_errors_are_reported() {
        let rig = Rig::builtin_uav();
        let mut pipeline = PipelineBuilder::new(rig.clone(), PipelineOptions::default())
            .build()
            .unwrap();
        let src = MemorySource::new(black_frames(&rig, 6)).with_error_at(3, "disk on fire");
        let mut sink = VecSink::default();
        let err = pipeline.run(src, &mut [&mut sink]).unwrap_err();
        match err {
            PipelineError::Source {
                after_frames,
                source,
            } => {
                assert_eq!(after_frames, 3);
                assert!(source.to_string().contains("disk on fire"));
            }
            e => panic!("unexpected {e}"),
        }
        // The frame sets before the error were still published.
        assert_eq!(sink.poses.len(), 3);
        let mut bad = VecSink {
            fail_at: Some(2),
            ..VecSink::default()
        };
        let err = pipeline
            .run(MemorySource::new(black_frames(&rig, 6)), &mut [&mut bad])
            .unwrap_err();
        assert!(matches!(err, PipelineError::Sink { index: 0, .. }), "{err}");
    }

    /// The built-in rig at half resolution (fast image tests).
    fn small_rig() -> Rig {
        let mut rig = Rig::builtin_uav();
        for c in &mut rig.cameras {
            let m = &mut c.model;
            m.width /= 2;
            m.height /= 2;
            m.fx *= 0.5;
            m.fy *= 0.5;
            m.cx = (m.cx + 0.5) * 0.5 - 0.5;
            m.cy = (m.cy + 0.5) * 0.5 - 0.5;
        }
        rig
    }

    fn sky(frames: u64) -> RotatingSky {
        RotatingSky::new(
            &small_rig(),
            nalgebra::Vector3::new(0.03, 0.15, -0.04),
            frames,
            5,
        )
    }

    #[test]
    fn rotating_sky_end_to_end_and_a_blank_camera_degrades() {
        let rig = small_rig();
        let mut src = sky(30);
        src.black.push((1, 15, 15));
        let gt_end = src.pose(29);
        let mut sink = VecSink::default();
        let mut pipeline = PipelineBuilder::new(rig, PipelineOptions::default())
            .build()
            .unwrap();
        let report = pipeline.run(&mut src, &mut [&mut sink]).unwrap();
        assert_eq!(
            (report.frames, report.published, report.dropped),
            (30, 30, 0)
        );
        assert_eq!(report.resets, 0);
        for p in &sink.poses {
            assert!(
                p.status.contains(PoseStatus::OK),
                "{}: {:?}",
                p.sequence,
                p.status
            );
            assert!(p.covariance.iter().all(|v| v.is_finite()));
        }
        let blank = &sink.poses[15];
        assert!(
            blank.status.contains(PoseStatus::DEGRADED),
            "{:?}",
            blank.status
        );
        assert_eq!(blank.cameras_used, 2);
        assert_eq!(sink.poses[10].cameras_used, 3);
        // Pure rotation: the orientation follows, the position stays.
        let end = sink.poses[29].t_world_rig;
        let err_deg = end.rotation.angle_to(&gt_end.rotation).to_degrees();
        assert!(err_deg < 0.2, "rotation error {err_deg} deg");
        assert!(
            end.translation.vector.norm() < 1e-9,
            "{}",
            end.translation.vector
        );
        // Image buffers went back to the source.
        assert!(src.recycled() > 60, "{}", src.recycled());
        // Every frame set's stages were timed: tracking does work on the
        // sky's texture, its CPU time is at most its wall time.
        let st = report.stage_ms;
        assert!(st.tracking_cpu.p50 > 0.0, "{st:?}");
        assert!(st.estimation_cpu.p50 > 0.0, "{st:?}");
        assert!(st.tracking_cpu.max <= st.tracking.max + 0.5, "{st:?}");
        assert!(st.read.max > 0.0, "{st:?}");
        // The published covariance is recorded per pose, positive
        // semi-definite (a pure rotation keeps the position's).
        assert!(report
            .estimated
            .iter()
            .all(|e| e.cov_position.symmetric_eigenvalues().min() >= -1e-12));
        assert!(report.to_json()["stage_ms"]["tracking_cpu"]["p99"].is_number());
    }

    #[test]
    fn black_frames_after_tracking_reset_the_trajectory() {
        let rig = small_rig();
        let mut src = sky(36);
        for k in 0..3 {
            src.black.push((k, 10, 24));
        }
        let mut sink = VecSink::default();
        let mut pipeline = PipelineBuilder::new(rig, PipelineOptions::default())
            .build()
            .unwrap();
        let report = pipeline.run(&mut src, &mut [&mut sink]).unwrap();
        assert_eq!(report.published, 36);
        assert_eq!(report.resets, 1, "{:?}", report.odometry);
        assert!(sink.poses[..10]
            .iter()
            .all(|p| p.status.contains(PoseStatus::OK)));
        assert!(sink.poses[10..25]
            .iter()
            .all(|p| p.status.contains(PoseStatus::LOST)));
        assert_eq!(sink.poses[35].reset_counter, 1);
        // Tracking resumes on the textured frames and the trajectory restarts.
        assert!(
            sink.poses[27..]
                .iter()
                .all(|p| p.status.contains(PoseStatus::OK)),
            "{:?}",
            sink.poses[25..]
                .iter()
                .map(|p| p.status)
                .collect::<Vec<_>>()
        );
    }

    /// A sink slower than the frame rate.
    struct SlowSink(Vec<PoseEstimate>);

    impl PoseSink for SlowSink {
        fn publish(&mut self, pose: &PoseEstimate) -> Result<(), SinkError> {
            std::thread::sleep(Duration::from_millis(80));
            self.0.push(*pose);
            Ok(())
        }
    }

    #[test]
    fn realtime_drops_late_work_instead_of_queueing_it() {
        let rig = Rig::builtin_uav();
        let mut pipeline = PipelineBuilder::new(rig.clone(), PipelineOptions::default())
            .mode(Mode::Realtime)
            .pace_source(true)
            .build()
            .unwrap();
        let mut sink = SlowSink(Vec::new());
        let report = pipeline
            .run(MemorySource::new(black_frames(&rig, 24)), &mut [&mut sink])
            .unwrap();
        assert_eq!(report.frames, 24);
        assert!(report.published < 20, "{}", report.published);
        assert_eq!(report.dropped, 24 - report.published);
        assert!(report.counters.dropped_publish > 0, "{:?}", report.counters);
        // Latency stays bounded by about two sink periods, not the queue.
        assert!(report.latency_ms.max < 400.0, "{:?}", report.latency_ms);
        assert!(sink.0.windows(2).all(|w| w[0].sequence < w[1].sequence));
    }

    #[test]
    fn bad_options_are_rejected() {
        let mut opts = PipelineOptions::default();
        opts.tracker.klt_window = 4;
        let e = PipelineBuilder::new(Rig::builtin_uav(), opts).build().err();
        assert!(matches!(e, Some(PipelineError::Config(m)) if m.contains("tracker.klt_window")));
    }
}
