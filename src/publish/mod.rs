//! Pose publishers: iceoryx2 shared memory for processes on the vehicle
//! ([`ipc`]) and MAVLink for the autopilot ([`mavlink`] over [`link`]).
//!
//! Both implement [`crate::pipeline::PoseSink`], so `replay` and the daemon
//! drive them the same way. Neither blocks the pipeline: the iceoryx2
//! publisher overwrites the oldest sample of a slow subscriber, and MAVLink
//! frames go through a bounded queue to a link thread that drops the oldest
//! frame (and counts it) when the port cannot keep up or is gone. Neither
//! fails it either: an iceoryx2 service another process created with other
//! settings is opened with those, one that cannot be opened leaves the
//! iceoryx2 sink degraded and retrying while MAVLink goes on (see
//! [`ipc`], Robustness; the health line's `ipc` field).
//!
//! # Configuration (`[publish.ipc]`, `[publish.mavlink]`)
//! Every key has a default; unknown keys are errors naming the key, and
//! [`PublishConfig::validate`] names the key of a bad value
//! (`publish.mavlink.url`, ...). `--ipc` and `--mavlink URL` on the command
//! line switch the publishers on over the file's settings ([`sinks`]).
//!
//! # Scale
//! Positions carry the scale fixed by `estimator.initial_baseline_m` (the
//! length given to the first motion, Sec. IV-B): the trajectory is known up
//! to scale until a metric source is added, and the pose's scale-unobserved
//! status bit says when not even the structure carries it forward.

pub mod autopilot_rx;
pub mod autopilot_tx;
pub mod ipc;
pub mod link;
pub mod mavlink;
pub mod rig_pose;
pub mod timesync;

use serde::{Deserialize, Serialize};

pub use autopilot_rx::{
    AutopilotAttitude, AutopilotImuConfig, ImuFillSource, ImuReceiver, ImuState, ImuStatus,
};
pub use ipc::{IpcSink, IpcState, IpcStatus, IpcSubscriber};
pub use link::{Link, LinkStats, LinkUrl};
pub use mavlink::{MavlinkSink, MountFrames};
pub use rig_pose::RigPose;

use crate::stream::PoseSink;

/// Errors of the publishers, naming the service, URL or device.
#[derive(Debug, thiserror::Error)]
pub enum PublishError {
    #[error("iceoryx2: {0}")]
    Ipc(String),
    #[error("MAVLink URL `{url}`: {message}")]
    Url { url: String, message: String },
    #[error("serial device `{device}`: {message}")]
    Serial { device: String, message: String },
    #[error("UDP `{address}`: {message}")]
    Udp { address: String, message: String },
    #[error("MAVLink link thread: {0}")]
    Thread(String),
}

/// `[publish]`: the two publisher tables.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct PublishConfig {
    pub ipc: IpcConfig,
    pub mavlink: MavlinkConfig,
}

/// `[publish.ipc]`: the iceoryx2 pose service.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IpcConfig {
    /// Publish (also switched on by `--ipc`).
    pub enabled: bool,
    /// iceoryx2 service name.
    pub service: String,
    /// Samples buffered per subscriber before its oldest is overwritten.
    pub subscriber_buffer: usize,
    /// Samples a subscriber receives when it connects late.
    pub history: usize,
    pub max_subscribers: usize,
    pub max_publishers: usize,
}

impl Default for IpcConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            service: "spherevo/pose".into(),
            subscriber_buffer: 16,
            history: 1,
            max_subscribers: 8,
            max_publishers: 2,
        }
    }
}

/// `[publish.mavlink]`: messages to the autopilot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MavlinkConfig {
    /// `serial:/dev/ttyS1:921600`, `serial:/dev/ttyS1` (921600),
    /// `udpout:HOST:PORT`, `udpin:ADDR:PORT`; empty = off (`--mavlink URL`
    /// overrides).
    pub url: String,
    /// Our system id (the autopilot's, as a companion computer).
    pub system_id: u8,
    /// Our component id (197 = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY).
    pub component_id: u8,
    /// Send VISION_POSITION_ESTIMATE (#102) per pose.
    pub vision_position_estimate: bool,
    /// Also send ODOMETRY (#331) per pose (velocity and quality).
    pub odometry: bool,
    /// HEARTBEAT rate while healthy, Hz.
    pub heartbeat_hz: f64,
    /// A pose older than this (s) makes the pipeline unhealthy: no heartbeat.
    pub healthy_timeout_s: f64,
    /// Map `usec` to the autopilot's clock with TIMESYNC.
    pub timesync: bool,
    /// Interval between TIMESYNC requests, seconds.
    pub timesync_interval_s: f64,
    /// Frames queued for the link thread; beyond it the oldest is dropped.
    pub queue: usize,
    /// First and longest wait before reopening a lost port, seconds.
    pub reconnect_min_s: f64,
    pub reconnect_max_s: f64,
    /// `R_body_rig`, row-major: rig-frame vectors into the body FRD frame.
    /// Default: camera 0 looks forward, its x right, y down (z -> forward,
    /// x -> right, y -> down).
    pub rotation_body_rig: [[f64; 3]; 3],
    /// Rig origin (camera 0) in the body frame, metres.
    pub translation_body_rig_m: [f64; 3],
    /// `[publish.mavlink.imu]`: the autopilot's IMU on this link.
    pub imu: AutopilotImuConfig,
}

impl Default for MavlinkConfig {
    fn default() -> Self {
        Self {
            url: String::new(),
            system_id: 1,
            component_id: 197,
            vision_position_estimate: true,
            odometry: false,
            heartbeat_hz: 1.0,
            healthy_timeout_s: 0.5,
            timesync: true,
            timesync_interval_s: 0.5,
            queue: 64,
            reconnect_min_s: 0.1,
            reconnect_max_s: 2.0,
            rotation_body_rig: [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            translation_body_rig_m: [0.0; 3],
            imu: AutopilotImuConfig::default(),
        }
    }
}

impl PublishConfig {
    /// Checks values; errors are `(key, message)` with the full dotted key.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let err = |k: &str, m: &str| Err((format!("publish.{k}"), m.to_string()));
        let i = &self.ipc;
        if i.service.trim().is_empty() || i.service.len() > 255 {
            return err("ipc.service", "expected a non-empty service name");
        }
        if !(1..=4096).contains(&i.subscriber_buffer) {
            return err("ipc.subscriber_buffer", "expected 1..=4096 samples");
        }
        if i.history > i.subscriber_buffer {
            return err("ipc.history", "expected at most subscriber_buffer samples");
        }
        if !(1..=64).contains(&i.max_subscribers) {
            return err("ipc.max_subscribers", "expected 1..=64");
        }
        if !(1..=16).contains(&i.max_publishers) {
            return err("ipc.max_publishers", "expected 1..=16");
        }
        let m = &self.mavlink;
        if !m.url.is_empty() {
            if let Err(e) = LinkUrl::parse(&m.url) {
                return Err(("publish.mavlink.url".into(), e.to_string()));
            }
        }
        if m.system_id == 0 {
            return err("mavlink.system_id", "expected 1..=255 (0 is broadcast)");
        }
        if m.component_id == 0 {
            return err("mavlink.component_id", "expected 1..=255 (0 is broadcast)");
        }
        if !(m.heartbeat_hz.is_finite() && m.heartbeat_hz > 0.0 && m.heartbeat_hz <= 50.0) {
            return err("mavlink.heartbeat_hz", "expected a rate in (0, 50] Hz");
        }
        if !(m.healthy_timeout_s.is_finite() && m.healthy_timeout_s > 0.0) {
            return err(
                "mavlink.healthy_timeout_s",
                "expected a positive time in seconds",
            );
        }
        if !(m.timesync_interval_s.is_finite() && m.timesync_interval_s >= 0.01) {
            return err("mavlink.timesync_interval_s", "expected at least 0.01 s");
        }
        if !(1..=4096).contains(&m.queue) {
            return err("mavlink.queue", "expected 1..=4096 frames");
        }
        if !(m.reconnect_min_s.is_finite()
            && m.reconnect_min_s > 0.0
            && m.reconnect_max_s.is_finite()
            && m.reconnect_max_s >= m.reconnect_min_s)
        {
            return err(
                "mavlink.reconnect_min_s",
                "expected 0 < reconnect_min_s <= reconnect_max_s",
            );
        }
        if MountFrames::from_config(m).is_none() {
            return err(
                "mavlink.rotation_body_rig",
                "expected a proper rotation matrix (orthonormal within 1e-6, determinant +1)",
            );
        }
        if m.translation_body_rig_m
            .iter()
            .any(|v| !v.is_finite() || v.abs() > 100.0)
        {
            return err(
                "mavlink.translation_body_rig_m",
                "expected a finite offset in metres",
            );
        }
        if let Err((k, msg)) = m.imu.validate() {
            return Err((format!("publish.mavlink.imu.{k}"), msg.to_string()));
        }
        Ok(())
    }
}

/// What [`publishers`] opened.
pub struct Publishers {
    pub sinks: Vec<Box<dyn PoseSink + Send>>,
    /// The iceoryx2 publisher's state (`off` when not switched on).
    pub ipc: IpcStatus,
    /// The autopilot's IMU, when MAVLink is on with `imu.enabled`.
    pub imu: Option<ImuReceiver>,
    pub imu_status: Option<ImuStatus>,
}

/// [`sinks_with_status`], and the autopilot's IMU from the MAVLink link
/// (for [`ImuFillSource`] and the health line).
pub fn publishers(
    cfg: &PublishConfig,
    mavlink_url: Option<&str>,
    ipc: bool,
) -> Result<Publishers, PublishError> {
    let mut sinks: Vec<Box<dyn PoseSink + Send>> = Vec::new();
    let mut status = IpcStatus::new();
    if ipc || cfg.ipc.enabled {
        let sink = IpcSink::open_or_degraded(&cfg.ipc)?;
        status = sink.status();
        sinks.push(Box::new(sink));
    }
    let url = mavlink_url.unwrap_or(cfg.mavlink.url.as_str());
    let (mut imu, mut imu_status) = (None, None);
    if !url.is_empty() {
        let mut sink = MavlinkSink::open(&cfg.mavlink, url)?;
        imu = sink.take_imu();
        imu_status = sink.imu_status();
        sinks.push(Box::new(sink));
    }
    Ok(Publishers {
        sinks,
        ipc: status,
        imu,
        imu_status,
    })
}

/// The publishers switched on by the config or the command line:
/// iceoryx2 when `ipc` or `[publish.ipc] enabled`, MAVLink when
/// `mavlink_url` is given or `[publish.mavlink] url` is set (the command
/// line wins). Opening MAVLink fails with an error naming the URL or device
/// (a serial device that does not exist is an error here; one that vanishes
/// later is reopened by the link thread). The iceoryx2 publisher never
/// fails here (only an invalid service name does): a service that cannot be
/// opened gives a degraded sink that retries ([`IpcSink::open_or_degraded`]),
/// so MAVLink goes on whatever the other iceoryx2 processes do.
pub fn sinks(
    cfg: &PublishConfig,
    mavlink_url: Option<&str>,
    ipc: bool,
) -> Result<Vec<Box<dyn PoseSink + Send>>, PublishError> {
    sinks_with_status(cfg, mavlink_url, ipc).map(|(v, _)| v)
}

/// [`sinks`], and the state of the iceoryx2 publisher for the health line
/// (`off` when it is not switched on).
pub fn sinks_with_status(
    cfg: &PublishConfig,
    mavlink_url: Option<&str>,
    ipc: bool,
) -> Result<(Vec<Box<dyn PoseSink + Send>>, IpcStatus), PublishError> {
    publishers(cfg, mavlink_url, ipc).map(|p| (p.sinks, p.ipc))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate() {
        assert_eq!(PublishConfig::default().validate(), Ok(()));
    }

    #[test]
    fn bad_values_name_their_key() {
        let mut c = PublishConfig::default();
        c.mavlink.url = "tcp:1.2.3.4".into();
        assert_eq!(c.validate().unwrap_err().0, "publish.mavlink.url");
        let mut c = PublishConfig::default();
        c.mavlink.rotation_body_rig[0][0] = 2.0;
        assert_eq!(
            c.validate().unwrap_err().0,
            "publish.mavlink.rotation_body_rig"
        );
        let mut c = PublishConfig::default();
        c.ipc.history = 100;
        assert_eq!(c.validate().unwrap_err().0, "publish.ipc.history");
        let mut c = PublishConfig::default();
        c.mavlink.heartbeat_hz = f64::NAN;
        assert_eq!(c.validate().unwrap_err().0, "publish.mavlink.heartbeat_hz");
    }

    #[test]
    fn unknown_key_is_rejected() {
        let e = toml::from_str::<PublishConfig>("[mavlink]\nurll = \"x\"\n").unwrap_err();
        assert!(e.to_string().contains("urll"), "{e}");
    }

    #[test]
    fn no_publisher_without_config() {
        let v = sinks(&PublishConfig::default(), None, false).unwrap();
        assert!(v.is_empty());
    }

    #[test]
    fn missing_serial_device_is_named() {
        let e = sinks(
            &PublishConfig::default(),
            Some("serial:/dev/nonexistent-spherevo-tty:921600"),
            false,
        )
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
        assert!(e.contains("/dev/nonexistent-spherevo-tty"), "{e}");
    }
}
