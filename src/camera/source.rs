//! [`CameraSource`]: the rig's live cameras as a
//! [`FrameSource`](crate::pipeline::FrameSource).
//!
//! One thread per camera owns its [`V4l2Camera`] and pushes frames into one
//! bounded channel; the caller of [`CameraSource::next_frame_set`] drains it
//! into the [`Assembler`] and returns the next ready set. In gpio mode a
//! [`Trigger`] thread adds pulses to the same channel.
//!
//! # Failure handling
//! A camera that cannot be opened, vanishes (ENODEV, EIO) or delivers no
//! frame within [`CaptureOptions::frame_timeout`] is closed and reopened
//! after a [`Backoff`] delay (doubling from `backoff_initial` to
//! `backoff_max`, reset by the first frame after a reopen), while the other
//! cameras keep running. The assembler is told the camera is down, so sets
//! are emitted without it at once (0x0 image: the pipeline flags the poses
//! degraded) instead of waiting for its deadline each time.
//!
//! The `v4l` crate panics in `Drop` when `VIDIOC_STREAMOFF` or freeing the
//! buffers fails with anything but ENODEV; the camera threads therefore open,
//! capture and close inside `catch_unwind`, so such a failure becomes a
//! reopen, not a dead thread.
//!
//! # No queueing
//! A camera thread never blocks on a full channel: the frame is dropped and
//! counted (`queue_dropped`); the assembler's per-camera queues are bounded
//! too. Image buffers circulate: [`FrameSource::recycle`] and the assembler's
//! discarded frames go back to their camera thread, which allocates only
//! while the circulating pool fills up.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{bounded, Receiver, RecvTimeoutError, Sender, TrySendError};

use super::assemble::{Assembler, AssemblyStats, Frame};
use super::trigger::Trigger;
use super::v4l2::{CaptureError, V4l2Camera};
use super::{monotonic_ns, TriggerConfig, TriggerMode};
use crate::rig_file::CameraConfig;
use crate::stream::{FrameSet, FrameSource, SourceError};
use crate::track::GrayImage;

/// Timeouts and backoff of the capture threads.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CaptureOptions {
    /// A camera silent this long is closed and reopened.
    pub frame_timeout: Duration,
    pub backoff_initial: Duration,
    pub backoff_max: Duration,
}

impl CaptureOptions {
    /// The defaults with the `[trigger]` table's frame timeout.
    pub fn from_trigger(t: &TriggerConfig) -> Self {
        Self {
            frame_timeout: Duration::from_secs_f64(t.frame_timeout_ms.max(1.0) * 1e-3),
            ..Self::default()
        }
    }
}

impl Default for CaptureOptions {
    fn default() -> Self {
        Self {
            frame_timeout: Duration::from_millis(1000),
            backoff_initial: Duration::from_millis(100),
            backoff_max: Duration::from_millis(2000),
        }
    }
}

/// Exponential backoff between reopen attempts.
#[derive(Debug, Clone, Copy)]
pub struct Backoff {
    initial: Duration,
    max: Duration,
    current: Duration,
}

impl Backoff {
    pub fn new(initial: Duration, max: Duration) -> Self {
        let initial = initial.max(Duration::from_millis(1));
        Self {
            initial,
            max: max.max(initial),
            current: initial,
        }
    }

    /// The delay before the next attempt; doubles up to the maximum.
    pub fn next_delay(&mut self) -> Duration {
        let d = self.current;
        self.current = (self.current * 2).min(self.max);
        d
    }

    /// After a success: the next failure waits `initial` again.
    pub fn reset(&mut self) {
        self.current = self.initial;
    }
}

/// Live counters of one camera (shared with its thread).
#[derive(Debug, Default)]
struct Counters {
    captured: AtomicU64,
    driver_dropped: AtomicU64,
    queue_dropped: AtomicU64,
    short_frames: AtomicU64,
    opens: AtomicU64,
    failures: AtomicU64,
    connected: AtomicBool,
    last_error: Mutex<String>,
}

/// One camera's counters at a point in time.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraStats {
    pub name: String,
    pub device: String,
    /// Frames captured.
    pub captured: u64,
    /// Frames lost by the driver (sequence gaps).
    pub driver_dropped: u64,
    /// Frames dropped because the assembler was behind.
    pub queue_dropped: u64,
    pub short_frames: u64,
    /// Successful opens (1 + reopens).
    pub opens: u64,
    /// Failed opens and lost streams.
    pub failures: u64,
    pub connected: bool,
    pub last_error: String,
}

impl CameraStats {
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "name": self.name,
            "device": self.device,
            "captured": self.captured,
            "dropped": self.driver_dropped + self.queue_dropped,
            "driver_dropped": self.driver_dropped,
            "queue_dropped": self.queue_dropped,
            "short_frames": self.short_frames,
            "opens": self.opens,
            "failures": self.failures,
            "connected": self.connected,
            "last_error": self.last_error,
        })
    }
}

enum Event {
    Frame(Frame),
    Up(usize),
    Down(usize),
    Pulse(u64),
}

/// The rig's cameras as a frame source; see the module doc.
pub struct CameraSource {
    assembler: Assembler,
    rx: Receiver<Event>,
    returns: Vec<Sender<GrayImage>>,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
    counters: Vec<Arc<Counters>>,
    cameras: Vec<(String, String)>,
    trigger: Option<Trigger>,
}

/// Longest single wait inside `next_frame_set` (the stop flag is checked
/// between waits).
const MAX_WAIT: Duration = Duration::from_millis(50);

impl CameraSource {
    /// Starts one capture thread per camera (and the trigger in gpio mode).
    /// Cameras that cannot be opened yet are retried in the background; only
    /// configuration errors (a camera without `device`, a trigger line that
    /// cannot be requested) fail here.
    pub fn start(
        cameras: &[CameraConfig],
        tcfg: &TriggerConfig,
        opts: CaptureOptions,
    ) -> Result<Self, SourceError> {
        for (k, c) in cameras.iter().enumerate() {
            if c.device.as_deref().is_none_or(|d| d.trim().is_empty()) {
                return Err(SourceError::Camera {
                    camera: k,
                    message: format!("camera `{}` has no `device`", c.name),
                });
            }
        }
        let n = cameras.len();
        let (tx, rx) = bounded::<Event>(8 * n.max(1) + 32);
        let stop = Arc::new(AtomicBool::new(false));
        let trigger = match tcfg.mode {
            TriggerMode::FreeRun => None,
            TriggerMode::Gpio => {
                let ptx = tx.clone();
                let t = Trigger::start(tcfg, move |t_ns| {
                    let _ = ptx.try_send(Event::Pulse(t_ns));
                })
                .map_err(|e| SourceError::Other(e.to_string()))?;
                Some(t)
            }
        };
        let mut returns = Vec::with_capacity(n);
        let mut threads = Vec::with_capacity(n);
        let mut counters = Vec::with_capacity(n);
        for (k, cam) in cameras.iter().enumerate() {
            let (rtx, rrx) = bounded::<GrayImage>(16);
            let c = Arc::new(Counters::default());
            let (tx, tstop, cam, cc) = (tx.clone(), stop.clone(), cam.clone(), c.clone());
            let spawned = std::thread::Builder::new()
                .name(format!("camera-{k}"))
                .spawn(move || camera_thread(k, &cam, opts, &tx, &rrx, &tstop, &cc));
            match spawned {
                Ok(h) => threads.push(h),
                Err(e) => {
                    stop.store(true, Ordering::Relaxed);
                    return Err(SourceError::Io(e));
                }
            }
            returns.push(rtx);
            counters.push(c);
        }
        Ok(Self {
            assembler: Assembler::new(n, tcfg),
            rx,
            returns,
            stop,
            threads,
            counters,
            cameras: cameras
                .iter()
                .map(|c| (c.name.clone(), c.device.clone().unwrap_or_default()))
                .collect(),
            trigger,
        })
    }

    /// Set to stop: `next_frame_set` then returns `None` within ~50 ms.
    pub fn stop_handle(&self) -> Arc<AtomicBool> {
        self.stop.clone()
    }

    /// Each camera's counters now.
    pub fn camera_stats(&self) -> Vec<CameraStats> {
        self.counters
            .iter()
            .zip(&self.cameras)
            .map(|(c, (name, device))| CameraStats {
                name: name.clone(),
                device: device.clone(),
                captured: c.captured.load(Ordering::Relaxed),
                driver_dropped: c.driver_dropped.load(Ordering::Relaxed),
                queue_dropped: c.queue_dropped.load(Ordering::Relaxed),
                short_frames: c.short_frames.load(Ordering::Relaxed),
                opens: c.opens.load(Ordering::Relaxed),
                failures: c.failures.load(Ordering::Relaxed),
                connected: c.connected.load(Ordering::Relaxed),
                last_error: c.last_error.lock().map(|e| e.clone()).unwrap_or_default(),
            })
            .collect()
    }

    pub fn assembly_stats(&self) -> AssemblyStats {
        self.assembler.stats()
    }

    /// Trigger pulses fired (gpio mode).
    pub fn trigger_pulses(&self) -> Option<u64> {
        self.trigger.as_ref().map(Trigger::pulses)
    }

    /// Stops the capture threads and the trigger, and waits for them.
    pub fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Unblock any camera thread waiting on a send.
        while self.rx.try_recv().is_ok() {}
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        if let Some(mut t) = self.trigger.take() {
            let _ = t.stop();
        }
    }

    fn handle(&mut self, ev: Event) {
        match ev {
            Event::Frame(f) => self.assembler.push_frame(f),
            Event::Up(k) => self.assembler.set_available(k, true),
            Event::Down(k) => self.assembler.set_available(k, false),
            Event::Pulse(t) => self.assembler.push_pulse(t),
        }
    }

    fn give_back(&mut self) {
        for (k, img) in self.assembler.take_recycled() {
            if let Some(r) = self.returns.get(k) {
                let _ = r.try_send(img);
            }
        }
    }
}

impl FrameSource for CameraSource {
    fn next_frame_set(&mut self) -> Option<Result<FrameSet, SourceError>> {
        loop {
            if self.stop.load(Ordering::Relaxed) {
                return None;
            }
            if let Some(t) = self.trigger.as_mut() {
                if !t.is_running() {
                    let e = t.stop().err().map(|e| e.to_string());
                    self.trigger = None;
                    return Some(Err(SourceError::Other(
                        e.unwrap_or_else(|| "trigger: the trigger thread stopped".into()),
                    )));
                }
            }
            while let Ok(ev) = self.rx.try_recv() {
                self.handle(ev);
            }
            let now = monotonic_ns();
            let ready = self.assembler.poll(now);
            self.give_back();
            if let Some(set) = ready {
                return Some(Ok(set));
            }
            let wait = self
                .assembler
                .next_deadline_ns()
                .map(|d| Duration::from_nanos(d.saturating_sub(now) + 1_000_000))
                .unwrap_or(MAX_WAIT)
                .min(MAX_WAIT);
            match self.rx.recv_timeout(wait) {
                Ok(ev) => self.handle(ev),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => return None,
            }
        }
    }

    fn recycle(&mut self, camera: usize, image: GrayImage) {
        if let Some(r) = self.returns.get(camera) {
            let _ = r.try_send(image);
        }
    }
}

impl Drop for CameraSource {
    fn drop(&mut self) {
        self.shutdown();
    }
}

fn set_error(c: &Counters, message: &str) {
    if let Ok(mut e) = c.last_error.lock() {
        message.clone_into(&mut e);
    }
}

/// Sleeps `d` in slices, returning early when `stop` is set.
fn sleep_unless_stopped(d: Duration, stop: &AtomicBool) {
    let slice = Duration::from_millis(20);
    let mut left = d;
    while !left.is_zero() && !stop.load(Ordering::Relaxed) {
        let s = left.min(slice);
        std::thread::sleep(s);
        left -= s;
    }
}

/// One camera: open, capture until an error, close, back off, repeat.
fn camera_thread(
    k: usize,
    cfg: &CameraConfig,
    opts: CaptureOptions,
    tx: &Sender<Event>,
    returns: &Receiver<GrayImage>,
    stop: &AtomicBool,
    c: &Counters,
) {
    let (w, h) = (cfg.width as usize, cfg.height as usize);
    let device = cfg.device.clone().unwrap_or_default();
    let mut backoff = Backoff::new(opts.backoff_initial, opts.backoff_max);
    let mut spare: Option<GrayImage> = None;
    let mut reported_open_error = String::new();
    while !stop.load(Ordering::Relaxed) {
        let opened = catch_unwind(AssertUnwindSafe(|| {
            V4l2Camera::open_config(cfg, opts.frame_timeout)
        }));
        let mut cam = match opened {
            Ok(Ok(cam)) => cam,
            Ok(Err(e)) => {
                c.failures.fetch_add(1, Ordering::Relaxed);
                let msg = e.to_string();
                if msg != reported_open_error {
                    eprintln!("spherevo: camera {k} `{}`: {msg} (retrying)", cfg.name);
                    reported_open_error.clone_from(&msg);
                }
                set_error(c, &msg);
                sleep_unless_stopped(backoff.next_delay(), stop);
                continue;
            }
            Err(_) => {
                c.failures.fetch_add(1, Ordering::Relaxed);
                set_error(c, "the V4L2 driver gave an unexpected answer while opening");
                sleep_unless_stopped(backoff.next_delay(), stop);
                continue;
            }
        };
        reported_open_error.clear();
        c.opens.fetch_add(1, Ordering::Relaxed);
        c.connected.store(true, Ordering::Relaxed);
        eprintln!(
            "spherevo: camera {k} `{}`: streaming from {device}",
            cfg.name
        );
        let _ = tx.send_timeout(Event::Up(k), MAX_WAIT);
        let mut first = true;
        let lost: Option<String> = loop {
            if stop.load(Ordering::Relaxed) {
                break None;
            }
            let mut img = spare
                .take()
                .or_else(|| returns.try_recv().ok())
                .unwrap_or_else(|| GrayImage::new(w, h));
            let got = catch_unwind(AssertUnwindSafe(|| cam.capture(&mut img, stop)));
            match got {
                Ok(Ok(meta)) => {
                    c.captured.fetch_add(1, Ordering::Relaxed);
                    c.driver_dropped
                        .fetch_add(meta.dropped_before, Ordering::Relaxed);
                    if first {
                        backoff.reset();
                        first = false;
                    }
                    let frame = Frame {
                        camera: k,
                        sequence: u64::from(meta.sequence),
                        timestamp_ns: meta.timestamp_ns,
                        image: img,
                    };
                    match tx.try_send(Event::Frame(frame)) {
                        Ok(()) => {}
                        Err(TrySendError::Full(Event::Frame(f))) => {
                            c.queue_dropped.fetch_add(1, Ordering::Relaxed);
                            spare = Some(f.image);
                        }
                        Err(TrySendError::Full(_)) => {}
                        Err(TrySendError::Disconnected(_)) => break None,
                    }
                }
                Ok(Err(CaptureError::Stopped { .. })) => {
                    spare = Some(img);
                    break None;
                }
                Ok(Err(e)) if !e.needs_reopen() => {
                    c.short_frames.fetch_add(1, Ordering::Relaxed);
                    spare = Some(img);
                }
                Ok(Err(e)) => {
                    spare = Some(img);
                    break Some(e.to_string());
                }
                Err(_) => break Some("the V4L2 driver gave an unexpected answer".into()),
            }
        };
        c.connected.store(false, Ordering::Relaxed);
        let _ = tx.send_timeout(Event::Down(k), MAX_WAIT);
        // Closing may panic inside the v4l crate (see the module doc).
        let _ = catch_unwind(AssertUnwindSafe(move || drop(cam)));
        if let Some(msg) = lost {
            c.failures.fetch_add(1, Ordering::Relaxed);
            eprintln!(
                "spherevo: camera {k} `{}`: lost: {msg} (reopening)",
                cfg.name
            );
            set_error(c, &msg);
            sleep_unless_stopped(backoff.next_delay(), stop);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig_file::RigConfig;

    #[test]
    fn backoff_doubles_to_the_maximum_and_resets() {
        let ms = Duration::from_millis;
        let mut b = Backoff::new(ms(100), ms(500));
        let d: Vec<_> = (0..5).map(|_| b.next_delay()).collect();
        assert_eq!(d, vec![ms(100), ms(200), ms(400), ms(500), ms(500)]);
        b.reset();
        assert_eq!(b.next_delay(), ms(100));
        // Degenerate settings stay positive and ordered.
        let mut z = Backoff::new(ms(0), ms(0));
        assert!(z.next_delay() > Duration::ZERO);
    }

    #[test]
    fn cameras_without_a_device_are_a_config_error() {
        let mut cams = RigConfig::builtin_uav().cameras;
        cams[1].device = None;
        let e = CameraSource::start(&cams, &TriggerConfig::default(), Default::default())
            .err()
            .unwrap();
        assert!(e.to_string().contains("camera 1"), "{e}");
    }

    #[test]
    fn missing_devices_are_retried_and_stop_is_prompt() {
        let mut cams = RigConfig::builtin_uav().cameras;
        for (k, c) in cams.iter_mut().enumerate() {
            c.device = Some(format!("/nonexistent/video{k}"));
        }
        let opts = CaptureOptions {
            frame_timeout: Duration::from_millis(50),
            backoff_initial: Duration::from_millis(5),
            backoff_max: Duration::from_millis(20),
        };
        let mut src = CameraSource::start(&cams, &TriggerConfig::default(), opts).unwrap();
        std::thread::sleep(Duration::from_millis(150));
        let stats = src.camera_stats();
        assert_eq!(stats.len(), 3);
        for s in &stats {
            assert!(s.failures >= 3, "retried with backoff: {s:?}");
            assert!(!s.connected);
            assert!(s.last_error.contains(&s.device), "{s:?}");
        }
        let stop = src.stop_handle();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(30));
            stop.store(true, Ordering::Relaxed);
        });
        let t = std::time::Instant::now();
        assert!(src.next_frame_set().is_none());
        assert!(t.elapsed() < Duration::from_millis(500));
        src.shutdown();
    }

    #[test]
    fn a_missing_trigger_chip_fails_the_start() {
        let mut cams = RigConfig::builtin_uav().cameras;
        for c in cams.iter_mut() {
            c.device = Some("/nonexistent/video0".into());
        }
        let t = TriggerConfig {
            mode: TriggerMode::Gpio,
            chip: "/nonexistent/gpiochip0".into(),
            ..Default::default()
        };
        let e = CameraSource::start(&cams, &t, Default::default())
            .err()
            .unwrap();
        assert!(e.to_string().contains("/nonexistent/gpiochip0"), "{e}");
    }
}
