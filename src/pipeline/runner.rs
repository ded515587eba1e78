//! Threads, queues and the replay report.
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

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};
use nalgebra::Isometry3;
use serde_json::{json, Value};

use super::bundle::{BaJob, BaStats, BaWorker};
use super::eval::{ate, ate_se3, path_length, rpe_rot_deg_per_m, scale_error_percent};
use super::frontend::{CameraFeatures, CameraFrontend};
use super::metric_scale::MetricStats;
use super::odometry::{Odometry, OdometryStats};
use super::options::PipelineOptions;
use super::{
    FrameSource, PipelineError, PoseEstimate, PoseSink, PoseStatus, SinkError, SourceError,
    MAX_CAMERAS,
};
use crate::geometry::rig::Rig;
use crate::track::GrayImage;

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
}

/// Latency percentiles, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LatencyMs {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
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
            "latency_ms": {
                "p50": self.latency_ms.p50,
                "p99": self.latency_ms.p99,
                "max": self.latency_ms.max,
            },
        })
    }

    /// Fills the ground-truth metrics from `estimated` and `ground_truth`
    /// (matched by sequence).
    pub fn evaluate(&mut self) {
        let (mut est, mut gt, mut ts) = (Vec::new(), Vec::new(), Vec::new());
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
        }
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
        let odometry = Odometry::new(&self.opts, &self.rig);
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

/// Driver -> estimation: a frame set entered, or a camera's result.
enum ToEstimator {
    Announce {
        slot: u64,
        sequence: u64,
        timestamp_ns: u64,
        ingest: Instant,
    },
    Tracked {
        slot: u64,
        features: CameraFeatures,
        /// Time the worker spent on the image.
        busy: Duration,
    },
}

struct CamJob {
    slot: u64,
    image: GrayImage,
}

struct ToSink {
    pose: PoseEstimate,
    ingest: Instant,
    /// Slowest camera's tracking plus the estimation, for offline latency.
    busy: Duration,
}

struct Pending {
    slot: u64,
    sequence: u64,
    timestamp_ns: u64,
    ingest: Instant,
    /// Some camera reported this frame set (realtime may displace all).
    tracked: bool,
    max_track: Duration,
    cams: Vec<CameraFeatures>,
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

/// What the sink thread hands back.
struct SinkOutcome {
    published: u64,
    latencies_ms: Vec<f64>,
    estimated: Vec<TimedPose>,
    error: Option<(usize, SinkError)>,
    resets: u32,
    /// Poses published with the SCALE_UNOBSERVED or DEGRADED bit.
    flagged: u64,
}

/// Most latency samples kept (a ring beyond that).
const MAX_LATENCY_SAMPLES: usize = 1 << 16;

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

    /// Runs until the source ends, fails, or the stop flag is set.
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
        let mode = self.b.mode;
        let realtime = mode == Mode::Realtime;
        let depth = if realtime {
            1
        } else {
            self.b.opts.threads.queue_depth as usize
        };
        let t = &self.b.opts.threads;
        let ms = |v: f64| Duration::try_from_secs_f64(v * 1e-3).unwrap_or(Duration::MAX);
        let budgets = (
            ms(t.tracking_budget_ms),
            ms(t.estimation_budget_ms),
            ms(t.publish_budget_ms),
        );
        let max_features = self
            .frontends
            .iter()
            .map(|f| f.max_features())
            .max()
            .unwrap_or(0);
        let counters: &Counters = &self.counters;
        counters.reset();
        let record = self.b.record;
        let clock_ns = self.b.clock_ns;
        let hook = self.b.hook.as_deref();
        let pose_hook = self.b.pose_hook.as_deref_mut();
        let stop = &*self.stop;
        let pace = self.b.pace;

        // Channels.
        let mut job_tx: Vec<Sender<CamJob>> = Vec::with_capacity(n_cams);
        let mut job_rx: Vec<Receiver<CamJob>> = Vec::with_capacity(n_cams);
        let mut pool_tx: Vec<Sender<CameraFeatures>> = Vec::with_capacity(n_cams);
        let mut pool_rx: Vec<Receiver<CameraFeatures>> = Vec::with_capacity(n_cams);
        for k in 0..n_cams {
            let (tx, rx) = bounded(depth);
            job_tx.push(tx);
            job_rx.push(rx);
            let (ptx, prx) = bounded(2 * depth + 8);
            for _ in 0..depth + 3 {
                let _ = ptx.try_send(CameraFeatures::with_capacity(k, max_features));
            }
            pool_tx.push(ptx);
            pool_rx.push(prx);
        }
        let (est_tx, est_rx) = bounded::<ToEstimator>((n_cams + 1) * (depth + 2) * 2);
        let (sink_tx, sink_rx) = bounded::<ToSink>(if realtime { 1 } else { depth * 2 });
        let (recycle_tx, recycle_rx) = bounded::<(usize, GrayImage)>(n_cams * (depth + 3));

        let start = Instant::now();
        let mut frames = 0u64;
        let mut source_error: Option<SourceError> = None;
        let mut ground_truth: Vec<TimedPose> = Vec::new();

        // Bundle adjustment on its own thread: one job in flight, one result
        // waiting (`bundle` module doc); never blocks the estimation stage in
        // realtime mode, waits for the job in flight offline (reproducible).
        let (ba_job_tx, ba_job_rx) = bounded::<BaJob>(1);
        let (ba_res_tx, ba_res_rx) = bounded::<BaJob>(1);
        let mut ba_worker = self
            .b
            .opts
            .estimator
            .ba
            .enabled
            .then(|| BaWorker::new(&self.b.opts.estimator.ba, &self.b.rig));
        if let Some(w) = self.odometry.bundle_adjustment() {
            if ba_worker.is_some() {
                w.connect(ba_job_tx, ba_res_rx, !realtime);
            }
        }
        let odometry = &mut self.odometry;
        let frontends = &mut self.frontends;
        let outcome = std::thread::scope(|scope| {
            if let Some(worker) = ba_worker.as_mut() {
                scope.spawn(move || {
                    if let Some(h) = hook {
                        h(Stage::BundleAdjustment);
                    }
                    worker.run(&ba_job_rx, &ba_res_tx);
                });
            } else {
                drop((ba_job_rx, ba_res_tx));
            }
            // Tracking workers.
            let mut workers = Vec::with_capacity(n_cams);
            for (k, fe) in frontends.iter_mut().enumerate() {
                let rx = job_rx[k].clone();
                let pool = pool_rx[k].clone();
                let tx = est_tx.clone();
                let recycle = recycle_tx.clone();
                workers.push(scope.spawn(move || {
                    if let Some(h) = hook {
                        h(Stage::Tracking(k));
                    }
                    while let Ok(job) = rx.recv() {
                        let started = Instant::now();
                        let mut features = pool
                            .try_recv()
                            .unwrap_or_else(|_| CameraFeatures::with_capacity(k, max_features));
                        fe.process(job.image.view(), &mut features);
                        let busy = started.elapsed();
                        if busy > budgets.0 {
                            counters.over_tracking.fetch_add(1, Ordering::Relaxed);
                            counters.warn_late(Late::Tracking, Some(busy), budgets.0);
                        }
                        let _ = recycle.try_send((k, job.image));
                        let msg = ToEstimator::Tracked {
                            slot: job.slot,
                            features,
                            busy,
                        };
                        if tx.send(msg).is_err() {
                            break;
                        }
                    }
                }));
            }
            drop(recycle_tx);

            // Estimation.
            let est_rx_e = est_rx;
            let pool_tx_e = pool_tx;
            let sink_tx_e = sink_tx;
            let sink_rx_drop = sink_rx.clone();
            let counters_e = counters;
            let estimation = scope.spawn(move || {
                if let Some(h) = hook {
                    h(Stage::Estimation);
                }
                estimation_loop(
                    odometry,
                    n_cams,
                    realtime,
                    budgets,
                    &est_rx_e,
                    &pool_tx_e,
                    &sink_tx_e,
                    &sink_rx_drop,
                    counters_e,
                    stop,
                );
                // Closes the BA thread's channels: it ends.
                odometry.disconnect_ba();
            });

            // Sink.
            let counters_s = counters;
            let sink_rx_s = sink_rx;
            let sink = scope.spawn(move || {
                if let Some(h) = hook {
                    h(Stage::Publish);
                }
                sink_loop(
                    sinks, &sink_rx_s, realtime, record, clock_ns, budgets.2, counters_s, stop,
                    pose_hook,
                )
            });

            // Driver (this thread).
            let mut slot = 0u64;
            let mut first: Option<(u64, Instant)> = None;
            let mut gt0: Option<Isometry3<f64>> = None;
            while !stop.load(Ordering::Relaxed) {
                while let Ok((k, img)) = recycle_rx.try_recv() {
                    source.recycle(k, img);
                }
                let fs = match source.next_frame_set() {
                    None => break,
                    Some(Err(e)) => {
                        source_error = Some(e);
                        break;
                    }
                    Some(Ok(fs)) => fs,
                };
                frames += 1;
                if pace {
                    let (ts0, t0) = *first.get_or_insert((fs.timestamp_ns, Instant::now()));
                    let due = t0 + Duration::from_nanos(fs.timestamp_ns.saturating_sub(ts0));
                    let now = Instant::now();
                    if due > now {
                        std::thread::sleep(due - now);
                    }
                }
                if record {
                    if let Some(g) = fs.ground_truth {
                        let g0 = *gt0.get_or_insert(g);
                        ground_truth.push(TimedPose {
                            sequence: fs.sequence,
                            timestamp_ns: fs.timestamp_ns,
                            t_world_rig: g0.inverse() * g,
                            status: PoseStatus::OK,
                        });
                    }
                }
                let ingest = Instant::now();
                let announce = ToEstimator::Announce {
                    slot,
                    sequence: fs.sequence,
                    timestamp_ns: fs.timestamp_ns,
                    ingest,
                };
                if est_tx.send(announce).is_err() {
                    break;
                }
                let mut images = fs.images.into_iter();
                for k in 0..n_cams {
                    let image = images.next().unwrap_or_else(|| GrayImage::new(0, 0));
                    let job = CamJob { slot, image };
                    if realtime {
                        match job_tx[k].try_send(job) {
                            Ok(()) => {}
                            Err(TrySendError::Full(job)) => {
                                // Displace the waiting (oldest) image.
                                if let Ok(old) = job_rx[k].try_recv() {
                                    counters.dropped_tracking.fetch_add(1, Ordering::Relaxed);
                                    counters.warn_late(Late::Tracking, None, budgets.0);
                                    source.recycle(k, old.image);
                                }
                                if let Err(e) = job_tx[k].try_send(job) {
                                    counters.dropped_tracking.fetch_add(1, Ordering::Relaxed);
                                    source.recycle(k, e.into_inner().image);
                                }
                            }
                            Err(TrySendError::Disconnected(_)) => {}
                        }
                    } else if job_tx[k].send(job).is_err() {
                        break;
                    }
                }
                // Extra images (more than the rig's cameras) are ignored.
                slot += 1;
            }
            drop(job_tx);
            drop(est_tx);
            drop(job_rx);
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
        let outcome = outcome?;
        if let Some(source) = source_error {
            return Err(PipelineError::Source {
                after_frames: frames,
                source,
            });
        }
        if let Some((index, source)) = outcome.error {
            if !realtime {
                return Err(PipelineError::Sink { index, source });
            }
        }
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
            latency_ms: percentiles(outcome.latencies_ms),
            counters: counters.snapshot(),
            odometry: self.odometry.stats(),
            ba: self.odometry.ba_stats(),
            metric: self.odometry.metric_stats(),
            metric_known: self.odometry.metric().is_metric(),
            units_per_m: self.odometry.metric().units_per_m(),
            scale_sigma: self.odometry.metric().sigma_rel(),
            estimated: outcome.estimated,
            ground_truth,
            ..ReplayReport::default()
        };
        report.evaluate();
        Ok(report)
    }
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

#[allow(clippy::too_many_arguments)]
fn estimation_loop(
    odometry: &mut Odometry,
    n_cams: usize,
    realtime: bool,
    budgets: (Duration, Duration, Duration),
    rx: &Receiver<ToEstimator>,
    pool_tx: &[Sender<CameraFeatures>],
    sink_tx: &Sender<ToSink>,
    sink_rx: &Receiver<ToSink>,
    counters: &Counters,
    stop: &AtomicBool,
) {
    let mut pending: VecDeque<Pending> = VecDeque::with_capacity(32);
    let mut free: Vec<Pending> = Vec::with_capacity(32);
    let mut last_slot: [Option<u64>; MAX_CAMERAS] = [None; MAX_CAMERAS];
    let mut disconnected = false;
    let give_back = |p: &mut Pending| {
        for (k, c) in p.cams.iter_mut().enumerate() {
            if c.features.capacity() > 0 {
                let _ = pool_tx[k].try_send(std::mem::take(c));
            }
            c.clear();
            c.camera = k;
        }
    };
    loop {
        // Block for one message, then take whatever else is waiting.
        let mut first = if disconnected { None } else { Some(rx.recv()) };
        loop {
            let msg = match first.take() {
                Some(Ok(m)) => m,
                Some(Err(_)) => {
                    disconnected = true;
                    break;
                }
                None => match rx.try_recv() {
                    Ok(m) => m,
                    Err(crossbeam_channel::TryRecvError::Empty) => break,
                    Err(crossbeam_channel::TryRecvError::Disconnected) => {
                        disconnected = true;
                        break;
                    }
                },
            };
            match msg {
                ToEstimator::Announce {
                    slot,
                    sequence,
                    timestamp_ns,
                    ingest,
                } => {
                    let mut p = free.pop().unwrap_or_else(|| Pending {
                        slot,
                        sequence,
                        timestamp_ns,
                        ingest,
                        tracked: false,
                        max_track: Duration::ZERO,
                        cams: (0..n_cams)
                            .map(|k| CameraFeatures::with_capacity(k, 0))
                            .collect(),
                    });
                    p.slot = slot;
                    p.sequence = sequence;
                    p.timestamp_ns = timestamp_ns;
                    p.ingest = ingest;
                    p.tracked = false;
                    p.max_track = Duration::ZERO;
                    pending.push_back(p);
                }
                ToEstimator::Tracked {
                    slot,
                    mut features,
                    busy,
                } => {
                    let k = features.camera.min(n_cams - 1);
                    last_slot[k] = Some(slot);
                    if let Some(p) = pending.iter_mut().rev().find(|p| p.slot == slot) {
                        std::mem::swap(&mut p.cams[k], &mut features);
                        p.tracked = true;
                        p.max_track = p.max_track.max(busy);
                    }
                    if features.features.capacity() > 0 {
                        let _ = pool_tx[k].try_send(features);
                    }
                }
            }
        }
        // Frame sets every worker is done with (or has passed).
        let complete = |p: &Pending| {
            disconnected || (0..n_cams).all(|k| last_slot[k].is_some_and(|s| s >= p.slot))
        };
        let ready = pending.iter().take_while(|p| complete(p)).count();
        // Realtime: only the newest complete frame set that some camera
        // tracked (one whose every image was displaced is no frame set).
        let newest = if realtime {
            pending.iter().take(ready).rposition(|p| p.tracked)
        } else {
            None
        };
        for i in 0..ready {
            let Some(mut p) = pending.pop_front() else {
                break;
            };
            let skip = realtime && newest != Some(i);
            if skip || stop.load(Ordering::Relaxed) {
                if skip && p.tracked {
                    counters.dropped_estimation.fetch_add(1, Ordering::Relaxed);
                    counters.warn_late(Late::Estimation, None, budgets.1);
                }
                give_back(&mut p);
                free.push(p);
                continue;
            }
            let t0 = Instant::now();
            let pose = odometry.process(p.sequence, p.timestamp_ns, &p.cams);
            let busy = t0.elapsed();
            if busy > budgets.1 {
                counters.over_estimation.fetch_add(1, Ordering::Relaxed);
                counters.warn_late(Late::Estimation, Some(busy), budgets.1);
            }
            let msg = ToSink {
                pose,
                ingest: p.ingest,
                busy: p.max_track + busy,
            };
            give_back(&mut p);
            free.push(p);
            let sent = if realtime {
                match sink_tx.try_send(msg) {
                    Ok(()) => true,
                    Err(TrySendError::Full(msg)) => {
                        if sink_rx.try_recv().is_ok() {
                            counters.dropped_publish.fetch_add(1, Ordering::Relaxed);
                            counters.warn_late(Late::Publish, None, budgets.2);
                        }
                        sink_tx.send(msg).is_ok()
                    }
                    Err(TrySendError::Disconnected(_)) => false,
                }
            } else {
                sink_tx.send(msg).is_ok()
            };
            if !sent {
                stop.store(true, Ordering::Relaxed);
            }
        }
        if disconnected && pending.is_empty() {
            break;
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn sink_loop(
    sinks: &mut [&mut (dyn PoseSink + Send)],
    rx: &Receiver<ToSink>,
    realtime: bool,
    record: bool,
    clock_ns: Option<fn() -> u64>,
    budget: Duration,
    counters: &Counters,
    stop: &AtomicBool,
    mut pose_hook: Option<&mut PoseHook>,
) -> SinkOutcome {
    let mut out = SinkOutcome {
        published: 0,
        latencies_ms: Vec::with_capacity(4096),
        estimated: Vec::with_capacity(if record { 4096 } else { 0 }),
        error: None,
        resets: 0,
        flagged: 0,
    };
    let mut ring = 0usize;
    while let Ok(m) = rx.recv() {
        let t0 = Instant::now();
        let mut failed = false;
        for (i, s) in sinks.iter_mut().enumerate() {
            if let Err(e) = s.publish(&m.pose) {
                counters.sink_errors.fetch_add(1, Ordering::Relaxed);
                failed = true;
                if out.error.is_none() {
                    out.error = Some((i, e));
                }
            }
        }
        let done = Instant::now();
        if done - t0 > budget {
            counters.over_publish.fetch_add(1, Ordering::Relaxed);
            counters.warn_late(Late::Publish, Some(done - t0), budget);
        }
        if failed && !realtime {
            stop.store(true, Ordering::Relaxed);
            break;
        }
        let latency_ms = if realtime {
            match clock_ns {
                Some(c) => c().saturating_sub(m.pose.timestamp_ns) as f64 * 1e-6,
                None => (done - m.ingest).as_secs_f64() * 1e3,
            }
        } else {
            (m.busy + (done - t0)).as_secs_f64() * 1e3
        };
        if out.latencies_ms.len() < MAX_LATENCY_SAMPLES {
            out.latencies_ms.push(latency_ms);
        } else {
            out.latencies_ms[ring % MAX_LATENCY_SAMPLES] = latency_ms;
            ring += 1;
        }
        if let Some(h) = pose_hook.as_deref_mut() {
            h(&m.pose, latency_ms);
        }
        out.published += 1;
        if m.pose.status.contains(PoseStatus::SCALE_UNOBSERVED)
            || m.pose.status.contains(PoseStatus::DEGRADED)
        {
            out.flagged += 1;
        }
        out.resets = out.resets.max(m.pose.reset_counter);
        if record {
            out.estimated.push(TimedPose {
                sequence: m.pose.sequence,
                timestamp_ns: m.pose.timestamp_ns,
                t_world_rig: m.pose.t_world_rig,
                status: m.pose.status,
            });
        }
    }
    // Drain so the estimation stage is never blocked on a dead sink.
    while rx.try_recv().is_ok() {}
    for (i, s) in sinks.iter_mut().enumerate() {
        if let Err(e) = s.finish() {
            if out.error.is_none() {
                out.error = Some((i, e));
            }
        }
    }
    out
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
    use crate::pipeline::VecSink;
    use crate::sim::sources::{MemorySource, RotatingSky};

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
