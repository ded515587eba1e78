//! One structured health line per second, from the pipeline's publish path.
//!
//! Fed by `PipelineBuilder::on_pose` (every published pose and its latency,
//! [`Health::record`]) and the pipeline's live counters; polled by the
//! service's monitor thread ([`Health::poll`]), it yields at the end of each
//! period a [`HealthLine`] over that period, also when no pose came (a
//! stalled camera shows as `fps=0`), which [`HealthLine::log`] writes as one
//! `tracing` event (target `spherevo::health`) with the fields
//! `fps, poses, ok, degraded, lost, inliers, latency_p50_ms, latency_p99_ms,
//! latency_max_ms, dropped, over_budget, sink_errors, resets, ipc, imu,
//! imu_hz` (dropped, over_budget and sink_errors in the period; resets in
//! total; `ipc` the iceoryx2 publisher's state at the end of the period:
//! `ok`, `degraded` while its service cannot be opened and it retries, `off`
//! when it is not switched on, see [`crate::publish::ipc`]; `imu` the
//! autopilot's IMU over MAVLink: `ok`, `absent` before any sample, `stale`
//! when samples stopped, `off` when not received, and `imu_hz` the samples
//! per second accepted in the period, see [`crate::publish::autopilot_rx`]).
//! When the IMU goes from `ok` to `stale` one warning is logged (and one
//! info line when it comes back). In the
//! journal each field is a `FIELD=` of the entry, so
//! `journalctl -u spherevo -o json` is machine-readable.
//!
//! The window keeps at most [`MAX_SAMPLES`] latencies in a buffer allocated
//! once: nothing is allocated per pose.

use std::time::{Duration, Instant};

use crate::pipeline::{LiveCounters, PoseEstimate, PoseStatus, StageCounters};
use crate::publish::{ImuState, ImuStatus, IpcState, IpcStatus};

/// Latency samples kept per period (poses beyond it still count).
pub const MAX_SAMPLES: usize = 1024;

/// The pipeline's health over one period.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct HealthLine {
    /// Length of the period, seconds.
    pub period_s: f64,
    /// Poses published per second.
    pub fps: f64,
    pub poses: u64,
    pub ok: u64,
    pub degraded: u64,
    pub lost: u64,
    /// Poses whose metric scale was not known (`SCALE_UNOBSERVED`: no
    /// position went to the autopilot).
    pub scale_unobserved: u64,
    /// Mean inliers per pose.
    pub inliers: f64,
    pub latency_p50_ms: f64,
    pub latency_p99_ms: f64,
    pub latency_max_ms: f64,
    /// Work dropped by any stage in the period (tracking images, frame
    /// sets, poses).
    pub dropped: u64,
    /// Stage runs over their budget in the period.
    pub over_budget: u64,
    pub sink_errors: u64,
    /// Re-initialisations of the trajectory so far.
    pub resets: u32,
    /// The iceoryx2 publisher at the end of the period.
    pub ipc: IpcState,
    /// The autopilot's IMU at the end of the period.
    pub imu: ImuState,
    /// IMU samples accepted per second in the period.
    pub imu_hz: f64,
}

impl HealthLine {
    /// Writes the line as one structured event.
    pub fn log(&self) {
        tracing::info!(
            target: "spherevo::health",
            fps = round2(self.fps),
            poses = self.poses,
            ok = self.ok,
            degraded = self.degraded,
            lost = self.lost,
            scale_unobserved = self.scale_unobserved,
            inliers = round2(self.inliers),
            latency_p50_ms = round2(self.latency_p50_ms),
            latency_p99_ms = round2(self.latency_p99_ms),
            latency_max_ms = round2(self.latency_max_ms),
            dropped = self.dropped,
            over_budget = self.over_budget,
            sink_errors = self.sink_errors,
            resets = self.resets,
            ipc = self.ipc.as_str(),
            imu = self.imu.as_str(),
            imu_hz = round2(self.imu_hz),
            "health"
        );
    }

    /// A short summary (systemd `STATUS=`); says `ipc degraded` and `imu
    /// stale` when so.
    pub fn status_text(&self) -> String {
        format!(
            "{:.1} fps, {} lost, {} dropped, inliers {:.0}, latency p99 {:.1} ms, resets {}{}{}{}",
            self.fps,
            self.lost,
            self.dropped,
            self.inliers,
            self.latency_p99_ms,
            self.resets,
            if self.scale_unobserved > 0 {
                ", scale unknown"
            } else {
                ""
            },
            if self.ipc == IpcState::Degraded {
                ", ipc degraded"
            } else {
                ""
            },
            match self.imu {
                ImuState::Stale => ", imu stale",
                ImuState::Absent => ", imu absent",
                _ => "",
            }
        )
    }
}

fn round2(v: f64) -> f64 {
    (v * 100.0).round() / 100.0
}

/// Accumulates one period.
pub struct Health {
    period: Duration,
    counters: Option<LiveCounters>,
    start: Option<Instant>,
    latencies: Vec<f64>,
    poses: u64,
    ok: u64,
    degraded: u64,
    lost: u64,
    scale_unobserved: u64,
    inliers: u64,
    resets: u32,
    last: StageCounters,
    ipc: Option<IpcStatus>,
    imu: Option<ImuStatus>,
    imu_last_accepted: u64,
    imu_last_state: ImuState,
}

impl Health {
    /// Lines every `period`; drops and budgets from `counters` when given.
    pub fn new(period: Duration, counters: Option<LiveCounters>) -> Self {
        let last = counters.as_ref().map(|c| c.snapshot()).unwrap_or_default();
        Self {
            period,
            counters,
            start: None,
            latencies: Vec::with_capacity(MAX_SAMPLES),
            poses: 0,
            ok: 0,
            degraded: 0,
            lost: 0,
            scale_unobserved: 0,
            inliers: 0,
            resets: 0,
            last,
            ipc: None,
            imu: None,
            imu_last_accepted: 0,
            imu_last_state: ImuState::Off,
        }
    }

    /// Reports this autopilot IMU in every line (`imu`, `imu_hz`).
    pub fn watch_imu(&mut self, status: ImuStatus) {
        self.imu_last_accepted = status.stats().accepted;
        self.imu = Some(status);
    }

    /// Reports the state of this iceoryx2 publisher in every line (`ipc`).
    pub fn watch_ipc(&mut self, status: IpcStatus) {
        self.ipc = Some(status);
    }

    /// The line of the period if it is over (the first call opens the first
    /// period).
    pub fn poll(&mut self, now: Instant) -> Option<HealthLine> {
        let start = *self.start.get_or_insert(now);
        (now.duration_since(start) >= self.period).then(|| self.take(now))
    }

    /// Records a published pose.
    pub fn record(&mut self, pose: &PoseEstimate, latency_ms: f64) {
        self.poses += 1;
        if pose.status.contains(PoseStatus::LOST) {
            self.lost += 1;
        } else if pose.status.contains(PoseStatus::DEGRADED) {
            self.degraded += 1;
        } else if pose.status.contains(PoseStatus::OK) {
            self.ok += 1;
        }
        if pose.status.contains(PoseStatus::SCALE_UNOBSERVED) {
            self.scale_unobserved += 1;
        }
        self.inliers += u64::from(pose.inliers);
        self.resets = self.resets.max(pose.reset_counter);
        if self.latencies.len() < MAX_SAMPLES {
            self.latencies.push(latency_ms);
        }
    }

    /// The line of the period so far (also at the end of a run), and a new
    /// period.
    pub fn take(&mut self, now: Instant) -> HealthLine {
        let period_s = self
            .start
            .map_or(0.0, |s| now.duration_since(s).as_secs_f64());
        let c = self
            .counters
            .as_ref()
            .map(|c| c.snapshot())
            .unwrap_or_default();
        let d = |a: u64, b: u64| a.saturating_sub(b);
        let l = &self.last;
        let dropped = d(c.dropped_tracking, l.dropped_tracking)
            + d(c.dropped_estimation, l.dropped_estimation)
            + d(c.dropped_publish, l.dropped_publish);
        let over_budget = d(c.over_budget_tracking, l.over_budget_tracking)
            + d(c.over_budget_estimation, l.over_budget_estimation)
            + d(c.over_budget_publish, l.over_budget_publish);
        let sink_errors = d(c.sink_errors, l.sink_errors);
        self.latencies.sort_unstable_by(|a, b| a.total_cmp(b));
        let n = self.latencies.len();
        let at = |q: f64| {
            if n == 0 {
                0.0
            } else {
                self.latencies[((q * n as f64).ceil() as usize).clamp(1, n) - 1]
            }
        };
        let (imu, imu_hz) = match &self.imu {
            None => (ImuState::Off, 0.0),
            Some(st) => {
                let state = st.state();
                let accepted = st.stats().accepted;
                let n = accepted.saturating_sub(self.imu_last_accepted);
                self.imu_last_accepted = accepted;
                if self.imu_last_state == ImuState::Ok && state == ImuState::Stale {
                    tracing::warn!(
                        "autopilot IMU stopped (no sample within publish.mavlink.imu.stale_after_s); \
                         running on vision alone"
                    );
                } else if self.imu_last_state == ImuState::Stale && state == ImuState::Ok {
                    tracing::info!("autopilot IMU resumed");
                }
                self.imu_last_state = state;
                let hz = if period_s > 0.0 {
                    n as f64 / period_s
                } else {
                    0.0
                };
                (state, hz)
            }
        };
        let line = HealthLine {
            period_s,
            fps: if period_s > 0.0 {
                self.poses as f64 / period_s
            } else {
                0.0
            },
            poses: self.poses,
            ok: self.ok,
            degraded: self.degraded,
            lost: self.lost,
            scale_unobserved: self.scale_unobserved,
            inliers: if self.poses > 0 {
                self.inliers as f64 / self.poses as f64
            } else {
                0.0
            },
            latency_p50_ms: at(0.5),
            latency_p99_ms: at(0.99),
            latency_max_ms: if n > 0 { self.latencies[n - 1] } else { 0.0 },
            dropped,
            over_budget,
            sink_errors,
            resets: self.resets,
            ipc: self.ipc.as_ref().map_or(IpcState::Off, |s| s.state()),
            imu,
            imu_hz,
        };
        self.last = c;
        self.latencies.clear();
        self.poses = 0;
        self.ok = 0;
        self.degraded = 0;
        self.lost = 0;
        self.scale_unobserved = 0;
        self.inliers = 0;
        self.start = Some(now);
        line
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Isometry3;

    fn pose(status: PoseStatus, inliers: u32, resets: u32) -> PoseEstimate {
        PoseEstimate {
            sequence: 0,
            timestamp_ns: 0,
            t_world_rig: Isometry3::identity(),
            status,
            inliers,
            cameras_used: 3,
            reset_counter: resets,
            covariance: [0.0; 21],
        }
    }

    #[test]
    fn one_line_per_period_with_the_period_s_numbers() {
        let mut h = Health::new(Duration::from_secs(1), None);
        let t0 = Instant::now();
        let ms = |v: u64| t0 + Duration::from_millis(v);
        assert!(h.poll(t0).is_none());
        // 10 poses in the first second: 8 ok, 1 degraded, 1 lost.
        for i in 0..10u64 {
            let st = match i {
                3 => PoseStatus::OK | PoseStatus::DEGRADED,
                7 => PoseStatus::LOST,
                _ => PoseStatus::OK,
            };
            let inl = if i == 7 { 0 } else { 100 };
            h.record(&pose(st, inl, 0), (i + 1) as f64);
            assert!(h.poll(ms(i * 100)).is_none());
        }
        let line = h.poll(ms(1000)).unwrap();
        h.record(&pose(PoseStatus::OK, 50, 1), 3.0);
        assert_eq!(
            (line.poses, line.ok, line.degraded, line.lost),
            (10, 8, 1, 1)
        );
        assert!((line.fps - 10.0).abs() < 1e-9, "{line:?}");
        assert!((line.inliers - 90.0).abs() < 1e-9);
        assert_eq!((line.latency_p50_ms, line.latency_max_ms), (5.0, 10.0));
        assert_eq!(line.resets, 0);
        assert_eq!(line.ipc, IpcState::Off, "no iceoryx2 publisher watched");
        assert!(h.poll(ms(1500)).is_none());
        let next = h.poll(ms(2000)).unwrap();
        assert_eq!((next.poses, next.resets), (1, 1));
        assert!((next.fps - 1.0).abs() < 1e-9);
        assert!(next.status_text().contains("resets 1"));
        assert!(!next.status_text().contains("ipc"));
        // A period without poses is a line too (a stalled source).
        let quiet = h.poll(ms(3000)).unwrap();
        assert_eq!(
            (quiet.poses, quiet.fps, quiet.latency_max_ms),
            (0, 0.0, 0.0)
        );
    }

    #[test]
    fn the_line_carries_the_ipc_state() {
        // A service name no one uses: the sink creates it and is open.
        let cfg = crate::publish::IpcConfig {
            service: format!("spherevo/test/health/{}", std::process::id()),
            ..Default::default()
        };
        let sink = crate::publish::IpcSink::open_or_degraded(&cfg).unwrap();
        let mut h = Health::new(Duration::from_secs(1), None);
        h.watch_ipc(sink.status());
        let line = h.take(Instant::now());
        assert_eq!(line.ipc, IpcState::Ok);
        assert_eq!(line.ipc.as_str(), "ok");
    }
}
