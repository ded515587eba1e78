//! MAVLink 2 messages to the autopilot: VISION_POSITION_ESTIMATE (#102) per
//! pose, optionally ODOMETRY (#331), HEARTBEAT while healthy, TIMESYNC.
//!
//! # Frames
//! The pipeline's world `W` is the rig frame at the first frame set: camera
//! 0's axes, x right, y down, z forward. The autopilot wants a local NED
//! world and the body in FRD (x forward, y right, z down). The mounting
//! `T_body_rig = (R_body_rig, t_body_rig)` comes from `[publish.mavlink]`
//! (default: camera 0 looks forward, so `x_body = z_rig`, `y_body = x_rig`,
//! `z_body = y_rig`).
//!
//! Visual odometry does not see gravity or north, so the local world `N` is
//! **the body frame at the first frame set** (origin at the body origin,
//! x = initial heading, z down for a level start): the autopilot's NED up to
//! its initial heading, which is how PX4 and ArduPilot treat external vision
//! (`MAV_FRAME_LOCAL_FRD` in ODOMETRY). Then `T_N_W = T_body_rig`, and
//! ```text
//! T_N_body = T_body_rig  T_W_rig  T_body_rig^-1
//! R_N_body = R_br R_W_rig R_br^T
//! p_N_body = R_br t_W_rig + t_br - R_N_body t_br
//! ```
//! Roll, pitch, yaw are the ZYX (aerospace) Euler angles of `R_N_body`.
//!
//! # Covariance
//! The estimator's covariance is over `(dp, dtheta)` in `W`: position
//! perturbation and a small rotation about the world axes (left
//! perturbation, `pipeline::covariance`). For `(p_N_body, R_N_body)`,
//! `dtheta_N = R_br dtheta` and `dp_N = R_br dp + [a]_x dtheta_N` with
//! `a = R_N_body t_br`, so `Sigma_N = J Sigma_W J^T`,
//! `J = [[R_br, [a]_x R_br], [0, R_br]]`. The small rotations about the N
//! axes are published as the roll/pitch/yaw entries (exact for yaw at any
//! attitude and for all three near level flight, the usual convention). The
//! 21 floats are the row-major upper triangle. Never NaN: a non-finite or
//! negative variance becomes [`LARGE_VARIANCE`], a non-finite cross term
//! zero, magnitudes are capped, and the pose is counted as flagged.
//!
//! # Time
//! `usec` is the pose's mid-exposure time in microseconds, in the
//! autopilot's clock once TIMESYNC has converged, else the companion's
//! (CLOCK_MONOTONIC). TIMESYNC: we send `(tc1 = 0, ts1 = now_ns)`; the
//! autopilot answers `(tc1 = its_ns, ts1)`; with the round trip
//! `rtt = now - ts1` (accepted below 10 ms, PX4's limit), the offset
//! `remote - local = tc1 - (ts1 + now) / 2` is smoothed (exponential, gain
//! 0.2 after the first samples) and declared converged after
//! [`TIMESYNC_CONVERGE_SAMPLES`] accepted samples. Requests from the
//! autopilot (`tc1 = 0`) are answered with our clock.
//!
//! # Health
//! HEARTBEAT (`MAV_TYPE_ONBOARD_CONTROLLER`, component 197 by default) is
//! sent at `heartbeat_hz` from the publishing path, only while a good pose
//! (ok, not lost) was published within `healthy_timeout_s`: a stalled or lost
//! pipeline falls silent and the autopilot sees the companion go away.
//! `reset_counter` is the trajectory's re-initialisation count (mod 256).
//!
//! # Scale
//! Positions are metres once the metric scale is known
//! (`pipeline::metric_scale`). Before that, and whenever it is lost, poses
//! carry `SCALE_UNOBSERVED` and **no VISION_POSITION_ESTIMATE or ODOMETRY is
//! sent** (counted in `withheld_scale_unknown`): ArduPilot clamps a position
//! standard deviation to 10 m and PX4 resets its position to the first
//! external-vision sample, so a large covariance would not protect the
//! vehicle from a guessed scale; a missing feed is what both handle (timeout,
//! failsafe). The first position after the scale became known carries the
//! `reset_counter` of the rescale to metres.

use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use mavlink::ardupilotmega::{
    MavAutopilot, MavEstimatorType, MavFrame, MavMessage, MavModeFlag, MavState, MavType,
    HEARTBEAT_DATA, ODOMETRY_DATA, TIMESYNC_DATA, VISION_POSITION_ESTIMATE_DATA,
};
use mavlink::MavHeader;
use nalgebra::{Isometry3, Matrix3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3};

use super::autopilot_rx::{AutopilotRx, ImuReceiver, ImuStatus};
use super::link::{Handler, Link, LinkClient, LinkOptions, LinkStatsSnapshot, LinkUrl, Outbox};
use super::{MavlinkConfig, PublishError};
use crate::stream::monotonic_ns;
use crate::stream::{PoseEstimate, PoseSink, PoseStatus, SinkError};

/// Variance put in place of anything non-finite or negative (m^2, rad^2).
pub const LARGE_VARIANCE: f32 = 1e6;

/// Largest round trip accepted for a TIMESYNC sample (PX4's limit).
pub const TIMESYNC_MAX_RTT_NS: i64 = 10_000_000;

/// Accepted samples before the offset is used.
pub const TIMESYNC_CONVERGE_SAMPLES: u64 = 5;

/// The rig-to-body mounting and the frame changes of the module doc.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MountFrames {
    pub r_body_rig: Rotation3<f64>,
    pub t_body_rig: Vector3<f64>,
}

impl MountFrames {
    /// From `[publish.mavlink]`; `None` if the rotation is not proper.
    pub fn from_config(cfg: &MavlinkConfig) -> Option<Self> {
        let rows = &cfg.rotation_body_rig;
        let m = Matrix3::from_fn(|r, c| rows[r][c]);
        let orth = (m.transpose() * m - Matrix3::identity()).abs().max();
        if !m.iter().all(|v| v.is_finite()) || orth > 1e-6 || (m.determinant() - 1.0).abs() > 1e-6 {
            return None;
        }
        Some(Self {
            r_body_rig: Rotation3::from_matrix(&m),
            t_body_rig: Vector3::from(cfg.translation_body_rig_m),
        })
    }

    fn t_body_rig_iso(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(self.t_body_rig),
            UnitQuaternion::from_rotation_matrix(&self.r_body_rig),
        )
    }

    /// `T_N_body = T_body_rig T_W_rig T_body_rig^-1`.
    pub fn ned_body(&self, t_world_rig: &Isometry3<f64>) -> Isometry3<f64> {
        let m = self.t_body_rig_iso();
        m * t_world_rig * m.inverse()
    }

    /// `Sigma_N = J Sigma_W J^T` (module doc) as 21 finite floats, and
    /// whether anything had to be replaced.
    pub fn covariance_ned(
        &self,
        cov_world: &[f64; 21],
        t_ned_body: &Isometry3<f64>,
    ) -> ([f32; 21], bool) {
        let c = unpack_upper(cov_world);
        let r = *self.r_body_rig.matrix();
        let a = t_ned_body.rotation * self.t_body_rig;
        let mut j = Matrix6::<f64>::zeros();
        j.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        j.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(a.cross_matrix() * r));
        j.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
        let out = j * c * j.transpose();
        sanitize_upper(&out)
    }
}

/// The 6x6 symmetric matrix of a row-major upper triangle.
pub fn unpack_upper(u: &[f64; 21]) -> Matrix6<f64> {
    let mut m = Matrix6::zeros();
    let mut k = 0;
    for i in 0..6 {
        for j in i..6 {
            m[(i, j)] = u[k];
            m[(j, i)] = u[k];
            k += 1;
        }
    }
    m
}

/// Row-major upper triangle as finite `f32` (module doc), and whether a
/// value was replaced.
pub fn sanitize_upper(m: &Matrix6<f64>) -> ([f32; 21], bool) {
    let cap = f64::from(LARGE_VARIANCE);
    let mut out = [0f32; 21];
    let mut flagged = false;
    let mut k = 0;
    for i in 0..6 {
        for j in i..6 {
            let v = m[(i, j)];
            out[k] = if i == j {
                if !v.is_finite() || v < 0.0 {
                    flagged = true;
                    LARGE_VARIANCE
                } else {
                    v.min(cap) as f32
                }
            } else if !v.is_finite() {
                flagged = true;
                0.0
            } else {
                v.clamp(-cap, cap) as f32
            };
            k += 1;
        }
    }
    (out, flagged)
}

/// VISION_POSITION_ESTIMATE of a pose (position and ZYX Euler of
/// `T_N_body`, covariance in N) and whether its covariance was flagged.
pub fn vision_position_estimate(
    frames: &MountFrames,
    pose: &PoseEstimate,
    usec: u64,
) -> (VISION_POSITION_ESTIMATE_DATA, bool) {
    let t = frames.ned_body(&pose.t_world_rig);
    let (roll, pitch, yaw) = t.rotation.euler_angles();
    let p = t.translation.vector;
    let (covariance, flagged) = frames.covariance_ned(&pose.covariance, &t);
    (
        VISION_POSITION_ESTIMATE_DATA {
            usec,
            x: finite_f32(p.x),
            y: finite_f32(p.y),
            z: finite_f32(p.z),
            roll: finite_f32(roll),
            pitch: finite_f32(pitch),
            yaw: finite_f32(yaw),
            covariance,
            reset_counter: pose.reset_counter as u8,
        },
        flagged,
    )
}

fn finite_f32(v: f64) -> f32 {
    if v.is_finite() {
        v.clamp(-1e30, 1e30) as f32
    } else {
        0.0
    }
}

/// ODOMETRY quality in percent: -1 lost, else from the inlier count,
/// capped at 50 when degraded and 30 when the scale is unobserved.
pub fn quality(pose: &PoseEstimate) -> i8 {
    if pose.status.contains(PoseStatus::LOST) || !pose.status.contains(PoseStatus::OK) {
        return -1;
    }
    let mut q = (pose.inliers / 3).clamp(1, 100);
    if pose.status.contains(PoseStatus::DEGRADED) {
        q = q.min(50);
    }
    if pose.status.contains(PoseStatus::SCALE_UNOBSERVED) {
        q = q.min(30);
    }
    q as i8
}

/// The previous pose, for ODOMETRY's velocities.
#[derive(Debug, Clone, Copy)]
pub struct PrevPose {
    pub timestamp_ns: u64,
    pub reset_counter: u32,
    pub t_ned_body: Isometry3<f64>,
    pub var_diag: [f32; 6],
}

/// ODOMETRY (#331): pose in `MAV_FRAME_LOCAL_FRD` (N of the module doc),
/// velocities in `MAV_FRAME_BODY_FRD` by finite differences with the
/// previous pose (zero with [`LARGE_VARIANCE`] when there is none, after a
/// reset, or when lost). Velocity covariance: diagonal, `(var_k +
/// var_{k-1}) / dt^2` (conservative: absolute errors are correlated).
pub fn odometry(
    frames: &MountFrames,
    pose: &PoseEstimate,
    usec: u64,
    prev: Option<&PrevPose>,
) -> (ODOMETRY_DATA, PrevPose, bool) {
    let t = frames.ned_body(&pose.t_world_rig);
    let (pose_covariance, flagged) = frames.covariance_ned(&pose.covariance, &t);
    let diag_idx = [0usize, 6, 11, 15, 18, 20];
    let var_diag = diag_idx.map(|i| pose_covariance[i]);
    let mut v_body = Vector3::zeros();
    let mut w_body = Vector3::zeros();
    let mut velocity_covariance = [0f32; 21];
    for &i in &diag_idx {
        velocity_covariance[i] = LARGE_VARIANCE;
    }
    let usable = prev.filter(|p| {
        p.reset_counter == pose.reset_counter
            && pose.timestamp_ns > p.timestamp_ns
            && !pose.status.contains(PoseStatus::LOST)
    });
    if let Some(p) = usable {
        let dt = (pose.timestamp_ns - p.timestamp_ns) as f64 * 1e-9;
        let r_nb = t.rotation;
        let v_n = (t.translation.vector - p.t_ned_body.translation.vector) / dt;
        v_body = r_nb.inverse() * v_n;
        // Body rates: R_N_body(k) = R_N_body(k-1) exp([w dt]_x).
        let r_rel = p.t_ned_body.rotation.inverse() * r_nb;
        w_body = r_rel.scaled_axis() / dt;
        for (k, &i) in diag_idx.iter().enumerate() {
            let v = (f64::from(var_diag[k]) + f64::from(p.var_diag[k])) / (dt * dt);
            velocity_covariance[i] = if v.is_finite() {
                v.min(f64::from(LARGE_VARIANCE)) as f32
            } else {
                LARGE_VARIANCE
            };
        }
    }
    let q = t.rotation.quaternion();
    let msg = ODOMETRY_DATA {
        time_usec: usec,
        x: finite_f32(t.translation.x),
        y: finite_f32(t.translation.y),
        z: finite_f32(t.translation.z),
        q: [
            finite_f32(q.w),
            finite_f32(q.i),
            finite_f32(q.j),
            finite_f32(q.k),
        ],
        vx: finite_f32(v_body.x),
        vy: finite_f32(v_body.y),
        vz: finite_f32(v_body.z),
        rollspeed: finite_f32(w_body.x),
        pitchspeed: finite_f32(w_body.y),
        yawspeed: finite_f32(w_body.z),
        pose_covariance,
        velocity_covariance,
        frame_id: MavFrame::MAV_FRAME_LOCAL_FRD,
        child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
        reset_counter: pose.reset_counter as u8,
        estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_VIO,
        quality: quality(pose),
    };
    let now = PrevPose {
        timestamp_ns: pose.timestamp_ns,
        reset_counter: pose.reset_counter,
        t_ned_body: t,
        var_diag,
    };
    (msg, now, flagged)
}

/// The heartbeat of an onboard controller.
pub fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// TIMESYNC state shared between the sink (reads) and the link thread
/// (writes from replies).
#[derive(Debug, Default)]
pub struct TimeSync {
    /// Autopilot minus companion clock, ns (valid when `converged`).
    pub offset_ns: AtomicI64,
    pub converged: AtomicBool,
    pub samples: AtomicU64,
    pub rejected: AtomicU64,
    pub answered: AtomicU64,
}

/// The filter of the module doc, run on the link thread.
#[derive(Debug, Default)]
pub struct TimeSyncFilter {
    offset: f64,
    samples: u64,
}

impl TimeSyncFilter {
    /// Feeds one reply received at `now_ns`; returns the filtered offset
    /// when the sample was accepted.
    pub fn feed(&mut self, tc1: i64, ts1: i64, now_ns: i64) -> Option<i64> {
        let rtt = now_ns - ts1;
        if !(0..=TIMESYNC_MAX_RTT_NS).contains(&rtt) {
            return None;
        }
        let sample = tc1 as f64 - (ts1 as f64 + now_ns as f64) / 2.0;
        self.offset = if self.samples == 0 {
            sample
        } else {
            let gain = if self.samples < TIMESYNC_CONVERGE_SAMPLES {
                0.5
            } else {
                0.2
            };
            self.offset + gain * (sample - self.offset)
        };
        self.samples += 1;
        Some(self.offset.round() as i64)
    }

    pub fn samples(&self) -> u64 {
        self.samples
    }
}

/// Counters of the sink.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct MavlinkSinkStats {
    pub poses: u64,
    pub vision_position_estimates: u64,
    pub odometry: u64,
    pub heartbeats: u64,
    pub timesync_requests: u64,
    pub covariance_flagged: u64,
    /// Poses not sent as a position: the metric scale was not known
    /// (`SCALE_UNOBSERVED`, module doc "Scale").
    pub withheld_scale_unknown: u64,
}

/// The MAVLink publisher (a [`PoseSink`]).
pub struct MavlinkSink {
    link: Link,
    cfg: MavlinkConfig,
    frames: MountFrames,
    timesync: Arc<TimeSync>,
    clock_ns: fn() -> u64,
    last_heartbeat: Option<Instant>,
    last_timesync: Option<Instant>,
    last_good: Option<Instant>,
    prev: Option<PrevPose>,
    stats: MavlinkSinkStats,
    imu: Option<ImuReceiver>,
    imu_status: Option<ImuStatus>,
}

impl std::fmt::Debug for MavlinkSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MavlinkSink")
            .field("link", &self.link)
            .field("stats", &self.stats)
            .finish()
    }
}

impl MavlinkSink {
    /// Opens the link at `url` (overriding `cfg.url`), with CLOCK_MONOTONIC.
    pub fn open(cfg: &MavlinkConfig, url: &str) -> Result<Self, PublishError> {
        Self::with_clock(cfg, url, monotonic_ns)
    }

    /// As [`open`](Self::open) with the clock of the pose timestamps.
    pub fn with_clock(
        cfg: &MavlinkConfig,
        url: &str,
        clock_ns: fn() -> u64,
    ) -> Result<Self, PublishError> {
        let parsed = LinkUrl::parse(url)?;
        let frames = MountFrames::from_config(cfg).ok_or_else(|| PublishError::Url {
            url: url.to_string(),
            message: "publish.mavlink.rotation_body_rig is not a proper rotation".into(),
        })?;
        let timesync = Arc::new(TimeSync::default());
        let handler = timesync_handler(timesync.clone(), cfg.system_id, cfg.component_id, clock_ns);
        let (imu_rx, imu) = if cfg.imu.enabled {
            let (rx, r) = AutopilotRx::new(&cfg.imu, (cfg.system_id, cfg.component_id), clock_ns);
            (Some(rx), Some(r))
        } else {
            (None, None)
        };
        let imu_status = imu.as_ref().map(|r| r.status());
        let client = SinkClient {
            timesync: handler,
            imu: imu_rx,
        };
        let opts = LinkOptions {
            system_id: cfg.system_id,
            component_id: cfg.component_id,
            queue: cfg.queue,
            reconnect_min: Duration::from_secs_f64(cfg.reconnect_min_s),
            reconnect_max: Duration::from_secs_f64(cfg.reconnect_max_s),
        };
        let link = Link::open_client(&parsed, opts, Box::new(client))?;
        Ok(Self {
            link,
            cfg: cfg.clone(),
            frames,
            timesync,
            clock_ns,
            last_heartbeat: None,
            last_timesync: None,
            last_good: None,
            prev: None,
            stats: MavlinkSinkStats::default(),
            imu,
            imu_status,
        })
    }

    /// The autopilot's IMU samples for the pipeline's frame sets (once: one
    /// consumer), when `[publish.mavlink.imu] enabled`.
    pub fn take_imu(&mut self) -> Option<ImuReceiver> {
        self.imu.take()
    }

    /// The autopilot IMU's state and counters, when enabled.
    pub fn imu_status(&self) -> Option<ImuStatus> {
        self.imu_status.clone()
    }

    pub fn stats(&self) -> MavlinkSinkStats {
        self.stats
    }

    pub fn link_stats(&self) -> LinkStatsSnapshot {
        self.link.stats()
    }

    pub fn timesync(&self) -> &TimeSync {
        &self.timesync
    }

    /// `usec` of a pose timestamp (module doc: Time).
    pub fn usec(&self, timestamp_ns: u64) -> u64 {
        let mut t = timestamp_ns as i64;
        if self.cfg.timesync && self.timesync.converged.load(Ordering::Relaxed) {
            t = t.saturating_add(self.timesync.offset_ns.load(Ordering::Relaxed));
        }
        (t.max(0) as u64) / 1000
    }

    /// Whether a good pose was published within `healthy_timeout_s`.
    pub fn healthy(&self, now: Instant) -> bool {
        self.last_good.is_some_and(|t| {
            now.duration_since(t) <= Duration::from_secs_f64(self.cfg.healthy_timeout_s)
        })
    }

    fn send(&self, msg: &MavMessage) -> Result<(), SinkError> {
        self.link
            .send(msg)
            .map_err(|e| SinkError::Other(e.to_string()))
    }
}

/// What the link thread runs: the TIMESYNC handler and, when enabled, the
/// autopilot IMU's receiver (which also sends the TIMESYNC requests).
struct SinkClient {
    timesync: Handler,
    imu: Option<AutopilotRx>,
}

impl LinkClient for SinkClient {
    fn on_message(&mut self, header: &MavHeader, msg: &MavMessage, out: &mut Outbox) {
        self.timesync.on_message(header, msg, out);
        if let Some(imu) = self.imu.as_mut() {
            imu.on_message(header, msg, out);
        }
    }

    fn tick(&mut self, now: Instant, out: &mut Outbox) {
        if let Some(imu) = self.imu.as_mut() {
            imu.tick(now, out);
        }
    }
}

fn timesync_handler(
    shared: Arc<TimeSync>,
    system_id: u8,
    component_id: u8,
    clock_ns: fn() -> u64,
) -> Handler {
    let mut filter = TimeSyncFilter::default();
    Box::new(move |h, m| {
        let MavMessage::TIMESYNC(d) = m else {
            return None;
        };
        if h.system_id == system_id && h.component_id == component_id {
            return None; // our own frame echoed back
        }
        let now = clock_ns() as i64;
        if d.tc1 == 0 {
            shared.answered.fetch_add(1, Ordering::Relaxed);
            return Some(MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1: now,
                ts1: d.ts1,
                target_system: h.system_id,
                target_component: h.component_id,
            }));
        }
        match filter.feed(d.tc1, d.ts1, now) {
            Some(offset) => {
                shared.offset_ns.store(offset, Ordering::Relaxed);
                shared.samples.fetch_add(1, Ordering::Relaxed);
                if filter.samples() >= TIMESYNC_CONVERGE_SAMPLES {
                    shared.converged.store(true, Ordering::Relaxed);
                }
            }
            None => {
                shared.rejected.fetch_add(1, Ordering::Relaxed);
            }
        }
        None
    })
}

impl PoseSink for MavlinkSink {
    fn publish(&mut self, pose: &PoseEstimate) -> Result<(), SinkError> {
        let now = Instant::now();
        self.stats.poses += 1;
        let good = pose.status.contains(PoseStatus::OK) && !pose.status.contains(PoseStatus::LOST);
        if good {
            self.last_good = Some(now);
        }
        let usec = self.usec(pose.timestamp_ns);
        // A position whose scale is a guess never reaches the autopilot.
        let metric = !pose.status.contains(PoseStatus::SCALE_UNOBSERVED);
        if !metric {
            self.stats.withheld_scale_unknown += 1;
        }
        if self.cfg.vision_position_estimate && metric {
            let (msg, flagged) = vision_position_estimate(&self.frames, pose, usec);
            self.stats.covariance_flagged += u64::from(flagged);
            self.send(&MavMessage::VISION_POSITION_ESTIMATE(msg))?;
            self.stats.vision_position_estimates += 1;
        }
        if self.cfg.odometry && metric {
            let (msg, prev, flagged) = odometry(&self.frames, pose, usec, self.prev.as_ref());
            if !self.cfg.vision_position_estimate {
                self.stats.covariance_flagged += u64::from(flagged);
            }
            self.prev = Some(prev);
            self.send(&MavMessage::ODOMETRY(msg))?;
            self.stats.odometry += 1;
        }
        let period = Duration::from_secs_f64(1.0 / self.cfg.heartbeat_hz);
        if self.healthy(now) && self.last_heartbeat.is_none_or(|t| now - t >= period) {
            self.send(&heartbeat())?;
            self.last_heartbeat = Some(now);
            self.stats.heartbeats += 1;
        }
        let ts_period = Duration::from_secs_f64(self.cfg.timesync_interval_s);
        // With the IMU on, the link thread sends the requests (imu.timesync_hz).
        if self.cfg.timesync
            && !self.cfg.imu.enabled
            && self.last_timesync.is_none_or(|t| now - t >= ts_period)
        {
            self.send(&MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1: 0,
                ts1: (self.clock_ns)() as i64,
                target_system: 0,
                target_component: 0,
            }))?;
            self.last_timesync = Some(now);
            self.stats.timesync_requests += 1;
        }
        Ok(())
    }

    fn finish(&mut self) -> Result<(), SinkError> {
        self.link.flush(Duration::from_millis(500));
        let l = self.link.stats();
        eprintln!(
            "mavlink: {} poses, {} frames sent ({} bytes), {} heartbeats, dropped {} (queue full) + {} (link down), {} write errors, {} reconnects, rx {} frames, {} garbage bytes, {} crc errors, timesync {}",
            self.stats.poses,
            l.sent_frames,
            l.sent_bytes,
            self.stats.heartbeats,
            l.dropped_queue_full,
            l.dropped_link_down,
            l.write_errors,
            l.reconnects,
            l.rx_frames,
            l.rx_garbage_bytes,
            l.rx_crc_errors,
            if self.timesync.converged.load(Ordering::Relaxed) {
                "converged"
            } else {
                "not converged"
            }
        );
        if let Some(st) = &self.imu_status {
            let s = st.stats();
            eprintln!(
                "mavlink imu: {}, {} samples accepted, dropped {} invalid + {} unsynced + {} out of order + {} queue full, {} rate requests, timesync {} requests {} replies",
                st.state().as_str(),
                s.accepted,
                s.dropped_invalid,
                s.dropped_unsynced,
                s.dropped_out_of_order,
                s.dropped_full,
                s.rate_requests,
                s.timesync_requests,
                s.timesync_replies
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    fn frames() -> MountFrames {
        MountFrames::from_config(&MavlinkConfig::default()).unwrap()
    }

    fn pose(t: Isometry3<f64>) -> PoseEstimate {
        let mut cov = [0.0; 21];
        for (k, i) in [0usize, 6, 11, 15, 18, 20].iter().enumerate() {
            cov[*i] = 0.01 * (k as f64 + 1.0);
        }
        PoseEstimate {
            sequence: 1,
            timestamp_ns: 1_000_000_000,
            t_world_rig: t,
            status: PoseStatus::OK,
            inliers: 300,
            cameras_used: 3,
            reset_counter: 0,
            covariance: cov,
        }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-6
    }

    #[test]
    fn forward_right_down_map_to_north_east_down() {
        let f = frames();
        // Rig moves along its z (forward) by 2 m: north 2.
        let t = f.ned_body(&Isometry3::translation(0.0, 0.0, 2.0));
        assert!((t.translation.vector - Vector3::new(2.0, 0.0, 0.0)).norm() < 1e-12);
        // Along its x (right) by 1: east 1. Along y (down) by 3: down 3.
        let t = f.ned_body(&Isometry3::translation(1.0, 3.0, 0.0));
        assert!((t.translation.vector - Vector3::new(0.0, 1.0, 3.0)).norm() < 1e-12);
    }

    #[test]
    fn yaw_right_is_positive_yaw() {
        // Rotation about the rig's y (down) axis by +90 deg turns the camera's
        // z (forward) towards its x (right): the vehicle now heads east.
        let r = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), FRAC_PI_2);
        let p = pose(Isometry3::from_parts(Translation3::identity(), r));
        let (m, flagged) = vision_position_estimate(&frames(), &p, 0);
        assert!(!flagged);
        assert!(close(f64::from(m.yaw), FRAC_PI_2), "{}", m.yaw);
        assert!(close(f64::from(m.roll), 0.0) && close(f64::from(m.pitch), 0.0));
        // Then forward 1 m in the turned rig frame: east 1 m.
        let t = Isometry3::from_parts(Translation3::identity(), r)
            * Isometry3::translation(0.0, 0.0, 1.0);
        let (m, _) = vision_position_estimate(&frames(), &pose(t), 0);
        assert!(
            close(f64::from(m.x), 0.0) && close(f64::from(m.y), 1.0),
            "{m:?}"
        );
    }

    #[test]
    fn nose_up_is_positive_pitch_and_right_wing_down_positive_roll() {
        // Pitch up: rotating about the rig's x (right) axis by +a takes the
        // camera's z (forward) to (0, -sin a, cos a), towards -y (up).
        let a = 0.3;
        let r = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), a);
        let (m, _) = vision_position_estimate(
            &frames(),
            &pose(Isometry3::from_parts(Translation3::identity(), r)),
            0,
        );
        assert!(close(f64::from(m.pitch), a), "{m:?}");
        // Roll right: about the rig's z (forward) by +a takes x (right) to
        // (cos a, sin a, 0): the right side goes down (+y), positive roll.
        let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a);
        let (m, _) = vision_position_estimate(
            &frames(),
            &pose(Isometry3::from_parts(Translation3::identity(), r)),
            0,
        );
        assert!(close(f64::from(m.roll), a), "{m:?}");
    }

    #[test]
    fn lever_arm_keeps_origin_at_start() {
        let cfg = MavlinkConfig {
            translation_body_rig_m: [0.2, 0.0, -0.1],
            ..MavlinkConfig::default()
        };
        let f = MountFrames::from_config(&cfg).unwrap();
        let t = f.ned_body(&Isometry3::identity());
        assert!(t.translation.vector.norm() < 1e-12);
        // Pure yaw of 90 deg about the body's z: the body origin swings around
        // the rig (camera 0) origin, which stays put.
        let r = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), FRAC_PI_2);
        let t = f.ned_body(&Isometry3::from_parts(Translation3::identity(), r));
        // Rig at body (0.2, 0, -0.1); body origin after yaw: rig - R*(0.2,0,-0.1).
        let expect = Vector3::new(0.2, 0.0, -0.1) - Vector3::new(0.0, 0.2, -0.1);
        assert!((t.translation.vector - expect).norm() < 1e-12, "{t:?}");
    }

    #[test]
    fn covariance_rotates_into_ned() {
        // Variances (x y z) = (0.01 0.02 0.03) in the rig world -> NED
        // (north = z, east = x, down = y) = (0.03 0.01 0.02).
        let p = pose(Isometry3::identity());
        let (m, flagged) = vision_position_estimate(&frames(), &p, 0);
        assert!(!flagged);
        let c = m.covariance;
        assert!(
            (c[0] - 0.03).abs() < 1e-7 && (c[6] - 0.01).abs() < 1e-7 && (c[11] - 0.02).abs() < 1e-7,
            "{c:?}"
        );
        // Angles (0.04 0.05 0.06) -> (0.06 0.04 0.05).
        assert!(
            (c[15] - 0.06).abs() < 1e-7
                && (c[18] - 0.04).abs() < 1e-7
                && (c[20] - 0.05).abs() < 1e-7,
            "{c:?}"
        );
    }

    #[test]
    fn covariance_never_nan() {
        let mut p = pose(Isometry3::identity());
        p.covariance[0] = f64::NAN;
        p.covariance[1] = f64::INFINITY;
        p.covariance[20] = -1.0;
        let (m, flagged) = vision_position_estimate(&frames(), &p, 0);
        assert!(flagged);
        assert!(
            m.covariance.iter().all(|v| v.is_finite()),
            "{:?}",
            m.covariance
        );
        for i in [0usize, 6, 11, 15, 18, 20] {
            assert!(m.covariance[i] >= 0.0);
        }
        let (o, _, flagged) = odometry(&frames(), &p, 0, None);
        assert!(flagged);
        assert!(o
            .pose_covariance
            .iter()
            .chain(o.velocity_covariance.iter())
            .all(|v| v.is_finite()));
    }

    #[test]
    fn odometry_velocity_in_body_frd() {
        let f = frames();
        let r = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), FRAC_PI_2);
        let mut p0 = pose(Isometry3::from_parts(Translation3::identity(), r));
        p0.timestamp_ns = 0;
        let (_, prev, _) = odometry(&f, &p0, 0, None);
        // 0.1 s later, 0.5 m further along the rig's forward axis (now east).
        let mut p1 = pose(
            Isometry3::from_parts(Translation3::identity(), r)
                * Isometry3::translation(0.0, 0.0, 0.5),
        );
        p1.timestamp_ns = 100_000_000;
        let (o, _, _) = odometry(&f, &p1, 100_000, Some(&prev));
        assert!(
            close(f64::from(o.vx), 5.0) && close(f64::from(o.vy), 0.0),
            "{o:?}"
        );
        assert!(close(f64::from(o.y), 0.5));
        assert_eq!(o.quality, 100);
        // After a reset the velocity is unknown.
        p1.reset_counter = 1;
        let (o, _, _) = odometry(&f, &p1, 100_000, Some(&prev));
        assert_eq!(o.vx, 0.0);
        assert_eq!(o.velocity_covariance[0], LARGE_VARIANCE);
    }

    #[test]
    fn timesync_filter_estimates_offset() {
        let mut f = TimeSyncFilter::default();
        let offset = 5_000_000_000i64;
        let mut last = 0;
        for k in 0..10i64 {
            let ts1 = 1_000_000_000 + k * 100_000_000;
            let now = ts1 + 2_000_000; // 2 ms round trip
            let tc1 = ts1 + 1_000_000 + offset;
            last = f.feed(tc1, ts1, now).unwrap();
        }
        assert!((last - offset).abs() < 1000, "{last}");
        assert!(
            f.feed(0, 0, 50_000_000).is_none(),
            "a 50 ms round trip is rejected"
        );
    }

    #[test]
    fn quality_follows_status() {
        let mut p = pose(Isometry3::identity());
        assert_eq!(quality(&p), 100);
        p.status = PoseStatus::OK | PoseStatus::DEGRADED;
        assert_eq!(quality(&p), 50);
        p.status = PoseStatus::LOST;
        assert_eq!(quality(&p), -1);
    }
}
