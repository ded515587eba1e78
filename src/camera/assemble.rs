//! Frame-set assembly: per-camera frames (each with a `CLOCK_MONOTONIC`
//! timestamp) -> [`FrameSet`]s of one image per camera.
//!
//! Pure logic with an explicit clock (`now_ns` is an argument), so every
//! case is unit-tested without cameras.
//!
//! # Matching
//! Frames of one camera arrive in time order and wait in a bounded queue per
//! camera (the oldest is discarded when full: latency never piles up). A set
//! is built around a *reference time* `r` and a window `[lo(r), hi(r))`:
//! - **free-run**: `r` = the oldest queued frame of any camera,
//!   window `[r, r + max_skew]` (every camera's oldest frame is `>= r`);
//! - **gpio**: `r` = the oldest trigger pulse, window
//!   `[r - max_skew, r + period - max_skew)`, i.e. the timeline is
//!   partitioned among pulses, and a frame may precede its pulse by at most
//!   `max_skew` (clock jitter). Frames older than the oldest pulse's window
//!   are stale and discarded.
//!
//! For each camera the oldest queued frame is *matched* (inside the window),
//! *missing* (beyond it, or the camera is known to be down) or *pending*
//! (nothing queued yet). Pending cameras are waited for until
//! `now > r + deadline`; then the set is emitted with a 0x0 image for each
//! absent camera (`on_missing = "degraded"`) or discarded (`"drop"`). A
//! complete set is emitted at once. The set's timestamp is the mean of the
//! matched frames' timestamps (free-run) or the pulse time (gpio).
//!
//! Images of discarded frames are kept for [`Assembler::take_recycled`], so
//! the camera threads reuse their buffers instead of allocating.

use std::collections::VecDeque;

use super::{OnMissing, TriggerConfig, TriggerMode};
use crate::stream::FrameSet;
use crate::track::GrayImage;

/// One captured image.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub camera: usize,
    /// The driver's sequence number.
    pub sequence: u64,
    /// `CLOCK_MONOTONIC` ns.
    pub timestamp_ns: u64,
    pub image: GrayImage,
}

/// Counters of the assembler.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct AssemblyStats {
    /// Sets with every camera.
    pub complete: u64,
    /// Sets emitted without some camera.
    pub degraded: u64,
    /// Sets discarded (`on_missing = "drop"`).
    pub dropped: u64,
    /// Frames discarded: stale, unmatched, or displaced from a full queue.
    pub frames_discarded: u64,
    /// Trigger pulses with no frame at all.
    pub pulses_unmatched: u64,
}

/// Per camera, per set: where its oldest frame stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Slot {
    Matched,
    Missing,
    Pending,
}

/// Builds frame sets; see the module doc.
#[derive(Debug)]
pub struct Assembler {
    mode: TriggerMode,
    on_missing: OnMissing,
    max_skew_ns: u64,
    deadline_ns: u64,
    period_ns: u64,
    queue_cap: usize,
    queues: Vec<VecDeque<Frame>>,
    available: Vec<bool>,
    pulses: VecDeque<u64>,
    recycled: Vec<(usize, GrayImage)>,
    next_sequence: u64,
    last_timestamp_ns: u64,
    stats: AssemblyStats,
}

/// Frames queued per camera at most (a few frame periods).
pub const QUEUE_CAPACITY: usize = 6;
/// Pulses queued at most.
const PULSE_CAPACITY: usize = 16;

impl Assembler {
    /// An assembler for `cameras` cameras; all start as available.
    pub fn new(cameras: usize, cfg: &TriggerConfig) -> Self {
        let ms = |v: f64| (v.max(0.0) * 1e6) as u64;
        Self {
            mode: cfg.mode,
            on_missing: cfg.on_missing,
            max_skew_ns: ms(cfg.max_skew_ms),
            deadline_ns: ms(cfg.deadline_ms),
            period_ns: (1e9 / cfg.rate_hz.max(1e-3)) as u64,
            queue_cap: QUEUE_CAPACITY,
            queues: (0..cameras)
                .map(|_| VecDeque::with_capacity(QUEUE_CAPACITY + 1))
                .collect(),
            available: vec![true; cameras],
            pulses: VecDeque::with_capacity(PULSE_CAPACITY + 1),
            recycled: Vec::with_capacity(cameras * (QUEUE_CAPACITY + 1)),
            next_sequence: 0,
            last_timestamp_ns: 0,
            stats: AssemblyStats::default(),
        }
    }

    pub fn cameras(&self) -> usize {
        self.queues.len()
    }

    pub fn stats(&self) -> AssemblyStats {
        self.stats
    }

    /// Marks a camera up or down; a down camera is not waited for and its
    /// queued frames are discarded.
    pub fn set_available(&mut self, camera: usize, up: bool) {
        if let Some(a) = self.available.get_mut(camera) {
            *a = up;
            if !up {
                while let Some(f) = self.queues[camera].pop_front() {
                    self.discard(f);
                }
            }
        }
    }

    /// Queues a frame (out-of-range cameras and frames older than the
    /// camera's last one are discarded).
    pub fn push_frame(&mut self, frame: Frame) {
        let Some(q) = self.queues.get_mut(frame.camera) else {
            return;
        };
        if q.back()
            .is_some_and(|b| b.timestamp_ns >= frame.timestamp_ns)
        {
            self.discard(frame);
            return;
        }
        q.push_back(frame);
        if q.len() > self.queue_cap {
            if let Some(old) = q.pop_front() {
                self.discard(old);
            }
        }
    }

    /// Queues a trigger pulse (gpio mode; ignored in free-run).
    pub fn push_pulse(&mut self, t_ns: u64) {
        if self.mode != TriggerMode::Gpio || self.pulses.back().is_some_and(|&b| b >= t_ns) {
            return;
        }
        self.pulses.push_back(t_ns);
        if self.pulses.len() > PULSE_CAPACITY {
            self.pulses.pop_front();
            self.stats.pulses_unmatched += 1;
        }
    }

    /// Images of discarded frames, to hand back to their cameras.
    pub fn take_recycled(&mut self) -> std::vec::Drain<'_, (usize, GrayImage)> {
        self.recycled.drain(..)
    }

    /// Time at which the oldest waiting set times out, if any is waiting.
    pub fn next_deadline_ns(&self) -> Option<u64> {
        self.reference().map(|r| r.saturating_add(self.deadline_ns))
    }

    fn discard(&mut self, f: Frame) {
        self.stats.frames_discarded += 1;
        self.recycled.push((f.camera, f.image));
    }

    /// The reference time of the next set.
    fn reference(&self) -> Option<u64> {
        match self.mode {
            TriggerMode::FreeRun => self
                .queues
                .iter()
                .filter_map(|q| q.front().map(|f| f.timestamp_ns))
                .min(),
            TriggerMode::Gpio => self.pulses.front().copied(),
        }
    }

    /// The matching window `[lo, hi)` of reference `r`.
    fn window(&self, r: u64) -> (u64, u64) {
        match self.mode {
            TriggerMode::FreeRun => (r, r.saturating_add(self.max_skew_ns).saturating_add(1)),
            TriggerMode::Gpio => {
                let skew = self.max_skew_ns.min(self.period_ns / 2);
                (
                    r.saturating_sub(skew),
                    r.saturating_add(self.period_ns).saturating_sub(skew),
                )
            }
        }
    }

    /// The next set that is ready at `now_ns`, if any: complete, or degraded
    /// after the deadline. Dropped sets are counted and skipped.
    pub fn poll(&mut self, now_ns: u64) -> Option<FrameSet> {
        loop {
            let r = self.reference()?;
            let (lo, hi) = self.window(r);
            // Stale frames (before the window) can only exist in gpio mode.
            for k in 0..self.queues.len() {
                while self.queues[k].front().is_some_and(|f| f.timestamp_ns < lo) {
                    if let Some(f) = self.queues[k].pop_front() {
                        self.discard(f);
                    }
                }
            }
            let mut slots = [Slot::Pending; crate::stream::MAX_CAMERAS];
            let n = self.queues.len().min(slots.len());
            for (k, slot) in slots.iter_mut().enumerate().take(n) {
                *slot = match self.queues[k].front() {
                    Some(f) if f.timestamp_ns < hi => Slot::Matched,
                    Some(_) => Slot::Missing,
                    None if !self.available[k] => Slot::Missing,
                    None => Slot::Pending,
                };
            }
            let slots = &slots[..n];
            let matched = slots.iter().filter(|&&s| s == Slot::Matched).count();
            let pending = slots.contains(&Slot::Pending);
            let timed_out = now_ns > r.saturating_add(self.deadline_ns);
            if pending && !timed_out {
                return None;
            }
            if self.mode == TriggerMode::Gpio {
                self.pulses.pop_front();
            }
            if matched == 0 {
                // A pulse nobody answered.
                self.stats.pulses_unmatched += 1;
                continue;
            }
            let complete = matched == n;
            if !complete && self.on_missing == OnMissing::Drop {
                for (k, &s) in slots.iter().enumerate() {
                    if s == Slot::Matched {
                        if let Some(f) = self.queues[k].pop_front() {
                            self.discard(f);
                        }
                    }
                }
                self.stats.dropped += 1;
                continue;
            }
            let mut images = Vec::with_capacity(n);
            let mut sum: u128 = 0;
            for (k, &s) in slots.iter().enumerate() {
                match (s, self.queues[k].pop_front()) {
                    (Slot::Matched, Some(f)) => {
                        sum += u128::from(f.timestamp_ns);
                        images.push(f.image);
                    }
                    (_, other) => {
                        if let Some(f) = other {
                            self.queues[k].push_front(f);
                        }
                        images.push(GrayImage::new(0, 0));
                    }
                }
            }
            let mut timestamp_ns = match self.mode {
                TriggerMode::FreeRun => (sum / matched as u128) as u64,
                TriggerMode::Gpio => r,
            };
            // Strictly increasing timestamps for the pipeline and bags.
            if timestamp_ns <= self.last_timestamp_ns {
                timestamp_ns = self.last_timestamp_ns + 1;
            }
            self.last_timestamp_ns = timestamp_ns;
            if complete {
                self.stats.complete += 1;
            } else {
                self.stats.degraded += 1;
            }
            let sequence = self.next_sequence;
            self.next_sequence += 1;
            return Some(FrameSet {
                sequence,
                timestamp_ns,
                images,
                ground_truth: None,
                imu: Vec::new(),
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn cfg(mode: TriggerMode, on_missing: OnMissing) -> TriggerConfig {
        TriggerConfig {
            mode,
            on_missing,
            rate_hz: 30.0,
            max_skew_ms: 5.0,
            deadline_ms: 50.0,
            ..Default::default()
        }
    }

    fn frame(camera: usize, t_ms: f64) -> Frame {
        Frame {
            camera,
            sequence: 0,
            timestamp_ns: (t_ms * 1e6) as u64,
            image: GrayImage::new(4, 4),
        }
    }

    fn present(set: &FrameSet) -> Vec<bool> {
        set.images.iter().map(|i| i.width() > 0).collect()
    }

    #[test]
    fn free_run_matches_frames_within_the_skew() {
        let mut a = Assembler::new(3, &cfg(TriggerMode::FreeRun, OnMissing::Degraded));
        a.push_frame(frame(0, 100.0));
        a.push_frame(frame(1, 102.0));
        assert!(a.poll(103 * MS).is_none(), "camera 2 is pending");
        a.push_frame(frame(2, 104.0));
        let s = a.poll(105 * MS).unwrap();
        assert_eq!(present(&s), vec![true, true, true]);
        assert_eq!(s.timestamp_ns, 102 * MS);
        assert_eq!(s.sequence, 0);
        assert_eq!(a.stats().complete, 1);
        assert!(a.poll(200 * MS).is_none());
    }

    #[test]
    fn free_run_frame_beyond_the_skew_makes_a_degraded_set_after_the_deadline() {
        let mut a = Assembler::new(2, &cfg(TriggerMode::FreeRun, OnMissing::Degraded));
        a.push_frame(frame(0, 100.0));
        a.push_frame(frame(1, 120.0));
        // Camera 1's frame is beyond the window: missing, so no wait.
        let s = a.poll(121 * MS).unwrap();
        assert_eq!(present(&s), vec![true, false]);
        assert_eq!(s.images[1].height(), 0);
        // Camera 1's frame is kept for the next set, which waits for camera 0.
        assert!(a.poll(130 * MS).is_none());
        a.push_frame(frame(0, 133.0));
        let s = a.poll(171 * MS).unwrap();
        assert_eq!(present(&s), vec![false, true], "deadline passed for 120 ms");
        let s = a.poll(190 * MS).unwrap();
        assert_eq!(present(&s), vec![true, false]);
        assert_eq!(a.stats().degraded, 3);
    }

    #[test]
    fn pending_camera_is_waited_for_until_the_deadline_only() {
        let mut a = Assembler::new(2, &cfg(TriggerMode::FreeRun, OnMissing::Degraded));
        a.push_frame(frame(0, 100.0));
        assert!(a.poll(149 * MS).is_none());
        assert_eq!(a.next_deadline_ns(), Some(150 * MS));
        let s = a.poll(151 * MS).unwrap();
        assert_eq!(present(&s), vec![true, false]);
    }

    #[test]
    fn a_camera_known_down_is_not_waited_for() {
        let mut a = Assembler::new(3, &cfg(TriggerMode::FreeRun, OnMissing::Degraded));
        a.set_available(1, false);
        a.push_frame(frame(0, 100.0));
        a.push_frame(frame(2, 101.0));
        let s = a.poll(101 * MS).unwrap();
        assert_eq!(present(&s), vec![true, false, true]);
        a.set_available(1, true);
        a.push_frame(frame(0, 133.0));
        a.push_frame(frame(2, 134.0));
        assert!(a.poll(140 * MS).is_none(), "camera 1 is back: waited for");
    }

    #[test]
    fn drop_mode_discards_incomplete_sets_and_recycles_their_images() {
        let mut a = Assembler::new(2, &cfg(TriggerMode::FreeRun, OnMissing::Drop));
        a.push_frame(frame(0, 100.0));
        a.push_frame(frame(0, 133.0));
        a.push_frame(frame(1, 134.0));
        let s = a.poll(200 * MS).unwrap();
        assert_eq!(present(&s), vec![true, true]);
        assert_eq!(s.timestamp_ns, 133_500_000);
        assert_eq!(a.stats().dropped, 1);
        let rec: Vec<usize> = a.take_recycled().map(|(k, _)| k).collect();
        assert_eq!(rec, vec![0]);
    }

    #[test]
    fn full_queues_discard_the_oldest_frame() {
        let mut a = Assembler::new(2, &cfg(TriggerMode::FreeRun, OnMissing::Degraded));
        for i in 0..(QUEUE_CAPACITY + 3) {
            a.push_frame(frame(0, 100.0 + 33.0 * i as f64));
        }
        assert_eq!(a.stats().frames_discarded, 3);
        // Out-of-order frames are discarded too.
        a.push_frame(frame(0, 50.0));
        assert_eq!(a.stats().frames_discarded, 4);
        assert_eq!(a.take_recycled().count(), 4);
    }

    #[test]
    fn gpio_mode_matches_frames_to_pulses() {
        let mut a = Assembler::new(2, &cfg(TriggerMode::Gpio, OnMissing::Degraded));
        // Frames without pulses wait; pulses define the sets.
        a.push_frame(frame(0, 100.0 + 8.0));
        a.push_frame(frame(1, 100.0 + 2.0));
        assert!(a.poll(120 * MS).is_none());
        a.push_pulse(100 * MS);
        a.push_pulse(133 * MS);
        let s = a.poll(120 * MS).unwrap();
        assert_eq!(
            s.timestamp_ns,
            100 * MS,
            "the set is stamped with its pulse"
        );
        assert_eq!(present(&s), vec![true, true]);
        // Second pulse: camera 0 answers, camera 1 is late past the deadline.
        a.push_frame(frame(0, 133.0 + 9.0));
        assert!(a.poll(150 * MS).is_none());
        let s = a.poll(184 * MS).unwrap();
        assert_eq!(present(&s), vec![true, false]);
    }

    #[test]
    fn gpio_mode_discards_stale_frames_and_counts_unanswered_pulses() {
        let mut a = Assembler::new(1, &cfg(TriggerMode::Gpio, OnMissing::Degraded));
        a.push_frame(frame(0, 50.0)); // before any pulse window
        a.push_pulse(100 * MS);
        a.push_pulse(133 * MS);
        a.push_frame(frame(0, 140.0));
        let s = a.poll(200 * MS).unwrap();
        assert_eq!(s.timestamp_ns, 133 * MS);
        let st = a.stats();
        assert_eq!(st.frames_discarded, 1);
        assert_eq!(st.pulses_unmatched, 1);
        // A frame slightly before its pulse (within the skew) still matches.
        a.push_pulse(166 * MS);
        a.push_frame(frame(0, 163.0));
        assert_eq!(a.poll(170 * MS).unwrap().timestamp_ns, 166 * MS);
        // Pulses are ignored in free-run mode.
        let mut f = Assembler::new(1, &cfg(TriggerMode::FreeRun, OnMissing::Degraded));
        f.push_pulse(MS);
        assert_eq!(f.next_deadline_ns(), None);
    }

    #[test]
    fn timestamps_strictly_increase() {
        let mut a = Assembler::new(2, &cfg(TriggerMode::FreeRun, OnMissing::Degraded));
        a.set_available(1, false);
        a.push_frame(frame(0, 100.0));
        let t0 = a.poll(100 * MS).unwrap().timestamp_ns;
        a.set_available(1, true);
        a.push_frame(frame(1, 100.0));
        let t1 = a.poll(200 * MS).unwrap().timestamp_ns;
        assert!(t1 > t0);
    }
}
