//! The autopilot's IMU over the MAVLink link that carries the poses: its
//! samples, time-synced onto `CLOCK_MONOTONIC`, into `FrameSet::imu`.
//!
//! ```text
//! link thread:  HIGHRES_IMU | SCALED_IMU{,2,3} | RAW_IMU  -> ImuSample
//!               (time via TIMESYNC: timesync::ClockFit)   -> bounded queue
//!               ATTITUDE_QUATERNION                       -> latest attitude
//!               tick: TIMESYNC requests, SET_MESSAGE_INTERVAL (bounded retries)
//! source side:  ImuFillSource wraps the frame source: every frame set gets
//!               the samples stamped up to its timestamp
//! health line:  ImuStatus (ok / absent / stale / off, rate)
//! ```
//!
//! # Messages and units
//! - HIGHRES_IMU (#105): m/s^2 and rad/s, `time_usec` since the autopilot's
//!   boot. Only the IMU with `id` 0.
//! - SCALED_IMU (#26), SCALED_IMU2 (#116), SCALED_IMU3 (#129): mG and
//!   mrad/s (1 mG = 9.80665e-3 m/s^2), `time_boot_ms`.
//! - RAW_IMU (#27), `id` 0: **assumed scaled like SCALED_IMU** (mG,
//!   mrad/s), which is what ArduPilot sends (`accel * 1000 / GRAVITY_MSS`,
//!   `gyro * 1000`); the spec calls the values raw ADC counts, which no
//!   autopilot we target sends.
//!
//! The first of these kinds to arrive is used; HIGHRES_IMU replaces another
//! kind when it shows up (the better resolution), so samples never come
//! from two sensors at once. The vectors are in the autopilot's body FRD
//! frame, which is the IMU frame of `stream::imu` (its specific force at
//! rest is `(0, 0, -9.81)`).
//!
//! # Time
//! The stamps are on the autopilot's boot clock, which TIMESYNC maps onto
//! ours ([`super::timesync`]). TIMESYNC requests go out every 50 ms until
//! the map exists (three round trips), then at `timesync_hz`; samples
//! before it are dropped (`dropped_unsynced`). A sample not after the last
//! one kept is dropped (`dropped_out_of_order`).
//!
//! # Dropped samples
//! Non-finite values, `|gyro| > 100 rad/s` or `|accel| > 50 g` (beyond any
//! flight sensor's range), and HIGHRES_IMU without fresh gyro bits are
//! dropped and counted (`dropped_invalid`). A full queue drops its oldest
//! sample (`dropped_full`): a consumer that stalls gets recent data.
//!
//! # Rates
//! `MAV_CMD_SET_MESSAGE_INTERVAL` asks for HIGHRES_IMU at `rate_hz` and
//! ATTITUDE_QUATERNION at `attitude_rate_hz` at start, and again every
//! `request_retry_s` while no IMU sample arrives, at most `request_retries`
//! times in a row (each logged; the count restarts when samples arrive, so
//! an IMU that stops is asked for again). The target is the autopilot
//! whose HEARTBEAT was heard (else our system id, component 1).
//!
//! # Lock-free
//! The queue is a bounded crossbeam channel (a preallocated ring, no
//! allocation per sample); the counters are atomics. Only the attitude (at
//! ~50 Hz, read rarely) sits behind a mutex.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};
use mavlink::ardupilotmega::{
    MavAutopilot, MavCmd, MavMessage, MavResult, COMMAND_LONG_DATA, TIMESYNC_DATA,
};
use mavlink::MavHeader;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::link::{LinkClient, Outbox};
use super::timesync::ClockFit;
use crate::stream::{FrameSet, FrameSource, ImuSample, SourceError};
use crate::track::GrayImage;

/// Standard gravity (SCALED_IMU's mG), m/s^2.
pub const G: f64 = 9.80665;
/// Largest believable angular rate, rad/s.
pub const MAX_GYRO_RAD_S: f64 = 100.0;
/// Largest believable specific force, m/s^2 (50 g).
pub const MAX_ACCEL_M_S2: f64 = 50.0 * G;

/// MAVLink message ids asked for.
pub const HIGHRES_IMU_ID: u32 = 105;
pub const ATTITUDE_QUATERNION_ID: u32 = 31;

/// `[publish.mavlink.imu]`: the autopilot's IMU.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AutopilotImuConfig {
    /// Receive the IMU (and ask for it). Nothing changes on a link that
    /// never sends one: the frame sets carry no samples, the health line
    /// says `imu=absent`.
    pub enabled: bool,
    /// HIGHRES_IMU rate asked for, Hz.
    pub rate_hz: f64,
    /// ATTITUDE_QUATERNION rate asked for, Hz (0: not asked).
    pub attitude_rate_hz: f64,
    /// Ask again after this long without a sample, seconds.
    pub request_retry_s: f64,
    /// Requests in a row without an answer before giving up (logged).
    pub request_retries: u32,
    /// No sample for this long: `stale` in the health line, seconds.
    pub stale_after_s: f64,
    /// TIMESYNC round trips per second for the clock map.
    pub timesync_hz: f64,
    /// Samples buffered for the pipeline; beyond it the oldest is dropped.
    pub queue: usize,
}

impl Default for AutopilotImuConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            rate_hz: 200.0,
            attitude_rate_hz: 50.0,
            request_retry_s: 3.0,
            request_retries: 5,
            stale_after_s: 0.5,
            timesync_hz: 4.0,
            queue: 1024,
        }
    }
}

impl AutopilotImuConfig {
    /// Checks values; errors are `(key under publish.mavlink.imu, message)`.
    pub fn validate(&self) -> Result<(), (&'static str, &'static str)> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !(pos(self.rate_hz) && self.rate_hz <= 2000.0) {
            return Err(("rate_hz", "expected a rate in (0, 2000] Hz"));
        }
        if !(self.attitude_rate_hz.is_finite() && (0.0..=500.0).contains(&self.attitude_rate_hz)) {
            return Err(("attitude_rate_hz", "expected a rate in [0, 500] Hz"));
        }
        if !(pos(self.request_retry_s) && self.request_retry_s <= 600.0) {
            return Err(("request_retry_s", "expected (0, 600] seconds"));
        }
        if !(pos(self.stale_after_s) && self.stale_after_s <= 60.0) {
            return Err(("stale_after_s", "expected (0, 60] seconds"));
        }
        if !(pos(self.timesync_hz) && self.timesync_hz <= 100.0) {
            return Err(("timesync_hz", "expected a rate in (0, 100] Hz"));
        }
        if !(16..=65536).contains(&self.queue) {
            return Err(("queue", "expected 16..=65536 samples"));
        }
        Ok(())
    }
}

/// The autopilot's latest attitude (ATTITUDE_QUATERNION), for gravity
/// alignment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AutopilotAttitude {
    /// When it was valid, on the frame sets' clock (ns).
    pub timestamp_ns: u64,
    /// `q_ned_body`: body FRD to the autopilot's local NED.
    pub q_ned_body: UnitQuaternion<f64>,
    /// Body rates (FRD), rad/s.
    pub rates_rad_s: Vector3<f64>,
}

/// Counters, shared between the link thread and the readers.
#[derive(Debug, Default)]
struct Counters {
    accepted: AtomicU64,
    dropped_invalid: AtomicU64,
    dropped_unsynced: AtomicU64,
    dropped_out_of_order: AtomicU64,
    dropped_full: AtomicU64,
    rate_requests: AtomicU64,
    timesync_requests: AtomicU64,
    timesync_replies: AtomicU64,
    /// `CLOCK_MONOTONIC` ms + 1 of the last accepted sample (0: none).
    last_sample_ms: AtomicU64,
}

/// A plain copy of the counters (reports, tests).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct ImuRxStats {
    pub accepted: u64,
    pub dropped_invalid: u64,
    pub dropped_unsynced: u64,
    pub dropped_out_of_order: u64,
    pub dropped_full: u64,
    pub rate_requests: u64,
    pub timesync_requests: u64,
    pub timesync_replies: u64,
}

struct Shared {
    tx: Sender<ImuSample>,
    rx: Receiver<ImuSample>,
    counters: Counters,
    attitude: Mutex<Option<AutopilotAttitude>>,
    stale_after: Duration,
    clock_ns: fn() -> u64,
}

/// The IMU's state for the health line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ImuState {
    /// Not received (no MAVLink link, or `enabled = false`).
    #[default]
    Off,
    /// Enabled, no sample yet.
    Absent,
    /// Samples came, none for `stale_after_s`.
    Stale,
    Ok,
}

impl ImuState {
    pub fn as_str(self) -> &'static str {
        match self {
            ImuState::Off => "off",
            ImuState::Absent => "absent",
            ImuState::Stale => "stale",
            ImuState::Ok => "ok",
        }
    }
}

/// A reader of the IMU's state and counters (cheap to clone).
#[derive(Clone)]
pub struct ImuStatus(Arc<Shared>);

impl std::fmt::Debug for ImuStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_tuple("ImuStatus").field(&self.stats()).finish()
    }
}

impl ImuStatus {
    /// `ok`, `absent` or `stale` now.
    pub fn state(&self) -> ImuState {
        let c = &self.0.counters;
        match c.last_sample_ms.load(Ordering::Relaxed) {
            0 => ImuState::Absent,
            ms => {
                let now_ms = (self.0.clock_ns)() / 1_000_000 + 1;
                if now_ms.saturating_sub(ms) as u128 > self.0.stale_after.as_millis() {
                    ImuState::Stale
                } else {
                    ImuState::Ok
                }
            }
        }
    }

    pub fn stats(&self) -> ImuRxStats {
        let c = &self.0.counters;
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        ImuRxStats {
            accepted: g(&c.accepted),
            dropped_invalid: g(&c.dropped_invalid),
            dropped_unsynced: g(&c.dropped_unsynced),
            dropped_out_of_order: g(&c.dropped_out_of_order),
            dropped_full: g(&c.dropped_full),
            rate_requests: g(&c.rate_requests),
            timesync_requests: g(&c.timesync_requests),
            timesync_replies: g(&c.timesync_replies),
        }
    }

    /// The autopilot's latest attitude, if one arrived (time-synced).
    pub fn attitude(&self) -> Option<AutopilotAttitude> {
        *self.0.attitude.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// The consumer end: drains samples into frame sets (one per pipeline).
pub struct ImuReceiver {
    shared: Arc<Shared>,
    /// The first sample after the last frame set (kept for the next one).
    carry: Option<ImuSample>,
    last_frame_ns: Option<u64>,
    /// Samples at or before the previous frame set (arrived too late).
    late: u64,
}

impl std::fmt::Debug for ImuReceiver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ImuReceiver")
            .field("late", &self.late)
            .finish()
    }
}

impl ImuReceiver {
    /// Appends to `out` every queued sample stamped in `(previous frame
    /// set, frame_ns]`, oldest first; a later one waits for the next call,
    /// an earlier one (it arrived after its frame set) is dropped and
    /// counted ([`late`](Self::late)).
    pub fn fill(&mut self, frame_ns: u64, out: &mut Vec<ImuSample>) {
        let prev = self.last_frame_ns;
        let take = |s: ImuSample, out: &mut Vec<ImuSample>, late: &mut u64| {
            if prev.is_some_and(|p| s.timestamp_ns <= p) {
                *late += 1;
            } else {
                out.push(s);
            }
        };
        if let Some(s) = self.carry {
            if s.timestamp_ns > frame_ns {
                self.last_frame_ns = Some(frame_ns.max(prev.unwrap_or(0)));
                return;
            }
            self.carry = None;
            take(s, out, &mut self.late);
        }
        while let Ok(s) = self.shared.rx.try_recv() {
            if s.timestamp_ns > frame_ns {
                self.carry = Some(s);
                break;
            }
            take(s, out, &mut self.late);
        }
        self.last_frame_ns = Some(frame_ns.max(prev.unwrap_or(0)));
    }

    /// Samples dropped because their frame set had already gone.
    pub fn late(&self) -> u64 {
        self.late
    }

    pub fn status(&self) -> ImuStatus {
        ImuStatus(self.shared.clone())
    }
}

/// A frame source whose frame sets get the autopilot's IMU samples (when
/// the inner source gives none of its own, e.g. live cameras).
pub struct ImuFillSource<S> {
    inner: S,
    imu: Option<ImuReceiver>,
    /// Expected samples per frame set (the capacity given to an empty Vec).
    per_frame: usize,
}

impl<S: FrameSource> ImuFillSource<S> {
    /// `imu` None: the frame sets pass unchanged.
    pub fn new(inner: S, imu: Option<ImuReceiver>) -> Self {
        Self {
            inner,
            imu,
            per_frame: 32,
        }
    }

    pub fn receiver(&self) -> Option<&ImuReceiver> {
        self.imu.as_ref()
    }

    pub fn into_inner(self) -> S {
        self.inner
    }
}

impl<S: FrameSource> FrameSource for ImuFillSource<S> {
    fn next_frame_set(&mut self) -> Option<Result<FrameSet, SourceError>> {
        let mut next = self.inner.next_frame_set();
        if let (Some(Ok(fs)), Some(rx)) = (next.as_mut(), self.imu.as_mut()) {
            if fs.imu.is_empty() {
                if fs.imu.capacity() == 0 {
                    // One buffer per frame set (never per sample), sized to
                    // the rate seen so far.
                    fs.imu.reserve(self.per_frame);
                }
                rx.fill(fs.timestamp_ns, &mut fs.imu);
                self.per_frame = self.per_frame.max(fs.imu.len() + fs.imu.len() / 2);
            }
        }
        next
    }

    fn recycle(&mut self, camera: usize, image: GrayImage) {
        self.inner.recycle(camera, image)
    }
}

/// Which message the samples come from (module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImuKind {
    Highres,
    Scaled(u8),
    Raw,
}

/// One sample as the autopilot sent it: its clock (ns since its boot).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RemoteSample {
    pub kind: ImuKind,
    pub remote_ns: i64,
    pub gyro_rad_s: Vector3<f64>,
    pub accel_m_s2: Vector3<f64>,
}

fn scaled(xa: i16, ya: i16, za: i16, xg: i16, yg: i16, zg: i16) -> (Vector3<f64>, Vector3<f64>) {
    let a = Vector3::new(f64::from(xa), f64::from(ya), f64::from(za)) * (G * 1e-3);
    let g = Vector3::new(f64::from(xg), f64::from(yg), f64::from(zg)) * 1e-3;
    (g, a)
}

/// The IMU sample a message carries, in SI units (module doc), or None
/// for other messages (and other IMUs' HIGHRES_IMU / RAW_IMU).
pub fn remote_sample(msg: &MavMessage) -> Option<RemoteSample> {
    let (kind, remote_ns, (gyro, accel)) = match msg {
        MavMessage::HIGHRES_IMU(d) => {
            if d.id != 0 {
                return None;
            }
            let g = Vector3::new(f64::from(d.xgyro), f64::from(d.ygyro), f64::from(d.zgyro));
            let a = Vector3::new(f64::from(d.xacc), f64::from(d.yacc), f64::from(d.zacc));
            let bits = d.fields_updated.bits();
            if bits != 0 && bits & 0x38 != 0x38 {
                // Flags say the gyro is not fresh: a repeat, not a sample.
                return Some(RemoteSample {
                    kind: ImuKind::Highres,
                    remote_ns: -1,
                    gyro_rad_s: g,
                    accel_m_s2: a,
                });
            }
            (
                ImuKind::Highres,
                (d.time_usec as i64).saturating_mul(1000),
                (g, a),
            )
        }
        MavMessage::SCALED_IMU(d) => (
            ImuKind::Scaled(1),
            i64::from(d.time_boot_ms) * 1_000_000,
            scaled(d.xacc, d.yacc, d.zacc, d.xgyro, d.ygyro, d.zgyro),
        ),
        MavMessage::SCALED_IMU2(d) => (
            ImuKind::Scaled(2),
            i64::from(d.time_boot_ms) * 1_000_000,
            scaled(d.xacc, d.yacc, d.zacc, d.xgyro, d.ygyro, d.zgyro),
        ),
        MavMessage::SCALED_IMU3(d) => (
            ImuKind::Scaled(3),
            i64::from(d.time_boot_ms) * 1_000_000,
            scaled(d.xacc, d.yacc, d.zacc, d.xgyro, d.ygyro, d.zgyro),
        ),
        MavMessage::RAW_IMU(d) => {
            if d.id != 0 {
                return None;
            }
            (
                ImuKind::Raw,
                (d.time_usec as i64).saturating_mul(1000),
                scaled(d.xacc, d.yacc, d.zacc, d.xgyro, d.ygyro, d.zgyro),
            )
        }
        _ => return None,
    };
    Some(RemoteSample {
        kind,
        remote_ns,
        gyro_rad_s: gyro,
        accel_m_s2: accel,
    })
}

/// Whether a sample's values are finite and within a flight sensor's range.
pub fn plausible(gyro: &Vector3<f64>, accel: &Vector3<f64>) -> bool {
    gyro.iter().chain(accel.iter()).all(|v| v.is_finite())
        && gyro.norm() <= MAX_GYRO_RAD_S
        && accel.norm() <= MAX_ACCEL_M_S2
}

/// A COMMAND_LONG asking `target` to send message `msg_id` at `hz`.
pub fn set_message_interval(target: (u8, u8), msg_id: u32, hz: f64) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: msg_id as f32,
        param2: (1e6 / hz).round() as f32,
        command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        target_system: target.0,
        target_component: target.1,
        ..Default::default()
    })
}

/// The link-thread side: parses, maps, queues, asks (module doc).
pub struct AutopilotRx {
    shared: Arc<Shared>,
    cfg: AutopilotImuConfig,
    own: (u8, u8),
    target: (u8, u8),
    clock: ClockFit,
    kind: Option<ImuKind>,
    last_local_ns: i64,
    last_timesync: Option<Instant>,
    last_request: Option<Instant>,
    requests_unanswered: u32,
    gave_up: bool,
}

impl AutopilotRx {
    /// The receiver of `cfg` for a link whose own ids are `own` (our frames
    /// echoed back are ignored), on `clock_ns` (the frame sets' clock).
    pub fn new(
        cfg: &AutopilotImuConfig,
        own: (u8, u8),
        clock_ns: fn() -> u64,
    ) -> (Self, ImuReceiver) {
        let (tx, rx) = bounded(cfg.queue.max(1));
        let shared = Arc::new(Shared {
            tx,
            rx,
            counters: Counters::default(),
            attitude: Mutex::new(None),
            stale_after: Duration::from_secs_f64(cfg.stale_after_s),
            clock_ns,
        });
        let rxer = ImuReceiver {
            shared: shared.clone(),
            carry: None,
            last_frame_ns: None,
            late: 0,
        };
        (
            Self {
                shared,
                cfg: cfg.clone(),
                own,
                target: (own.0, 1),
                clock: ClockFit::default(),
                kind: None,
                last_local_ns: i64::MIN,
                last_timesync: None,
                last_request: None,
                requests_unanswered: 0,
                gave_up: false,
            },
            rxer,
        )
    }

    pub fn status(&self) -> ImuStatus {
        ImuStatus(self.shared.clone())
    }

    fn now_ns(&self) -> i64 {
        (self.shared.clock_ns)() as i64
    }

    fn push(&self, s: ImuSample) {
        let c = &self.shared.counters;
        let mut s = s;
        loop {
            match self.shared.tx.try_send(s) {
                Ok(()) => break,
                Err(TrySendError::Full(back)) => {
                    if self.shared.rx.try_recv().is_ok() {
                        c.dropped_full.fetch_add(1, Ordering::Relaxed);
                    }
                    s = back;
                }
                Err(TrySendError::Disconnected(_)) => return,
            }
        }
        c.accepted.fetch_add(1, Ordering::Relaxed);
        c.last_sample_ms
            .store((self.shared.clock_ns)() / 1_000_000 + 1, Ordering::Relaxed);
    }

    fn on_sample(&mut self, r: RemoteSample) {
        let c = &self.shared.counters;
        let bump = |a: &AtomicU64| {
            a.fetch_add(1, Ordering::Relaxed);
        };
        match self.kind {
            None => self.kind = Some(r.kind),
            Some(k) if k == r.kind => {}
            Some(_) if r.kind == ImuKind::Highres => {
                tracing::info!("autopilot IMU: HIGHRES_IMU arrived, using it from now on");
                self.kind = Some(r.kind);
            }
            Some(_) => return, // another sensor of the autopilot: not mixed in
        }
        if r.remote_ns < 0 || !plausible(&r.gyro_rad_s, &r.accel_m_s2) {
            bump(&c.dropped_invalid);
            return;
        }
        let Some(local) = self.clock.to_local(r.remote_ns) else {
            bump(&c.dropped_unsynced);
            return;
        };
        if local <= self.last_local_ns || local < 0 {
            bump(&c.dropped_out_of_order);
            return;
        }
        self.last_local_ns = local;
        self.requests_unanswered = 0;
        self.gave_up = false;
        self.push(ImuSample {
            timestamp_ns: local as u64,
            gyro_rad_s: r.gyro_rad_s,
            accel_m_s2: r.accel_m_s2,
        });
    }

    fn on_attitude(&mut self, d: &mavlink::ardupilotmega::ATTITUDE_QUATERNION_DATA) {
        let q = Quaternion::new(
            f64::from(d.q1),
            f64::from(d.q2),
            f64::from(d.q3),
            f64::from(d.q4),
        );
        let rates = Vector3::new(
            f64::from(d.rollspeed),
            f64::from(d.pitchspeed),
            f64::from(d.yawspeed),
        );
        let n = q.norm();
        if !(n.is_finite() && (0.5..2.0).contains(&n) && rates.iter().all(|v| v.is_finite())) {
            self.shared
                .counters
                .dropped_invalid
                .fetch_add(1, Ordering::Relaxed);
            return;
        }
        let Some(local) = self.clock.to_local(i64::from(d.time_boot_ms) * 1_000_000) else {
            return;
        };
        let att = AutopilotAttitude {
            timestamp_ns: local.max(0) as u64,
            q_ned_body: UnitQuaternion::from_quaternion(q),
            rates_rad_s: rates,
        };
        *self
            .shared
            .attitude
            .lock()
            .unwrap_or_else(|e| e.into_inner()) = Some(att);
    }

    fn request_rates(&mut self, now: Instant, out: &mut Outbox) {
        self.last_request = Some(now);
        self.requests_unanswered += 1;
        out.push(set_message_interval(
            self.target,
            HIGHRES_IMU_ID,
            self.cfg.rate_hz,
        ));
        if self.cfg.attitude_rate_hz > 0.0 {
            out.push(set_message_interval(
                self.target,
                ATTITUDE_QUATERNION_ID,
                self.cfg.attitude_rate_hz,
            ));
        }
        self.shared
            .counters
            .rate_requests
            .fetch_add(1, Ordering::Relaxed);
        tracing::info!(
            target_system = self.target.0,
            target_component = self.target.1,
            rate_hz = self.cfg.rate_hz,
            attempt = self.requests_unanswered,
            "autopilot IMU: asking for HIGHRES_IMU and ATTITUDE_QUATERNION (SET_MESSAGE_INTERVAL)"
        );
    }
}

impl LinkClient for AutopilotRx {
    fn on_message(&mut self, h: &MavHeader, msg: &MavMessage, _out: &mut Outbox) {
        if (h.system_id, h.component_id) == self.own {
            return; // our own frame echoed back
        }
        match msg {
            MavMessage::TIMESYNC(d) if d.tc1 != 0 => {
                let now = self.now_ns();
                if self.clock.feed(d.tc1, d.ts1, now) {
                    self.shared
                        .counters
                        .timesync_replies
                        .fetch_add(1, Ordering::Relaxed);
                }
            }
            MavMessage::HEARTBEAT(d) if d.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID => {
                self.target = (h.system_id, h.component_id);
            }
            MavMessage::ATTITUDE_QUATERNION(d) => self.on_attitude(d),
            MavMessage::COMMAND_ACK(d) if d.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                if d.result != MavResult::MAV_RESULT_ACCEPTED {
                    tracing::warn!(
                        result = ?d.result,
                        "autopilot IMU: SET_MESSAGE_INTERVAL refused"
                    );
                }
            }
            _ => {
                if let Some(r) = remote_sample(msg) {
                    self.on_sample(r);
                }
            }
        }
    }

    fn tick(&mut self, now: Instant, out: &mut Outbox) {
        // Quick round trips until the clock map exists (samples before it
        // are dropped), then `timesync_hz`.
        let period = if self.clock.line().is_none() {
            Duration::from_millis(50).min(Duration::from_secs_f64(1.0 / self.cfg.timesync_hz))
        } else {
            Duration::from_secs_f64(1.0 / self.cfg.timesync_hz)
        };
        if self
            .last_timesync
            .is_none_or(|t| now.duration_since(t) >= period)
        {
            self.last_timesync = Some(now);
            out.push(MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1: 0,
                ts1: self.now_ns(),
                target_system: 0,
                target_component: 0,
            }));
            self.shared
                .counters
                .timesync_requests
                .fetch_add(1, Ordering::Relaxed);
        }
        let retry = Duration::from_secs_f64(self.cfg.request_retry_s);
        let quiet = match self.shared.counters.last_sample_ms.load(Ordering::Relaxed) {
            0 => true,
            ms => {
                let now_ms = (self.shared.clock_ns)() / 1_000_000 + 1;
                now_ms.saturating_sub(ms) as u128 > retry.as_millis()
            }
        };
        if !quiet
            || self
                .last_request
                .is_some_and(|t| now.duration_since(t) < retry)
        {
            return;
        }
        if self.requests_unanswered < self.cfg.request_retries {
            self.request_rates(now, out);
        } else if !self.gave_up {
            self.gave_up = true;
            tracing::warn!(
                requests = self.requests_unanswered,
                "autopilot IMU: no sample after {} requests; running on vision alone",
                self.requests_unanswered
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::ardupilotmega::{HighresImuUpdatedFlags, HIGHRES_IMU_DATA, SCALED_IMU_DATA};

    fn fake_clock() -> u64 {
        1_000_000_000
    }

    fn hdr() -> MavHeader {
        MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        }
    }

    fn highres(t_us: u64, gz: f32) -> MavMessage {
        MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
            time_usec: t_us,
            xacc: 0.0,
            yacc: 0.0,
            zacc: -9.81,
            zgyro: gz,
            fields_updated: HighresImuUpdatedFlags::from_bits_retain(0x3F),
            ..Default::default()
        })
    }

    /// Three zero-RTT round trips: autopilot clock = ours - 0.5 s.
    fn synced() -> (AutopilotRx, ImuReceiver) {
        let (mut rx, r) = AutopilotRx::new(&AutopilotImuConfig::default(), (1, 197), fake_clock);
        for _ in 0..3 {
            let ts1 = fake_clock() as i64;
            rx.clock.feed(ts1 - 500_000_000, ts1, ts1);
        }
        (rx, r)
    }

    #[test]
    fn units_of_each_message() {
        let s = remote_sample(&highres(2_000, 1.5)).unwrap();
        assert_eq!((s.kind, s.remote_ns), (ImuKind::Highres, 2_000_000));
        assert!((s.gyro_rad_s.z - 1.5).abs() < 1e-6 && (s.accel_m_s2.z + 9.81).abs() < 1e-5);
        let m = MavMessage::SCALED_IMU(SCALED_IMU_DATA {
            time_boot_ms: 7,
            zacc: -1000,
            xgyro: 250,
            ..Default::default()
        });
        let s = remote_sample(&m).unwrap();
        assert_eq!(s.remote_ns, 7_000_000);
        assert!((s.accel_m_s2.z + G).abs() < 1e-9, "{s:?}");
        assert!((s.gyro_rad_s.x - 0.25).abs() < 1e-12);
    }

    #[test]
    fn samples_are_mapped_queued_and_bad_ones_counted() {
        let (mut rx, mut r) = synced();
        let mut out = Outbox::default();
        // Autopilot time 0.6 s = our 1.1 s.
        rx.on_message(&hdr(), &highres(600_000, 0.1), &mut out);
        rx.on_message(&hdr(), &highres(605_000, f32::NAN), &mut out);
        rx.on_message(&hdr(), &highres(606_000, 500.0), &mut out);
        rx.on_message(&hdr(), &highres(600_000, 0.2), &mut out); // repeat stamp
        rx.on_message(&hdr(), &highres(610_000, 0.3), &mut out);
        let st = rx.status().stats();
        assert_eq!(
            (st.accepted, st.dropped_invalid, st.dropped_out_of_order),
            (2, 2, 1)
        );
        let mut v = Vec::new();
        r.fill(1_105_000_000, &mut v);
        assert_eq!(v.len(), 1);
        assert_eq!(v[0].timestamp_ns, 1_100_000_000);
        // The later one waits for the next frame set.
        r.fill(1_200_000_000, &mut v);
        assert_eq!(v.len(), 2);
        assert_eq!(v[1].timestamp_ns, 1_110_000_000);
        assert!((v[1].gyro_rad_s.z - 0.3).abs() < 1e-6);
    }

    #[test]
    fn unsynced_samples_are_dropped_and_rates_requested_with_bounded_retries() {
        let cfg = AutopilotImuConfig {
            request_retries: 2,
            request_retry_s: 0.01,
            ..Default::default()
        };
        let (mut rx, _r) = AutopilotRx::new(&cfg, (1, 197), fake_clock);
        let mut out = Outbox::default();
        rx.on_message(&hdr(), &highres(1, 0.0), &mut out);
        assert_eq!(rx.status().stats().dropped_unsynced, 1);
        let t0 = Instant::now();
        rx.tick(t0, &mut out);
        let msgs: Vec<MavMessage> = out.drain().collect();
        assert!(matches!(msgs[0], MavMessage::TIMESYNC(_)));
        let MavMessage::COMMAND_LONG(c) = &msgs[1] else {
            panic!("{msgs:?}");
        };
        assert_eq!(c.command, MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL);
        assert_eq!((c.param1, c.param2), (105.0, 5000.0));
        assert_eq!((c.target_system, c.target_component), (1, 1));
        for k in 1..10 {
            rx.tick(t0 + Duration::from_millis(20 * k), &mut out);
            out.drain().for_each(drop);
        }
        assert_eq!(rx.status().stats().rate_requests, 2, "bounded retries");
        assert_eq!(rx.status().state(), ImuState::Absent);
    }

    #[test]
    fn a_fill_without_samples_keeps_the_later_ones() {
        let (mut rx, mut r) = synced();
        let mut out = Outbox::default();
        rx.on_message(&hdr(), &highres(700_000, 0.0), &mut out); // our 1.2 s
        let mut v = Vec::new();
        r.fill(1_000_000_000, &mut v);
        r.fill(1_100_000_000, &mut v);
        assert!(v.is_empty());
        r.fill(1_200_000_000, &mut v);
        assert_eq!(v.len(), 1);
        assert_eq!(r.late(), 0);
    }
}
