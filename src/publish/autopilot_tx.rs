//! The autopilot's side of the link, played by `spherevo feed --mavlink`:
//! HIGHRES_IMU from recorded or synthesised samples, TIMESYNC answers on
//! its own clock, a 1 Hz HEARTBEAT, and a log of the rate requests it gets.
//!
//! # Clock
//! The "autopilot" clock is this process's `CLOCK_MONOTONIC`: TIMESYNC
//! requests are answered with it (`tc1`, ns) and each HIGHRES_IMU carries
//! the time the sample is due on it (`time_usec`), so a receiver maps the
//! samples onto its own clock exactly as it would a real autopilot's.
//!
//! # Ids
//! System 1, component 1 (`MAV_COMP_ID_AUTOPILOT1`), `MAV_TYPE_QUADROTOR`,
//! `MAV_AUTOPILOT_GENERIC`: the receiver addresses its
//! SET_MESSAGE_INTERVAL requests here.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use mavlink::ardupilotmega::{
    HighresImuUpdatedFlags, MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavState, MavType,
    HEARTBEAT_DATA, HIGHRES_IMU_DATA, TIMESYNC_DATA,
};
use mavlink::MavHeader;

use super::link::{Link, LinkClient, LinkOptions, LinkStatsSnapshot, LinkUrl, Outbox};
use super::PublishError;
use crate::stream::{monotonic_ns, ImuSample};

/// What the fake autopilot heard and answered.
#[derive(Debug, Default)]
struct Counters {
    timesync_answered: AtomicU64,
    interval_requests: AtomicU64,
    /// Interval asked for HIGHRES_IMU, us (0: not asked).
    highres_interval_us: AtomicU64,
}

/// A plain copy of what the fake autopilot heard.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct AutopilotTxStats {
    pub timesync_answered: u64,
    pub interval_requests: u64,
    pub highres_interval_us: u64,
    pub imu_sent: u64,
}

struct Client {
    counters: Arc<Counters>,
    last_heartbeat: Option<Instant>,
}

impl LinkClient for Client {
    fn on_message(&mut self, h: &MavHeader, msg: &MavMessage, out: &mut Outbox) {
        match msg {
            MavMessage::TIMESYNC(t) if t.tc1 == 0 => {
                self.counters
                    .timesync_answered
                    .fetch_add(1, Ordering::Relaxed);
                out.push(MavMessage::TIMESYNC(TIMESYNC_DATA {
                    tc1: monotonic_ns() as i64,
                    ts1: t.ts1,
                    target_system: h.system_id,
                    target_component: h.component_id,
                }));
            }
            MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                self.counters
                    .interval_requests
                    .fetch_add(1, Ordering::Relaxed);
                if c.param1 == 105.0 && c.param2 > 0.0 {
                    self.counters
                        .highres_interval_us
                        .store(c.param2 as u64, Ordering::Relaxed);
                }
            }
            _ => {}
        }
    }

    fn tick(&mut self, now: Instant, out: &mut Outbox) {
        if self
            .last_heartbeat
            .is_none_or(|t| now.duration_since(t) >= Duration::from_secs(1))
        {
            self.last_heartbeat = Some(now);
            out.push(MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot: MavAutopilot::MAV_AUTOPILOT_GENERIC,
                base_mode: MavModeFlag::empty(),
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }));
        }
    }
}

/// The fake autopilot on a link.
pub struct AutopilotTx {
    link: Link,
    counters: Arc<Counters>,
    imu_sent: u64,
}

impl AutopilotTx {
    /// Opens `url` (serial or UDP, as [`LinkUrl`] spells it).
    pub fn open(url: &str) -> Result<Self, PublishError> {
        let parsed = LinkUrl::parse(url)?;
        let counters = Arc::new(Counters::default());
        let client = Client {
            counters: counters.clone(),
            last_heartbeat: None,
        };
        let opts = LinkOptions {
            system_id: 1,
            component_id: 1,
            queue: 256,
            ..LinkOptions::default()
        };
        let link = Link::open_client(&parsed, opts, Box::new(client))?;
        Ok(Self {
            link,
            counters,
            imu_sent: 0,
        })
    }

    /// Sends one sample stamped `due_ns` on this process's clock (module
    /// doc); `s.timestamp_ns` is ignored.
    pub fn send_imu(&mut self, s: &ImuSample, due_ns: u64) -> Result<(), PublishError> {
        let f = |v: f64| v as f32;
        self.link.send(&MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
            time_usec: due_ns / 1000,
            xacc: f(s.accel_m_s2.x),
            yacc: f(s.accel_m_s2.y),
            zacc: f(s.accel_m_s2.z),
            xgyro: f(s.gyro_rad_s.x),
            ygyro: f(s.gyro_rad_s.y),
            zgyro: f(s.gyro_rad_s.z),
            fields_updated: HighresImuUpdatedFlags::from_bits_retain(0x3F),
            ..Default::default()
        }))?;
        self.imu_sent += 1;
        Ok(())
    }

    pub fn stats(&self) -> AutopilotTxStats {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        AutopilotTxStats {
            timesync_answered: g(&self.counters.timesync_answered),
            interval_requests: g(&self.counters.interval_requests),
            highres_interval_us: g(&self.counters.highres_interval_us),
            imu_sent: self.imu_sent,
        }
    }

    pub fn link_stats(&self) -> LinkStatsSnapshot {
        self.link.stats()
    }

    /// Flushes (bounded) and closes the link.
    pub fn close(&mut self) {
        self.link.close();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::publish::autopilot_rx::ImuState;
    use crate::publish::{MavlinkConfig, MavlinkSink};
    use nalgebra::Vector3;

    /// The feed's autopilot and the daemon's receiver, over UDP loopback.
    #[test]
    fn the_receiver_gets_what_the_fake_autopilot_sends() {
        let port = std::net::UdpSocket::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let mut tx = AutopilotTx::open(&format!("udpin:127.0.0.1:{port}")).unwrap();
        let mut sink = MavlinkSink::open(
            &MavlinkConfig::default(),
            &format!("udpout:127.0.0.1:{port}"),
        )
        .unwrap();
        let mut rx = sink.take_imu().unwrap();
        let status = sink.imu_status().unwrap();
        let start = monotonic_ns();
        let sample = ImuSample {
            timestamp_ns: 0,
            gyro_rad_s: Vector3::new(0.1, 0.2, 0.3),
            accel_m_s2: Vector3::new(0.0, 0.0, -9.8),
        };
        // 1.5 s at 100 Hz, each stamped when due.
        for k in 0..150u64 {
            let due = start + k * 10_000_000;
            let now = monotonic_ns();
            if due > now {
                std::thread::sleep(Duration::from_nanos(due - now));
            }
            tx.send_imu(&sample, due).unwrap();
        }
        std::thread::sleep(Duration::from_millis(50));
        let mut got = Vec::new();
        rx.fill(monotonic_ns(), &mut got);
        let st = tx.stats();
        assert!(st.timesync_answered >= 3, "{st:?}");
        assert_eq!(st.highres_interval_us, 5000, "{st:?}");
        assert!(
            got.len() > 50,
            "{} samples, {:?}",
            got.len(),
            status.stats()
        );
        assert!((got[0].gyro_rad_s - sample.gyro_rad_s).norm() < 1e-6);
        assert_eq!(status.state(), ImuState::Ok);
        // Same clock on both ends: the mapped stamp is the due time.
        let last = got.last().unwrap().timestamp_ns;
        let due_last = start + 149 * 10_000_000;
        assert!(
            (last as i64 - due_last as i64).abs() < 2_000_000,
            "{last} vs {due_last}"
        );
        tx.close();
    }
}
