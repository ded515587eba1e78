//! Live cameras: V4L2 capture, the trigger, frame-set assembly, and the
//! V4L2 output side used to feed recorded bags into loopback devices.
//!
//! # Data flow
//! ```text
//! camera thread k: V4l2Camera (mmap stream, >= 4 buffers, bounded poll)
//!     --Frame{camera, sequence, timestamp_ns, mono8}-->  one bounded event channel
//! trigger thread (gpio mode): GPIO line pulses at `rate_hz`  --Pulse(t_ns)-->  same channel
//! caller of CameraSource::next_frame_set: Assembler (match by timestamp or by pulse,
//!     deadline, degraded/drop)  -->  FrameSet  -->  the pipeline
//! ```
//! Every wait is bounded: a camera that delivers nothing within its frame
//! timeout, or fails with ENODEV/EIO, is closed and reopened with
//! exponential backoff ([`source::Backoff`]) while the other cameras keep
//! running; sets assembled meanwhile lack that camera (a 0x0 image, see
//! [`FrameSet`](crate::pipeline::FrameSet)), so poses are flagged degraded.
//!
//! # Time
//! All timestamps are `CLOCK_MONOTONIC` nanoseconds. A buffer's timestamp is
//! used when its flags say it is monotonic, or when it is plausible as one
//! (v4l2loopback stamps with `ktime_get_ts64` but leaves the flags at
//! "unknown"); otherwise the dequeue time is used ([`v4l2::frame_time_ns`]).
//!
//! # `[trigger]` (this module's config table)
//! | key | meaning |
//! |---|---|
//! | `mode` | `"free-run"` (cameras run on their own clocks; frames are matched by timestamp) or `"gpio"` (a GPIO line is pulsed at `rate_hz`; frames are matched to pulses) |
//! | `chip`, `line` | GPIO character device (`/dev/gpiochip0` or `gpiochip0`) and line offset |
//! | `rate_hz` | trigger rate (also accepted as `rate`) |
//! | `pulse_us` | width of the active pulse |
//! | `max_skew_ms` | free-run: largest spread of the timestamps in one set; gpio: a frame may precede its pulse by this much |
//! | `deadline_ms` | how long after a set's reference time the assembler waits for the missing cameras |
//! | `on_missing` | `"degraded"`: emit the set without the missing cameras; `"drop"`: discard it |
//! | `frame_timeout_ms` | a camera silent this long is closed and reopened (with backoff) |

pub mod assemble;
pub mod device_error;
pub mod output;
pub mod source;
pub mod trigger;
pub mod v4l2;

use crate::stream::monotonic_ns;
pub use assemble::{Assembler, AssemblyStats, Frame};
pub use output::V4l2Output;
pub use source::{Backoff, CameraSource, CameraStats, CaptureOptions};
pub use trigger::Trigger;
pub use v4l2::{CaptureError, FrameMeta, V4l2Camera};

use serde::{Deserialize, Serialize};

/// How the cameras are synchronised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum TriggerMode {
    /// Cameras free-run; frames are matched by timestamp within `max_skew_ms`.
    #[default]
    FreeRun,
    /// A GPIO line is pulsed at `rate_hz`; frames are matched to pulses.
    Gpio,
}

/// What to do with a frame set some camera has not delivered by the deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum OnMissing {
    /// Emit it with a 0x0 image for each missing camera (poses degraded).
    #[default]
    Degraded,
    /// Discard it (counted).
    Drop,
}

/// `[trigger]`: camera synchronisation and frame-set assembly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TriggerConfig {
    pub mode: TriggerMode,
    /// GPIO chip: a path (`/dev/gpiochip0`) or a name (`gpiochip0`).
    pub chip: String,
    /// Line offset on the chip.
    pub line: u32,
    /// Trigger rate in gpio mode, Hz.
    #[serde(alias = "rate")]
    pub rate_hz: f64,
    /// Active pulse width, microseconds.
    pub pulse_us: u32,
    /// Largest timestamp spread of one set (free-run), or how far a frame
    /// may precede its pulse (gpio), milliseconds.
    pub max_skew_ms: f64,
    /// Wait for missing cameras at most this long after the set's reference
    /// time, milliseconds.
    pub deadline_ms: f64,
    pub on_missing: OnMissing,
    /// A camera silent this long is closed and reopened, milliseconds
    /// (several frame periods: a slow or paused source is not a lost one).
    pub frame_timeout_ms: f64,
}

impl Default for TriggerConfig {
    fn default() -> Self {
        Self {
            mode: TriggerMode::FreeRun,
            chip: "/dev/gpiochip0".into(),
            line: 0,
            rate_hz: 30.0,
            pulse_us: 1000,
            max_skew_ms: 10.0,
            deadline_ms: 100.0,
            on_missing: OnMissing::Degraded,
            frame_timeout_ms: 1000.0,
        }
    }
}

impl TriggerConfig {
    /// Checks values; the error names the key (`trigger.rate_hz`, ...).
    pub fn validate(&self) -> Result<(), (String, String)> {
        let err = |k: &str, m: String| Err((format!("trigger.{k}"), m));
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0 && self.rate_hz <= 1000.0) {
            return err("rate_hz", "expected a rate in (0, 1000] Hz".into());
        }
        if !(self.max_skew_ms.is_finite() && self.max_skew_ms > 0.0 && self.max_skew_ms <= 1000.0) {
            return err("max_skew_ms", "expected a skew in (0, 1000] ms".into());
        }
        if !(self.deadline_ms.is_finite()
            && self.deadline_ms >= self.max_skew_ms
            && self.deadline_ms <= 10_000.0)
        {
            return err(
                "deadline_ms",
                format!(
                    "expected a deadline in [max_skew_ms = {}, 10000] ms",
                    self.max_skew_ms
                ),
            );
        }
        if !(self.frame_timeout_ms.is_finite()
            && self.frame_timeout_ms >= 10.0
            && self.frame_timeout_ms <= 60_000.0)
        {
            return err(
                "frame_timeout_ms",
                "expected a timeout in [10, 60000] ms".into(),
            );
        }
        if self.mode == TriggerMode::Gpio {
            if self.chip.trim().is_empty() {
                return err("chip", "expected a GPIO chip path or name".into());
            }
            let period_us = 1e6 / self.rate_hz;
            if self.pulse_us == 0 || f64::from(self.pulse_us) >= period_us {
                return err(
                    "pulse_us",
                    format!("expected a pulse in (0, {period_us:.0}) us (the trigger period)"),
                );
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trigger_table_parses_and_rejects_unknown_keys() {
        let t: TriggerConfig = toml::from_str(
            "mode = \"gpio\"\nchip = \"gpiochip1\"\nline = 3\nrate = 20.0\non_missing = \"drop\"",
        )
        .unwrap();
        assert_eq!(t.mode, TriggerMode::Gpio);
        assert_eq!(t.rate_hz, 20.0);
        assert_eq!(t.on_missing, OnMissing::Drop);
        assert!(t.validate().is_ok());
        assert!(toml::from_str::<TriggerConfig>("mode = \"gpio\"\nrat = 1.0").is_err());
        assert!(toml::from_str::<TriggerConfig>("mode = \"hardware\"").is_err());
    }

    #[test]
    fn validation_names_the_key() {
        let t = TriggerConfig {
            deadline_ms: 1.0,
            ..Default::default()
        };
        assert_eq!(t.validate().unwrap_err().0, "trigger.deadline_ms");
        let t = TriggerConfig {
            mode: TriggerMode::Gpio,
            pulse_us: 40_000,
            ..Default::default()
        };
        assert_eq!(t.validate().unwrap_err().0, "trigger.pulse_us");
        let t = TriggerConfig {
            rate_hz: f64::NAN,
            ..Default::default()
        };
        assert_eq!(t.validate().unwrap_err().0, "trigger.rate_hz");
    }
}
