//! systemd readiness and watchdog (`sd_notify(3)`), through the sd-notify
//! crate: one datagram per state change to the unix socket named by
//! `NOTIFY_SOCKET`.
//!
//! # Protocol, as the service uses it
//! - `READY=1` once, when the first frame set has gone through the whole
//!   pipeline (its pose was published): `Type=notify` units are "started"
//!   only then, so `systemctl start` waits for a working pipeline.
//! - `WATCHDOG=1` from the publish path only, and only for a *fresh* pose
//!   (its latency below the watchdog interval), at most every half interval.
//!   A stalled camera, a dead stage or a pipeline that fell far behind stops
//!   the pings, and systemd restarts the unit after `WatchdogSec`
//!   (`Restart=on-failure`). The interval is `WATCHDOG_USEC`, which systemd
//!   sets from `WatchdogSec`; when `WATCHDOG_PID` is set it must be ours
//!   (else the variables were inherited from a parent service).
//! - `STATUS=...`: the last health line, shown by `systemctl status`.
//! - `STOPPING=1` when a stop begins (signal, or the source ended).
//!
//! Outside systemd (`NOTIFY_SOCKET` unset) every call is a no-op. A failed
//! send is logged once at warn level and never stops the pipeline.

use std::time::{Duration, Instant};

use sd_notify::NotifyState;

/// Reads the watchdog interval: `WATCHDOG_USEC` (> 0), for this process if
/// `WATCHDOG_PID` is set.
pub fn watchdog_interval_from_env() -> Option<Duration> {
    let usec: u64 = std::env::var("WATCHDOG_USEC").ok()?.trim().parse().ok()?;
    if let Ok(pid) = std::env::var("WATCHDOG_PID") {
        if pid.trim().parse::<u32>().ok()? != std::process::id() {
            return None;
        }
    }
    (usec > 0).then(|| Duration::from_micros(usec))
}

/// Whether a notify socket is configured (running under systemd with
/// `Type=notify`, or a test that set one).
pub fn enabled() -> bool {
    std::env::var_os("NOTIFY_SOCKET").is_some_and(|s| !s.is_empty())
}

/// Sends states; a failure is reported (the caller logs it).
fn send(states: &[NotifyState]) -> std::io::Result<()> {
    sd_notify::notify(false, states)
}

/// The service's notifications: readiness, watchdog, status.
#[derive(Debug)]
pub struct Notifier {
    enabled: bool,
    watchdog: Option<Duration>,
    ready_sent: bool,
    last_ping: Option<Instant>,
    warned: bool,
    pings: u64,
}

impl Notifier {
    /// From `NOTIFY_SOCKET` and `WATCHDOG_USEC`/`WATCHDOG_PID`.
    pub fn from_env() -> Self {
        Self::new(enabled(), watchdog_interval_from_env())
    }

    /// Sends nothing.
    pub fn disabled() -> Self {
        Self::new(false, None)
    }

    fn new(enabled: bool, watchdog: Option<Duration>) -> Self {
        Self {
            enabled,
            watchdog: if enabled { watchdog } else { None },
            ready_sent: false,
            last_ping: None,
            warned: false,
            pings: 0,
        }
    }

    pub fn watchdog_interval(&self) -> Option<Duration> {
        self.watchdog
    }

    /// Watchdog pings sent so far.
    pub fn pings(&self) -> u64 {
        self.pings
    }

    fn send(&mut self, states: &[NotifyState]) {
        if !self.enabled {
            return;
        }
        if let Err(e) = send(states) {
            if !self.warned {
                self.warned = true;
                tracing::warn!("systemd notification failed (further failures not logged): {e}");
            }
        }
    }

    /// A pose was published with this latency: `READY=1` the first time,
    /// `WATCHDOG=1` if the pose is fresh and half an interval has passed.
    pub fn pose_published(&mut self, latency: Duration, now: Instant) {
        if !self.enabled {
            return;
        }
        if !self.ready_sent {
            self.ready_sent = true;
            self.send(&[NotifyState::Ready]);
        }
        let Some(interval) = self.watchdog else {
            return;
        };
        if latency >= interval {
            return;
        }
        if self
            .last_ping
            .is_none_or(|t| now.duration_since(t) >= interval / 2)
        {
            self.last_ping = Some(now);
            self.pings += 1;
            self.send(&[NotifyState::Watchdog]);
        }
    }

    /// `STATUS=...` (shown by `systemctl status`).
    pub fn status(&mut self, text: &str) {
        self.send(&[NotifyState::Status(text)]);
    }

    /// `STOPPING=1`.
    pub fn stopping(&mut self) {
        self.send(&[NotifyState::Stopping]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn watchdog_pings_only_fresh_poses_at_half_the_interval() {
        // Enabled without a socket in the environment: sd-notify's send is a
        // no-op, the pacing logic runs.
        let mut n = Notifier::new(true, Some(Duration::from_millis(200)));
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        n.pose_published(ms(5), t0);
        assert_eq!(n.pings(), 1);
        n.pose_published(ms(5), t0 + ms(50));
        assert_eq!(n.pings(), 1, "too soon");
        n.pose_published(ms(300), t0 + ms(150));
        assert_eq!(n.pings(), 1, "a stale pose is no sign of health");
        n.pose_published(ms(5), t0 + ms(160));
        assert_eq!(n.pings(), 2);
        let mut off = Notifier::disabled();
        off.pose_published(ms(1), t0);
        assert_eq!((off.pings(), off.watchdog_interval()), (0, None));
    }
}
