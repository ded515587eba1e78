//! The autopilot's clock on the companion's: an offset + drift line fitted
//! to TIMESYNC round trips, so autopilot-stamped messages (HIGHRES_IMU's
//! `time_usec`, SCALED_IMU's `time_boot_ms`) land on `CLOCK_MONOTONIC`, the
//! frame sets' clock.
//!
//! # Model
//! A round trip sends our `ts1 = t_send` and gets back the autopilot's
//! `tc1` taken somewhere in `[t_send, t_recv]`. With symmetric delays the
//! autopilot read its clock at our midpoint `m = (t_send + t_recv) / 2`, so
//! one sample is `(m, o = tc1 - m)`, exact up to half the asymmetry of the
//! two legs (at most `rtt / 2`). The clocks drift (crystals: tens of ppm),
//! so the offset is a line in our time: `o(t) = a + b (t - t_ref)`.
//!
//! # Robust fit
//! The last [`WINDOW`] samples are kept (a fixed ring, nothing allocated).
//! A fit uses the lower half of their round trips (a long round trip is a
//! delayed leg, hence a biased sample), fits the line by least squares,
//! drops residuals beyond `max(3 MAD, 20 us)` and fits again. Below
//! [`MIN_DRIFT_SPAN_NS`] of history the drift is not observable and is
//! taken as zero; it is clamped to [`MAX_DRIFT`] (no real crystal is worse).
//! A sample more than [`JUMP_NS`] off the current line means the autopilot
//! rebooted (its boot clock restarted): the window restarts from it.
//!
//! Mapping an autopilot time `r` back solves `r = t + o(t)` for `t`.

/// Round trips kept.
pub const WINDOW: usize = 64;

/// Samples before the map is used.
pub const MIN_SAMPLES: usize = 3;

/// Longest round trip accepted, ns (PX4's limit: 10 ms).
pub const MAX_RTT_NS: i64 = 10_000_000;

/// History needed before drift is fitted, ns.
pub const MIN_DRIFT_SPAN_NS: i64 = 2_000_000_000;

/// Largest drift believed (1000 ppm).
pub const MAX_DRIFT: f64 = 1e-3;

/// An offset change this large is a clock restart, ns.
pub const JUMP_NS: f64 = 50e6;

#[derive(Debug, Clone, Copy, Default)]
struct Sample {
    mid_ns: i64,
    offset_ns: f64,
    rtt_ns: i64,
}

/// The fitted line `o(t) = a + b (t - t_ref)` (autopilot minus companion).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockLine {
    pub t_ref_ns: i64,
    /// Offset at `t_ref_ns`, ns.
    pub offset_ns: f64,
    /// Drift, ns per ns (50 ppm = 5e-5).
    pub drift: f64,
}

impl ClockLine {
    /// Autopilot minus companion time at companion time `t`.
    pub fn offset_at(&self, local_ns: i64) -> f64 {
        self.offset_ns + self.drift * (local_ns - self.t_ref_ns) as f64
    }

    /// The companion time at which the autopilot's clock read `remote_ns`.
    pub fn to_local(&self, remote_ns: i64) -> i64 {
        // r = t + a + b (t - t_ref)  =>  t - t_ref = (r - t_ref - a) / (1 + b)
        let dt = ((remote_ns - self.t_ref_ns) as f64 - self.offset_ns) / (1.0 + self.drift);
        self.t_ref_ns + dt.round() as i64
    }
}

/// The estimator of the module doc.
#[derive(Debug, Clone)]
pub struct ClockFit {
    ring: [Sample; WINDOW],
    len: usize,
    head: usize,
    line: Option<ClockLine>,
    accepted: u64,
    rejected: u64,
    restarts: u64,
}

impl Default for ClockFit {
    fn default() -> Self {
        Self {
            ring: [Sample::default(); WINDOW],
            len: 0,
            head: 0,
            line: None,
            accepted: 0,
            rejected: 0,
            restarts: 0,
        }
    }
}

impl ClockFit {
    /// Feeds one reply (`tc1` autopilot ns, `ts1` our send time, `now_ns`
    /// our receive time); false when rejected (round trip out of range).
    pub fn feed(&mut self, tc1: i64, ts1: i64, now_ns: i64) -> bool {
        let rtt = now_ns - ts1;
        if !(0..=MAX_RTT_NS).contains(&rtt) || tc1 <= 0 {
            self.rejected += 1;
            return false;
        }
        let mid = ts1 + rtt / 2;
        let s = Sample {
            mid_ns: mid,
            offset_ns: tc1 as f64 - mid as f64,
            rtt_ns: rtt,
        };
        if let Some(l) = self.line {
            if (s.offset_ns - l.offset_at(mid)).abs() > JUMP_NS {
                self.len = 0;
                self.head = 0;
                self.line = None;
                self.restarts += 1;
            }
        }
        self.ring[self.head] = s;
        self.head = (self.head + 1) % WINDOW;
        self.len = (self.len + 1).min(WINDOW);
        self.accepted += 1;
        self.refit();
        true
    }

    /// The current line once [`MIN_SAMPLES`] round trips were accepted.
    pub fn line(&self) -> Option<ClockLine> {
        self.line
    }

    /// Companion time of autopilot time `remote_ns` (None before the fit).
    pub fn to_local(&self, remote_ns: i64) -> Option<i64> {
        self.line.map(|l| l.to_local(remote_ns))
    }

    pub fn accepted(&self) -> u64 {
        self.accepted
    }

    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Clock restarts seen (autopilot reboots).
    pub fn restarts(&self) -> u64 {
        self.restarts
    }

    fn refit(&mut self) {
        if self.len < MIN_SAMPLES {
            self.line = None;
            return;
        }
        let n = self.len;
        // The lower half of the round trips (at least MIN_SAMPLES).
        let mut rtts = [0i64; WINDOW];
        for (r, s) in rtts.iter_mut().zip(&self.ring[..n]) {
            *r = s.rtt_ns;
        }
        let keep = (n / 2).max(MIN_SAMPLES).min(n);
        rtts[..n].select_nth_unstable(keep - 1);
        let rtt_cut = rtts[keep - 1];
        let mut used = [false; WINDOW];
        for (u, s) in used.iter_mut().zip(&self.ring[..n]) {
            *u = s.rtt_ns <= rtt_cut;
        }
        let Some(first) = self.fit(&used) else {
            return;
        };
        // Residual rejection around the first fit.
        let mut res = [0f64; WINDOW];
        let mut m = 0;
        for (s, &u) in self.ring[..n].iter().zip(&used) {
            if u {
                res[m] = (s.offset_ns - first.offset_at(s.mid_ns)).abs();
                m += 1;
            }
        }
        let mid = m / 2;
        res[..m].select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
        let mad = res[mid] * 1.4826;
        let cut = (3.0 * mad).max(20_000.0);
        for (s, u) in self.ring[..n].iter().zip(used.iter_mut()) {
            if *u && (s.offset_ns - first.offset_at(s.mid_ns)).abs() > cut {
                *u = false;
            }
        }
        self.line = self.fit(&used).or(Some(first));
    }

    /// Least squares over the used samples (drift zero over a short span).
    fn fit(&self, used: &[bool; WINDOW]) -> Option<ClockLine> {
        let n = self.len;
        let pts = || {
            self.ring[..n]
                .iter()
                .zip(used.iter())
                .filter(|(_, &u)| u)
                .map(|(s, _)| s)
        };
        let count = pts().count();
        if count == 0 {
            return None;
        }
        let t_ref = pts().map(|s| s.mid_ns).max()?;
        let tmin = pts().map(|s| s.mid_ns).min()?;
        let k = count as f64;
        let mean_t = pts().map(|s| (s.mid_ns - t_ref) as f64).sum::<f64>() / k;
        let mean_o = pts().map(|s| s.offset_ns).sum::<f64>() / k;
        let mut drift = 0.0;
        if t_ref - tmin >= MIN_DRIFT_SPAN_NS && count >= 2 {
            let (mut sxy, mut sxx) = (0.0, 0.0);
            for s in pts() {
                let dx = (s.mid_ns - t_ref) as f64 - mean_t;
                sxy += dx * (s.offset_ns - mean_o);
                sxx += dx * dx;
            }
            if sxx > 0.0 {
                drift = (sxy / sxx).clamp(-MAX_DRIFT, MAX_DRIFT);
            }
        }
        let offset = mean_o - drift * mean_t;
        (offset.is_finite() && drift.is_finite()).then_some(ClockLine {
            t_ref_ns: t_ref,
            offset_ns: offset,
            drift,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tiny deterministic generator (xorshift), uniform in [0, 1).
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// The autopilot's clock: boot-time origin, offset and drift.
    fn remote(local_ns: i64, offset_ns: i64, ppm: f64) -> i64 {
        offset_ns + local_ns + (local_ns as f64 * ppm * 1e-6) as i64
    }

    #[test]
    fn offset_drift_and_jitter_map_within_a_millisecond() {
        let mut rng = Rng(0x9E3779B97F4A7C15);
        let mut fit = ClockFit::default();
        // Autopilot booted 3 s after the companion: its clock reads about
        // local - 3 s, running 50 ppm fast.
        let (offset, ppm) = (-3_000_000_000i64, 50.0);
        let mut worst = 0f64;
        let mut worst_steady = 0f64;
        let mut t = 10_000_000_000i64;
        for k in 0..400 {
            // Legs of 0.3..3 ms, with one in ten delayed by up to 8 ms.
            let mut up = 300_000.0 + 2_700_000.0 * rng.next();
            let down = 300_000.0 + 2_700_000.0 * rng.next();
            if k % 10 == 3 {
                up += 8_000_000.0 * rng.next();
            }
            let ts1 = t;
            let tc1 = remote(ts1 + up as i64, offset, ppm);
            let now = ts1 + (up + down) as i64;
            fit.feed(tc1, ts1, now);
            if k >= 10 {
                // Map an IMU stamp taken 100 ms after this round trip.
                let local = now + 100_000_000;
                let got = fit.to_local(remote(local, offset, ppm)).unwrap();
                worst = worst.max((got - local).abs() as f64);
                if k >= 64 {
                    worst_steady = worst_steady.max((got - local).abs() as f64);
                }
            }
            t += 250_000_000; // 4 Hz
        }
        let line = fit.line().unwrap();
        eprintln!(
            "timesync: worst mapping error {:.3} ms (after a full window: {:.3} ms), drift {:.1} ppm",
            worst * 1e-6,
            worst_steady * 1e-6,
            line.drift * 1e6
        );
        assert!(worst < 1e6, "worst mapping error {worst} ns");
        assert!(
            (line.drift - 50e-6).abs() < 10e-6,
            "drift {} ppm",
            line.drift * 1e6
        );
        // Without the drift term, 100 s of 50 ppm is 5 ms: the fit sees it.
        assert!(fit.accepted() >= 390);
    }

    #[test]
    fn too_few_or_too_slow_round_trips_give_no_map() {
        let mut fit = ClockFit::default();
        assert!(fit.to_local(5).is_none());
        assert!(!fit.feed(1_000, 0, 20_000_000), "20 ms round trip");
        assert!(fit.feed(1_000_000, 0, 1_000_000));
        assert!(fit.feed(2_000_000, 1_000_000, 2_000_000));
        assert!(fit.to_local(5).is_none(), "two samples are not enough");
        assert!(fit.feed(3_000_000, 2_000_000, 3_000_000));
        assert!(fit.to_local(5).is_some());
        assert_eq!(fit.rejected(), 1);
    }

    #[test]
    fn a_reboot_restarts_the_fit() {
        let mut fit = ClockFit::default();
        let mut t = 1_000_000_000i64;
        for _ in 0..10 {
            fit.feed(t + 5_000_000_000 + 500_000, t, t + 1_000_000);
            t += 100_000_000;
        }
        let before = fit.to_local(t + 5_000_000_000).unwrap();
        assert!((before - t).abs() < 100_000);
        // The autopilot restarts: its clock now reads local - 2 s.
        for _ in 0..5 {
            fit.feed(t - 2_000_000_000 + 500_000, t, t + 1_000_000);
            t += 100_000_000;
        }
        assert_eq!(fit.restarts(), 1);
        let after = fit.to_local(t - 2_000_000_000).unwrap();
        assert!((after - t).abs() < 100_000, "{}", after - t);
    }
}
