//! The camera trigger (`trigger.mode = "gpio"`): a GPIO line, requested as
//! an output through the kernel's GPIO character device (gpiocdev crate,
//! uAPI v2), is pulsed at `rate_hz`; each pulse's rising edge time
//! (`CLOCK_MONOTONIC`) is reported so frames can be matched to it
//! ([`Assembler`](super::Assembler)).
//!
//! # Timing
//! Pulses follow an absolute schedule `t_k = t_0 + k * period`, so sleep
//! jitter never accumulates; a tick missed by more than half a period (the
//! thread was descheduled) is skipped and counted rather than fired late
//! ([`next_tick`]). The reported time is read right after the line was set.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use gpiocdev::line::Value;

use super::{monotonic_ns, TriggerConfig};

/// Why the trigger could not start or stopped.
#[derive(Debug, thiserror::Error)]
pub enum TriggerError {
    #[error("trigger: GPIO {chip} line {line}: {source}")]
    Gpio {
        chip: PathBuf,
        line: u32,
        #[source]
        source: gpiocdev::Error,
    },
    #[error("trigger: cannot start its thread: {0}")]
    Thread(std::io::Error),
}

/// `chip` as a path: names such as `gpiochip0` live in `/dev`.
pub fn chip_path(chip: &str) -> PathBuf {
    if chip.contains('/') {
        PathBuf::from(chip)
    } else {
        PathBuf::from("/dev").join(chip)
    }
}

/// The index of the next tick of the schedule `start + k * period` to fire
/// at or after `now`, and how many ticks since `last` were skipped
/// (late by more than half a period).
pub fn next_tick(start_ns: u64, period_ns: u64, last: u64, now_ns: u64) -> (u64, u64) {
    let period = period_ns.max(1);
    let want = last + 1;
    let due = start_ns + want * period;
    if now_ns <= due + period / 2 {
        return (want, 0);
    }
    // The tick at or after now.
    let k = (now_ns - start_ns).div_ceil(period);
    (k, k - want)
}

/// A running trigger; stops (line inactive, released) on [`Trigger::stop`] or drop.
pub struct Trigger {
    stop: Arc<AtomicBool>,
    pulses: Arc<AtomicU64>,
    skipped: Arc<AtomicU64>,
    thread: Option<JoinHandle<Result<(), TriggerError>>>,
}

impl Trigger {
    /// Requests the line and starts pulsing; `on_pulse` gets each rising
    /// edge's `CLOCK_MONOTONIC` time (from the trigger thread; keep it short).
    pub fn start(
        cfg: &TriggerConfig,
        on_pulse: impl Fn(u64) + Send + 'static,
    ) -> Result<Self, TriggerError> {
        let chip = chip_path(&cfg.chip);
        let line = cfg.line;
        let c2 = chip.clone();
        let gpio_err = move |source| TriggerError::Gpio {
            chip: c2.clone(),
            line,
            source,
        };
        let req = gpiocdev::Request::builder()
            .on_chip(&chip)
            .with_consumer("spherevo-trigger")
            .with_line(line)
            .as_output(Value::Inactive)
            .request()
            .map_err(&gpio_err)?;
        let period_ns = (1e9 / cfg.rate_hz) as u64;
        let pulse = Duration::from_micros(u64::from(cfg.pulse_us));
        let stop = Arc::new(AtomicBool::new(false));
        let pulses = Arc::new(AtomicU64::new(0));
        let skipped = Arc::new(AtomicU64::new(0));
        let (s, p, k) = (stop.clone(), pulses.clone(), skipped.clone());
        let thread = std::thread::Builder::new()
            .name("trigger".into())
            .spawn(move || {
                let start = monotonic_ns();
                let mut tick = 0u64;
                let result = loop {
                    if s.load(Ordering::Relaxed) {
                        break Ok(());
                    }
                    if let Err(source) = req.set_value(line, Value::Active) {
                        break Err(gpio_err(source));
                    }
                    let t = monotonic_ns();
                    p.fetch_add(1, Ordering::Relaxed);
                    on_pulse(t);
                    std::thread::sleep(pulse);
                    if let Err(source) = req.set_value(line, Value::Inactive) {
                        break Err(gpio_err(source));
                    }
                    let (next, missed) = next_tick(start, period_ns, tick, monotonic_ns());
                    k.fetch_add(missed, Ordering::Relaxed);
                    tick = next;
                    let due = start + tick * period_ns;
                    let now = monotonic_ns();
                    if due > now {
                        std::thread::sleep(Duration::from_nanos(due - now));
                    }
                };
                let _ = req.set_value(line, Value::Inactive);
                result
            })
            .map_err(TriggerError::Thread)?;
        Ok(Self {
            stop,
            pulses,
            skipped,
            thread: Some(thread),
        })
    }

    /// Pulses fired so far.
    pub fn pulses(&self) -> u64 {
        self.pulses.load(Ordering::Relaxed)
    }

    /// Ticks skipped because the thread was late.
    pub fn skipped(&self) -> u64 {
        self.skipped.load(Ordering::Relaxed)
    }

    /// Whether the trigger thread is still pulsing.
    pub fn is_running(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Stops pulsing and returns the thread's error, if it failed.
    pub fn stop(&mut self) -> Result<(), TriggerError> {
        self.stop.store(true, Ordering::Relaxed);
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Ok(()), // a panicking on_pulse: nothing left to release
            None => Ok(()),
        }
    }
}

impl Drop for Trigger {
    fn drop(&mut self) {
        let _ = self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chip_names_resolve_under_dev() {
        assert_eq!(chip_path("gpiochip2"), PathBuf::from("/dev/gpiochip2"));
        assert_eq!(chip_path("/dev/gpiochip0"), PathBuf::from("/dev/gpiochip0"));
    }

    #[test]
    fn schedule_is_absolute_and_skips_late_ticks() {
        let p = 10;
        // On time or slightly late: the next tick.
        assert_eq!(next_tick(0, p, 0, 3), (1, 0));
        assert_eq!(next_tick(0, p, 0, 14), (1, 0));
        // Late by more than half a period: jump to the tick after now.
        assert_eq!(next_tick(0, p, 0, 16), (2, 1));
        assert_eq!(next_tick(100, p, 4, 100 + 93), (10, 5));
    }

    #[test]
    fn a_missing_chip_is_an_error_naming_it() {
        let cfg = TriggerConfig {
            mode: super::super::TriggerMode::Gpio,
            chip: "/nonexistent/gpiochip9".into(),
            ..Default::default()
        };
        let e = Trigger::start(&cfg, |_| {}).err().unwrap();
        assert!(e.to_string().contains("/nonexistent/gpiochip9"), "{e}");
    }
}
