//! The service machinery shared by the daemon (`spherevo run`) and
//! `spherevo replay --realtime`: threads, logging, health, systemd
//! notification and signals, tied around one [`Pipeline`] run.
//!
//! ```text
//! Service::builder().config(&cfg).build()?.run(source, sinks)?
//!   build: PipelineBuilder + on_thread_start(ThreadPlan)   (threads)
//!                          + on_pose(Health, Notifier)      (health, notify)
//!   run:   SignalGuard::install                             (signals)
//!          source thread pinned / prioritised (restored after the run)
//!          monitor thread: signal -> Pipeline::stop_handle, STOPPING=1,
//!                          "no pose for N s" warnings
//!          Pipeline::run(source, sinks) -> sinks finished -> ReplayReport
//! ```
//!
//! - [`threads`]: CPU pinning and SCHED_FIFO per stage thread (`[threads]`).
//! - [`logging`]: journald under systemd, stderr otherwise.
//! - [`health`]: one structured line per second (fps, drops, inliers,
//!   latency, resets).
//! - [`notify`]: `READY=1` after the first pose, `WATCHDOG=1` on fresh poses
//!   only, `STATUS=`, `STOPPING=1`.
//! - [`signals`]: SIGTERM/SIGINT stop the pipeline; sinks are flushed and
//!   the run returns normally (exit 0).
//! - [`hang`]: a test hook (`SPHEREVO_TEST_HANG_FILE`, honoured only when set)
//!   that hangs the publish path, for the watchdog test under systemd.
//!
//! No global state besides the signal handlers, which live only during
//! [`Service::run`].

pub mod hang;
pub mod health;
pub mod logging;
pub mod notify;
pub mod signals;
pub mod threads;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::config::{Config, Rig};
use crate::pipeline::{
    FrameSource, Mode, Pipeline, PipelineBuilder, PipelineError, PoseSink, ReplayReport,
};

pub use health::{Health, HealthLine};
pub use notify::Notifier;
pub use signals::SignalGuard;
pub use threads::{Role, ThreadError, ThreadPlan, ThreadSettings};

/// Errors of the service.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    #[error("service: no pipeline given (call `config` or `pipeline` on the builder)")]
    NoPipeline,
    #[error("service: cannot install the SIGTERM/SIGINT handlers: {0}")]
    Signals(#[source] std::io::Error),
}

/// How often the monitor thread looks at the signal flag.
const MONITOR_TICK: Duration = Duration::from_millis(20);
/// A warning when no pose was published for this long.
const STALL_WARNING: Duration = Duration::from_secs(2);

/// Builds a [`Service`].
pub struct ServiceBuilder {
    pipeline: Option<PipelineBuilder>,
    health_period: Duration,
    signals: bool,
    notifier: Option<Notifier>,
}

impl ServiceBuilder {
    /// The service of a configuration: its rig and tables, realtime mode,
    /// no trajectory recording (the daemon runs for hours). Use
    /// [`pipeline`](Self::pipeline) for anything else.
    pub fn config(mut self, cfg: &Config) -> Self {
        let rig = Rig::from_cameras(&cfg.cameras);
        self.pipeline = Some(
            PipelineBuilder::from_config(cfg, &rig)
                .mode(Mode::Realtime)
                .record_trajectory(false),
        );
        self
    }

    /// A prepared pipeline (mode, pacing, clock, recording); its
    /// `[threads]` options give the thread plan. Replaces `config`'s.
    pub fn pipeline(mut self, pipeline: PipelineBuilder) -> Self {
        self.pipeline = Some(pipeline);
        self
    }

    /// Health line period (default 1 s); zero: no health lines.
    pub fn health_period(mut self, period: Duration) -> Self {
        self.health_period = period;
        self
    }

    /// Handle SIGTERM/SIGINT during `run` (default on).
    pub fn handle_signals(mut self, on: bool) -> Self {
        self.signals = on;
        self
    }

    /// The systemd notifier (default: [`Notifier::from_env`]).
    pub fn notifier(mut self, notifier: Notifier) -> Self {
        self.notifier = Some(notifier);
        self
    }

    pub fn build(self) -> Result<Service, ServiceError> {
        let pb = self.pipeline.ok_or(ServiceError::NoPipeline)?;
        let threads = pb.options().threads.clone();
        let plan = ThreadPlan::from_config(&threads);
        let mut pipeline = pb.on_thread_start(plan.clone().hook()).build()?;
        // The health needs the live counters of the built pipeline, so the
        // pose hook is installed after the build.
        let counters = pipeline.live_counters();
        let shared = Arc::new(Shared {
            health: Mutex::new(
                (!self.health_period.is_zero())
                    .then(|| Health::new(self.health_period, Some(counters))),
            ),
            notifier: Mutex::new(self.notifier.unwrap_or_else(Notifier::from_env)),
            epoch: Default::default(),
            last_pose_ms: AtomicU64::new(0),
        });
        let hook_shared = Arc::clone(&shared);
        let mut hang = hang::HangHook::from_env();
        if hang.enabled() {
            tracing::warn!("{} is set: the test hook can hang the pipeline", hang::ENV);
        }
        pipeline.set_pose_hook(move |pose, latency_ms| {
            let now = Instant::now();
            if hang.triggered(now) {
                hang.hang();
            }
            hook_shared.pose(now);
            lock(&hook_shared.notifier)
                .pose_published(Duration::from_secs_f64(latency_ms.max(0.0) * 1e-3), now);
            if let Some(h) = lock(&hook_shared.health).as_mut() {
                h.record(pose, latency_ms);
            }
        });
        if threads.lock_memory {
            if let Err(e) = threads::lock_memory() {
                tracing::warn!("threads.lock_memory: mlockall failed ({e}); memory stays pageable");
            }
        }
        Ok(Service {
            pipeline,
            plan,
            shared,
            signals: self.signals,
            stopped_by: None,
        })
    }
}

/// A poisoned lock still holds valid data here (counters, timestamps).
fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// State shared between the publish thread's hook and the monitor.
struct Shared {
    health: Mutex<Option<Health>>,
    notifier: Mutex<Notifier>,
    epoch: std::sync::OnceLock<Instant>,
    /// Milliseconds after `epoch` of the last pose, + 1 (0: none yet).
    last_pose_ms: AtomicU64,
}

impl Shared {
    fn ms(&self, t: Instant) -> u64 {
        let e = *self.epoch.get_or_init(|| t);
        t.saturating_duration_since(e).as_millis() as u64 + 1
    }

    fn pose(&self, now: Instant) {
        self.last_pose_ms.store(self.ms(now), Ordering::Relaxed);
    }

    /// Time since the last pose (or since `since` when there was none).
    fn quiet_for(&self, now: Instant, since: Instant) -> Duration {
        match self.last_pose_ms.load(Ordering::Relaxed) {
            0 => now.saturating_duration_since(since),
            m => Duration::from_millis(self.ms(now).saturating_sub(m)),
        }
    }
}

/// A pipeline with the service machinery around it.
pub struct Service {
    pipeline: Pipeline,
    plan: ThreadPlan,
    shared: Arc<Shared>,
    signals: bool,
    stopped_by: Option<&'static str>,
}

impl Service {
    pub fn builder() -> ServiceBuilder {
        ServiceBuilder {
            pipeline: None,
            health_period: Duration::from_secs(1),
            signals: true,
            notifier: None,
        }
    }

    /// Stops a running service from another thread (as a signal does).
    pub fn stop_handle(&self) -> Arc<AtomicBool> {
        self.pipeline.stop_handle()
    }

    pub fn pipeline(&self) -> &Pipeline {
        &self.pipeline
    }

    /// Reports `status` (an iceoryx2 publisher's state) as the health
    /// line's `ipc` field.
    pub fn watch_ipc(&self, status: crate::publish::IpcStatus) {
        if let Some(h) = lock(&self.shared.health).as_mut() {
            h.watch_ipc(status);
        }
    }

    /// Reports `status` (the autopilot's IMU over MAVLink) as the health
    /// line's `imu` and `imu_hz` fields.
    pub fn watch_imu(&self, status: crate::publish::ImuStatus) {
        if let Some(h) = lock(&self.shared.health).as_mut() {
            h.watch_imu(status);
        }
    }

    /// The signal that ended the last run, if one did.
    pub fn stopped_by(&self) -> Option<&'static str> {
        self.stopped_by
    }

    /// Runs the pipeline until the source ends, a signal arrives or the
    /// stop handle is set; the sinks are finished (flushed) in every case.
    pub fn run<S: FrameSource>(
        &mut self,
        source: S,
        sinks: &mut [&mut (dyn PoseSink + Send)],
    ) -> Result<ReplayReport, ServiceError> {
        self.stopped_by = None;
        let guard = if self.signals {
            Some(SignalGuard::install().map_err(ServiceError::Signals)?)
        } else {
            None
        };
        let saved = threads::SavedThreadState::capture();
        self.plan.apply_logged(Role::Source);
        let stop = self.pipeline.stop_handle();
        let done = AtomicBool::new(false);
        let started = Instant::now();
        let shared = &*self.shared;
        shared.last_pose_ms.store(0, Ordering::Relaxed);
        let pipeline = &mut self.pipeline;
        let (result, stopped_by) = std::thread::scope(|scope| {
            let monitor = scope.spawn(|| {
                let mut stopping = false;
                let mut warned_at: Option<Instant> = None;
                while !done.load(Ordering::SeqCst) {
                    std::thread::sleep(MONITOR_TICK);
                    if let Some(g) = &guard {
                        if g.requested() {
                            // Repeated: `Pipeline::run` clears the flag when
                            // it starts, which may be after the signal.
                            stop.store(true, Ordering::SeqCst);
                            if !stopping {
                                stopping = true;
                                tracing::info!(
                                    signal = g.signal_name().unwrap_or("signal"),
                                    "stopping: draining the pipeline, flushing the sinks"
                                );
                                lock(&shared.notifier).stopping();
                            }
                        }
                    }
                    let now = Instant::now();
                    let line = lock(&shared.health).as_mut().and_then(|h| h.poll(now));
                    if let Some(line) = line {
                        line.log();
                        lock(&shared.notifier).status(&line.status_text());
                    }
                    let quiet = shared.quiet_for(now, started);
                    if !stopping
                        && quiet >= STALL_WARNING
                        && warned_at.is_none_or(|t| now.duration_since(t) >= STALL_WARNING)
                    {
                        warned_at = Some(now);
                        tracing::warn!(
                            quiet_s = quiet.as_secs_f64(),
                            "no pose published for {:.1} s (source stalled or pipeline stuck); \
                             the watchdog is not pinged",
                            quiet.as_secs_f64()
                        );
                    }
                }
                (stopping, guard.as_ref().and_then(|g| g.signal_name()))
            });
            let result = pipeline.run(source, sinks);
            done.store(true, Ordering::SeqCst);
            let (stopping, signal) = monitor.join().unwrap_or((false, None));
            if !stopping {
                lock(&shared.notifier).stopping();
            }
            (result, signal)
        });
        drop(saved);
        self.stopped_by = stopped_by;
        let report = result?;
        tracing::info!(
            frames = report.frames,
            published = report.published,
            dropped = report.dropped,
            latency_p50_ms = report.latency_ms.p50,
            latency_p99_ms = report.latency_ms.p99,
            signal = stopped_by.unwrap_or("none"),
            "run finished"
        );
        Ok(report)
    }
}
