//! The stages of a [`Pipeline::run`](super::Pipeline::run), one type per
//! thread (`runner` module doc, "Threads"): [`SourceStage`] (the driver),
//! [`TrackingStage`] (one per camera), [`EstimationStage`] and
//! [`PublishStage`], each holding its own state and driven by a short loop;
//! [`channels`] makes the bounded queues between them. The run only builds
//! them, starts the threads and gathers what they hand back.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, Receiver, Sender, TryRecvError, TrySendError};
use nalgebra::{Isometry3, Matrix3, Rotation3};

use super::{Counters, Late, PoseHook, TimedPose};
use crate::pipeline::frontend::{CameraFeatures, CameraFrontend};
use crate::pipeline::gyro::GyroIntegrator;
use crate::pipeline::odometry::Odometry;
use crate::pipeline::{
    FrameSource, PoseEstimate, PoseSink, PoseStatus, SinkError, SourceError, MAX_CAMERAS,
};
use crate::stream::ImuSample;
use crate::track::GrayImage;

/// Most latency samples kept (a ring beyond that).
const MAX_LATENCY_SAMPLES: usize = 1 << 16;

/// Each stage's time budget per frame set (`[threads]`).
#[derive(Debug, Clone, Copy)]
pub(super) struct Budgets {
    pub tracking: Duration,
    pub estimation: Duration,
    pub publish: Duration,
}

/// Driver -> tracking worker `k`: camera `k`'s image of frame set `slot`.
pub(super) struct CamJob {
    slot: u64,
    image: GrayImage,
    /// The gyro's `R_0_rig` at the frame set (tracking prediction).
    r_gyro: Option<Rotation3<f64>>,
}

/// Driver -> estimation: a frame set entered, or a camera's result.
pub(super) enum ToEstimator {
    Announce {
        slot: u64,
        sequence: u64,
        timestamp_ns: u64,
        ingest: Instant,
        /// The frame set's IMU samples (empty without an IMU or when it is
        /// not used), moved on to the estimation's own integration.
        imu: Vec<ImuSample>,
        /// Time the source took to read the frame set.
        read: Duration,
    },
    Tracked {
        slot: u64,
        features: CameraFeatures,
        /// Time the worker spent on the image.
        busy: Duration,
        /// CPU time of the worker's thread on it.
        cpu: Duration,
    },
}

/// Estimation -> publish: one pose.
pub(super) struct ToSink {
    pose: PoseEstimate,
    ingest: Instant,
    /// Slowest camera's tracking plus the estimation, for offline latency.
    busy: Duration,
    /// Per-stage times of this frame set ([`StageTimes`]).
    times: StageTimes,
}

/// Where a frame set's time went: wall and thread CPU time of its slowest
/// camera's tracking and of its estimation. Wall time above CPU time is
/// time the thread waited for a core (preemption on a shared machine), not
/// work.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct StageTimes {
    /// Reading the frame set from the source (driver thread; not in the latency).
    pub read: Duration,
    pub track_wall: Duration,
    pub track_cpu: Duration,
    pub estimate_wall: Duration,
    pub estimate_cpu: Duration,
}

/// CPU time of the calling thread (`CLOCK_THREAD_CPUTIME_ID`); zero if the
/// clock is unavailable.
pub(super) fn thread_cpu_time() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec for the duration of the call.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return Duration::ZERO;
    }
    Duration::new(
        ts.tv_sec.max(0) as u64,
        ts.tv_nsec.clamp(0, 999_999_999) as u32,
    )
}

/// The queues of one run (`runner` module doc, "Queues and drops"),
/// handed out by [`channels`] as each stage's ends: a stage ends when the
/// senders feeding it are all dropped, so each end is owned by its stage.
pub(super) struct DriverEnds {
    job_tx: Vec<Sender<CamJob>>,
    /// To displace a waiting image (realtime).
    job_rx: Vec<Receiver<CamJob>>,
    est_tx: Sender<ToEstimator>,
    /// Images back to the source, `(camera, image)`.
    recycle_rx: Receiver<(usize, GrayImage)>,
}

impl DriverEnds {
    /// Closes the driver's queues (the trackers, then the estimation stage
    /// end); the images still to return to the source remain.
    pub fn close(self) -> Receiver<(usize, GrayImage)> {
        self.recycle_rx
    }
}

/// Tracking worker `k`'s ends.
pub(super) struct WorkerEnds {
    rx: Receiver<CamJob>,
    /// Feature buffers to fill (pre-filled, refilled by the estimation).
    pool: Receiver<CameraFeatures>,
    tx: Sender<ToEstimator>,
    recycle: Sender<(usize, GrayImage)>,
}

/// The estimation stage's ends.
pub(super) struct EstimationEnds {
    rx: Receiver<ToEstimator>,
    pool_tx: Vec<Sender<CameraFeatures>>,
    sink_tx: Sender<ToSink>,
    /// To displace a waiting pose (realtime).
    sink_rx: Receiver<ToSink>,
}

/// Tracking queues of `depth` (1 in realtime), feature pools of
/// `depth + 3` buffers of `max_features`, the other queues sized from
/// them; the ends of the driver, of each worker, of the estimation and of
/// the publish stage.
pub(super) fn channels(
    n_cams: usize,
    depth: usize,
    realtime: bool,
    max_features: usize,
) -> (
    DriverEnds,
    Vec<WorkerEnds>,
    EstimationEnds,
    Receiver<ToSink>,
) {
    let mut job_tx = Vec::with_capacity(n_cams);
    let mut job_rx = Vec::with_capacity(n_cams);
    let mut pool_tx = Vec::with_capacity(n_cams);
    let mut pool_rx = Vec::with_capacity(n_cams);
    for k in 0..n_cams {
        let (tx, rx) = bounded(depth);
        job_tx.push(tx);
        job_rx.push(rx);
        let (ptx, prx) = bounded(2 * depth + 8);
        for _ in 0..depth + 3 {
            let _ = ptx.try_send(CameraFeatures::with_capacity(k, max_features));
        }
        pool_tx.push(ptx);
        pool_rx.push(prx);
    }
    let (est_tx, est_rx) = bounded((n_cams + 1) * (depth + 2) * 2);
    let (sink_tx, sink_rx) = bounded(if realtime { 1 } else { depth * 2 });
    let (recycle_tx, recycle_rx) = bounded(n_cams * (depth + 3));
    let workers = (0..n_cams)
        .map(|k| WorkerEnds {
            rx: job_rx[k].clone(),
            pool: pool_rx[k].clone(),
            tx: est_tx.clone(),
            recycle: recycle_tx.clone(),
        })
        .collect();
    let estimation = EstimationEnds {
        rx: est_rx,
        pool_tx,
        sink_tx,
        sink_rx: sink_rx.clone(),
    };
    let driver = DriverEnds {
        job_tx,
        job_rx,
        est_tx,
        recycle_rx,
    };
    (driver, workers, estimation, sink_rx)
}

/// The driver (the calling thread): frame sets from the source to the
/// estimation stage (announced) and to the tracking workers (images), images
/// back to the source, pacing, the ground truth.
pub(super) struct SourceStage<'a> {
    realtime: bool,
    pace: bool,
    record: bool,
    budget: Duration,
    counters: &'a Counters,
    slot: u64,
    /// Timestamp and wall time of the first frame set (pacing).
    first: Option<(u64, Instant)>,
    /// Paced: when the last frame set was due, and the interval before it.
    last_due: Option<(Instant, Duration)>,
    /// Images handed to the tracking workers and not yet back.
    out_images: usize,
    /// Ground truth of the first frame set.
    gt0: Option<Isometry3<f64>>,
    /// Frame sets read.
    pub frames: u64,
    /// Ground truth of every frame set read, relative to the first one.
    pub ground_truth: Vec<TimedPose>,
    pub error: Option<SourceError>,
    /// The gyro for the trackers' prediction (raw rates: a bias of a few
    /// tenths of a degree per second moves a prediction by far less than
    /// a pixel per frame). `None`: no IMU, or not used.
    pub gyro: Option<GyroIntegrator>,
}

impl<'a> SourceStage<'a> {
    pub fn new(
        realtime: bool,
        pace: bool,
        record: bool,
        budget: Duration,
        counters: &'a Counters,
    ) -> Self {
        Self {
            realtime,
            pace,
            record,
            budget,
            counters,
            slot: 0,
            first: None,
            last_due: None,
            out_images: 0,
            gt0: None,
            frames: 0,
            ground_truth: Vec::new(),
            error: None,
            gyro: None,
        }
    }

    /// Returns the recycled images, then moves one frame set on. `false`
    /// when the run ends: the source ended or failed (`error`), or the
    /// estimation stage is gone.
    pub fn step<S: FrameSource>(&mut self, source: &mut S, ch: &DriverEnds) -> bool {
        while let Ok((k, img)) = ch.recycle_rx.try_recv() {
            source.recycle(k, img);
            self.out_images = self.out_images.saturating_sub(1);
        }
        // Paced: reading the next frame set (a bag's decompression and
        // decoding) would compete for the cores with the tracking of the one
        // just handed out, which is on the latency's critical path. Wait
        // until its images are back or half an interval has passed.
        if let Some((due, interval)) = self.last_due {
            let deadline = due + interval / 2;
            while self.out_images > 0 {
                match ch.recycle_rx.recv_deadline(deadline) {
                    Ok((k, img)) => {
                        source.recycle(k, img);
                        self.out_images -= 1;
                    }
                    Err(_) => break,
                }
            }
        }
        let read_started = Instant::now();
        let fs = match source.next_frame_set() {
            None => return false,
            Some(Err(e)) => {
                self.error = Some(e);
                return false;
            }
            Some(Ok(fs)) => fs,
        };
        let read = read_started.elapsed();
        self.frames += 1;
        if self.pace {
            let (ts0, t0) = *self.first.get_or_insert((fs.timestamp_ns, Instant::now()));
            let due = t0 + Duration::from_nanos(fs.timestamp_ns.saturating_sub(ts0));
            let interval = self.last_due.map_or(Duration::ZERO, |(prev, _)| {
                due.saturating_duration_since(prev)
            });
            self.last_due = Some((due, interval));
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
        }
        if self.record {
            if let Some(g) = fs.ground_truth {
                let g0 = *self.gt0.get_or_insert(g);
                self.ground_truth.push(TimedPose {
                    sequence: fs.sequence,
                    timestamp_ns: fs.timestamp_ns,
                    t_world_rig: g0.inverse() * g,
                    status: PoseStatus::OK,
                    cov_position: Matrix3::zeros(),
                });
            }
        }
        let (r_gyro, imu) = match self.gyro.as_mut() {
            Some(g) => {
                for s in &fs.imu {
                    g.push(s);
                }
                (g.orientation_at_frame(fs.timestamp_ns), fs.imu)
            }
            None => (None, Vec::new()),
        };
        let announce = ToEstimator::Announce {
            slot: self.slot,
            sequence: fs.sequence,
            timestamp_ns: fs.timestamp_ns,
            ingest: Instant::now(),
            imu,
            read,
        };
        if ch.est_tx.send(announce).is_err() {
            return false;
        }
        let mut images = fs.images.into_iter();
        self.out_images = 0;
        for (k, (tx, rx)) in ch.job_tx.iter().zip(&ch.job_rx).enumerate() {
            let image = images.next().unwrap_or_else(|| GrayImage::new(0, 0));
            let job = CamJob {
                slot: self.slot,
                image,
                r_gyro,
            };
            if !self.realtime {
                if tx.send(job).is_err() {
                    break;
                }
                self.out_images += 1;
                continue;
            }
            match tx.try_send(job) {
                Ok(()) => self.out_images += 1,
                Err(TrySendError::Full(job)) => {
                    // Displace the waiting (oldest) image.
                    if let Ok(old) = rx.try_recv() {
                        self.counters
                            .dropped_tracking
                            .fetch_add(1, Ordering::Relaxed);
                        self.counters.warn_late(Late::Tracking, None, self.budget);
                        source.recycle(k, old.image);
                    }
                    match tx.try_send(job) {
                        Ok(()) => self.out_images += 1,
                        Err(e) => {
                            self.counters
                                .dropped_tracking
                                .fetch_add(1, Ordering::Relaxed);
                            source.recycle(k, e.into_inner().image);
                        }
                    }
                }
                Err(TrySendError::Disconnected(_)) => {}
            }
        }
        // Extra images (more than the rig's cameras) are ignored.
        self.slot += 1;
        true
    }
}

/// Tracking worker `k`: [`CameraFrontend::process`] on every image it
/// receives, the bearings to the estimation stage, the image back.
pub(super) struct TrackingStage<'a> {
    pub k: usize,
    pub frontend: &'a mut CameraFrontend,
    pub max_features: usize,
    pub budget: Duration,
    pub counters: &'a Counters,
}

impl TrackingStage<'_> {
    /// Until the driver or the estimation stage is gone.
    pub fn run(&mut self, ends: WorkerEnds) {
        let WorkerEnds {
            rx,
            pool,
            tx,
            recycle,
        } = ends;
        let k = self.k;
        while let Ok(job) = rx.recv() {
            let started = Instant::now();
            let cpu0 = thread_cpu_time();
            let mut features = pool
                .try_recv()
                .unwrap_or_else(|_| CameraFeatures::with_capacity(k, self.max_features));
            self.frontend
                .process_with_gyro(job.image.view(), job.r_gyro, &mut features);
            let busy = started.elapsed();
            let cpu = thread_cpu_time().saturating_sub(cpu0);
            if busy > self.budget {
                self.counters.over_tracking.fetch_add(1, Ordering::Relaxed);
                self.counters
                    .warn_late(Late::Tracking, Some(busy), self.budget);
            }
            let _ = recycle.try_send((k, job.image));
            let msg = ToEstimator::Tracked {
                slot: job.slot,
                features,
                busy,
                cpu,
            };
            if tx.send(msg).is_err() {
                break;
            }
        }
    }
}

/// A frame set being assembled from its cameras' results; recycled.
struct Pending {
    slot: u64,
    sequence: u64,
    timestamp_ns: u64,
    ingest: Instant,
    /// Some camera reported this frame set (realtime may displace all).
    tracked: bool,
    read: Duration,
    max_track: Duration,
    /// CPU time of the slowest camera's tracking.
    max_track_cpu: Duration,
    cams: Vec<CameraFeatures>,
}

impl Pending {
    /// Returns the feature buffers to their workers' pools.
    fn give_back(&mut self, pool_tx: &[Sender<CameraFeatures>]) {
        for (k, c) in self.cams.iter_mut().enumerate() {
            if c.features.capacity() > 0 {
                let _ = pool_tx[k].try_send(std::mem::take(c));
            }
            c.clear();
            c.camera = k;
        }
    }
}

/// The estimation stage: assembles frame sets (complete when every worker
/// reported it or a later one), runs [`Odometry::process`] on them (only
/// the newest complete one in realtime), sends the poses to the publish
/// stage.
pub(super) struct EstimationStage<'a> {
    odometry: &'a mut Odometry,
    n_cams: usize,
    realtime: bool,
    budgets: Budgets,
    counters: &'a Counters,
    stop: &'a AtomicBool,
    pending: VecDeque<Pending>,
    free: Vec<Pending>,
    /// Newest slot each worker reported.
    last_slot: [Option<u64>; MAX_CAMERAS],
    /// The driver and every worker are gone.
    disconnected: bool,
}

impl<'a> EstimationStage<'a> {
    pub fn new(
        odometry: &'a mut Odometry,
        n_cams: usize,
        realtime: bool,
        budgets: Budgets,
        counters: &'a Counters,
        stop: &'a AtomicBool,
    ) -> Self {
        Self {
            odometry,
            n_cams,
            realtime,
            budgets,
            counters,
            stop,
            pending: VecDeque::with_capacity(32),
            free: Vec::with_capacity(32),
            last_slot: [None; MAX_CAMERAS],
            disconnected: false,
        }
    }

    /// Until every frame set is done, then closes the bundle adjustment's
    /// channels (its thread ends).
    pub fn run(&mut self, ends: EstimationEnds) {
        while self.step(&ends.rx, &ends.pool_tx, &ends.sink_tx, &ends.sink_rx) {}
        // Closes the BA thread's channels: it ends (then, with `ends`
        // dropped, the publish stage).
        self.odometry.disconnect_ba();
    }

    /// Blocks for one message, takes whatever else is waiting, processes
    /// the frame sets that became complete. `false` when nothing is left.
    fn step(
        &mut self,
        rx: &Receiver<ToEstimator>,
        pool_tx: &[Sender<CameraFeatures>],
        sink_tx: &Sender<ToSink>,
        sink_rx: &Receiver<ToSink>,
    ) -> bool {
        self.receive(rx, pool_tx);
        // Frame sets every worker is done with (or has passed).
        let complete = |p: &Pending| {
            self.disconnected
                || (0..self.n_cams).all(|k| self.last_slot[k].is_some_and(|s| s >= p.slot))
        };
        let ready = self.pending.iter().take_while(|p| complete(p)).count();
        // Realtime: only the newest complete frame set that some camera
        // tracked (one whose every image was displaced is no frame set).
        let newest = if self.realtime {
            self.pending.iter().take(ready).rposition(|p| p.tracked)
        } else {
            None
        };
        for i in 0..ready {
            let Some(mut p) = self.pending.pop_front() else {
                break;
            };
            let skip = self.realtime && newest != Some(i);
            if skip || self.stop.load(Ordering::Relaxed) {
                if skip && p.tracked {
                    self.counters
                        .dropped_estimation
                        .fetch_add(1, Ordering::Relaxed);
                    self.counters
                        .warn_late(Late::Estimation, None, self.budgets.estimation);
                }
                p.give_back(pool_tx);
                self.free.push(p);
                continue;
            }
            let msg = self.estimate(&p);
            p.give_back(pool_tx);
            self.free.push(p);
            if !self.send(msg, sink_tx, sink_rx) {
                self.stop.store(true, Ordering::Relaxed);
            }
        }
        !(self.disconnected && self.pending.is_empty())
    }

    /// The messages waiting (at least one unless disconnected).
    fn receive(&mut self, rx: &Receiver<ToEstimator>, pool_tx: &[Sender<CameraFeatures>]) {
        let mut first = if self.disconnected {
            None
        } else {
            Some(rx.recv())
        };
        loop {
            let msg = match first.take() {
                Some(Ok(m)) => m,
                Some(Err(_)) => {
                    self.disconnected = true;
                    break;
                }
                None => match rx.try_recv() {
                    Ok(m) => m,
                    Err(TryRecvError::Empty) => break,
                    Err(TryRecvError::Disconnected) => {
                        self.disconnected = true;
                        break;
                    }
                },
            };
            match msg {
                ToEstimator::Announce {
                    slot,
                    sequence,
                    timestamp_ns,
                    ingest,
                    imu,
                    read,
                } => {
                    // In order of the frame sets, also those that will be
                    // skipped (realtime): the integration needs every sample.
                    self.odometry.push_imu(&imu);
                    let n_cams = self.n_cams;
                    let mut p = self.free.pop().unwrap_or_else(|| Pending {
                        slot,
                        sequence,
                        timestamp_ns,
                        ingest,
                        tracked: false,
                        read,
                        max_track: Duration::ZERO,
                        max_track_cpu: Duration::ZERO,
                        cams: (0..n_cams)
                            .map(|k| CameraFeatures::with_capacity(k, 0))
                            .collect(),
                    });
                    p.slot = slot;
                    p.sequence = sequence;
                    p.timestamp_ns = timestamp_ns;
                    p.ingest = ingest;
                    p.tracked = false;
                    p.read = read;
                    p.max_track = Duration::ZERO;
                    p.max_track_cpu = Duration::ZERO;
                    self.pending.push_back(p);
                }
                ToEstimator::Tracked {
                    slot,
                    mut features,
                    busy,
                    cpu,
                } => {
                    let k = features.camera.min(self.n_cams - 1);
                    self.last_slot[k] = Some(slot);
                    if let Some(p) = self.pending.iter_mut().rev().find(|p| p.slot == slot) {
                        std::mem::swap(&mut p.cams[k], &mut features);
                        p.tracked = true;
                        if busy >= p.max_track {
                            p.max_track = busy;
                            p.max_track_cpu = cpu;
                        }
                    }
                    if features.features.capacity() > 0 {
                        let _ = pool_tx[k].try_send(features);
                    }
                }
            }
        }
    }

    /// The pose of one complete frame set.
    fn estimate(&mut self, p: &Pending) -> ToSink {
        let t0 = Instant::now();
        let cpu0 = thread_cpu_time();
        let pose = self.odometry.process(p.sequence, p.timestamp_ns, &p.cams);
        let busy = t0.elapsed();
        let cpu = thread_cpu_time().saturating_sub(cpu0);
        if busy > self.budgets.estimation {
            self.counters
                .over_estimation
                .fetch_add(1, Ordering::Relaxed);
            self.counters
                .warn_late(Late::Estimation, Some(busy), self.budgets.estimation);
        }
        ToSink {
            pose,
            ingest: p.ingest,
            busy: p.max_track + busy,
            times: StageTimes {
                read: p.read,
                track_wall: p.max_track,
                track_cpu: p.max_track_cpu,
                estimate_wall: busy,
                estimate_cpu: cpu,
            },
        }
    }

    /// To the publish stage; realtime displaces the waiting pose. `false`
    /// when the publish stage is gone.
    fn send(&self, msg: ToSink, sink_tx: &Sender<ToSink>, sink_rx: &Receiver<ToSink>) -> bool {
        if !self.realtime {
            return sink_tx.send(msg).is_ok();
        }
        match sink_tx.try_send(msg) {
            Ok(()) => true,
            Err(TrySendError::Full(msg)) => {
                if sink_rx.try_recv().is_ok() {
                    self.counters
                        .dropped_publish
                        .fetch_add(1, Ordering::Relaxed);
                    self.counters
                        .warn_late(Late::Publish, None, self.budgets.publish);
                }
                sink_tx.send(msg).is_ok()
            }
            Err(TrySendError::Disconnected(_)) => false,
        }
    }
}

/// The position block (3x3, metres squared) of a pose's covariance, from
/// its row-major upper triangle.
fn position_covariance(tri: &[f64; 21]) -> Matrix3<f64> {
    Matrix3::new(
        tri[0], tri[1], tri[2], tri[1], tri[6], tri[7], tri[2], tri[7], tri[11],
    )
}

/// What the publish stage hands back.
pub(super) struct SinkOutcome {
    pub published: u64,
    pub latencies_ms: Vec<f64>,
    /// Per-stage times of the same frame sets as `latencies_ms`.
    pub stage_times: Vec<StageTimes>,
    pub estimated: Vec<TimedPose>,
    /// The first sink error: sink index and error.
    pub error: Option<(usize, SinkError)>,
    pub resets: u32,
    /// Poses published with the SCALE_UNOBSERVED or DEGRADED bit.
    pub flagged: u64,
}

/// The publish stage: every pose to every [`PoseSink`], its latency
/// (`runner` module doc, "Latency"), the recorded trajectory, the pose hook.
pub(super) struct PublishStage<'a> {
    realtime: bool,
    record: bool,
    clock_ns: Option<fn() -> u64>,
    budget: Duration,
    counters: &'a Counters,
    stop: &'a AtomicBool,
    pose_hook: Option<&'a mut PoseHook>,
    out: SinkOutcome,
    /// Next latency sample to overwrite once the samples are full.
    ring: usize,
}

impl<'a> PublishStage<'a> {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        realtime: bool,
        record: bool,
        clock_ns: Option<fn() -> u64>,
        budget: Duration,
        counters: &'a Counters,
        stop: &'a AtomicBool,
        pose_hook: Option<&'a mut PoseHook>,
    ) -> Self {
        Self {
            realtime,
            record,
            clock_ns,
            budget,
            counters,
            stop,
            pose_hook,
            out: SinkOutcome {
                published: 0,
                latencies_ms: Vec::with_capacity(4096),
                stage_times: Vec::with_capacity(4096),
                estimated: Vec::with_capacity(if record { 4096 } else { 0 }),
                error: None,
                resets: 0,
                flagged: 0,
            },
            ring: 0,
        }
    }

    /// Until the estimation stage is gone (or, offline, a sink fails);
    /// then drains the queue and finishes every sink.
    pub fn run(
        mut self,
        sinks: &mut [&mut (dyn PoseSink + Send)],
        rx: &Receiver<ToSink>,
    ) -> SinkOutcome {
        while let Ok(m) = rx.recv() {
            if !self.publish(sinks, &m) {
                break;
            }
        }
        // Drain so the estimation stage is never blocked on a dead sink.
        while rx.try_recv().is_ok() {}
        for (i, s) in sinks.iter_mut().enumerate() {
            if let Err(e) = s.finish() {
                if self.out.error.is_none() {
                    self.out.error = Some((i, e));
                }
            }
        }
        self.out
    }

    /// One pose to every sink. `false`: a sink failed offline (the run stops).
    fn publish(&mut self, sinks: &mut [&mut (dyn PoseSink + Send)], m: &ToSink) -> bool {
        let t0 = Instant::now();
        let mut failed = false;
        for (i, s) in sinks.iter_mut().enumerate() {
            if let Err(e) = s.publish(&m.pose) {
                self.counters.sink_errors.fetch_add(1, Ordering::Relaxed);
                failed = true;
                if self.out.error.is_none() {
                    self.out.error = Some((i, e));
                }
            }
        }
        let done = Instant::now();
        if done - t0 > self.budget {
            self.counters.over_publish.fetch_add(1, Ordering::Relaxed);
            self.counters
                .warn_late(Late::Publish, Some(done - t0), self.budget);
        }
        if failed && !self.realtime {
            self.stop.store(true, Ordering::Relaxed);
            return false;
        }
        let latency_ms = if self.realtime {
            match self.clock_ns {
                Some(c) => c().saturating_sub(m.pose.timestamp_ns) as f64 * 1e-6,
                None => (done - m.ingest).as_secs_f64() * 1e3,
            }
        } else {
            (m.busy + (done - t0)).as_secs_f64() * 1e3
        };
        self.record_latency(latency_ms, m.times);
        if let Some(h) = self.pose_hook.as_deref_mut() {
            h(&m.pose, latency_ms);
        }
        let out = &mut self.out;
        out.published += 1;
        if m.pose.status.contains(PoseStatus::SCALE_UNOBSERVED)
            || m.pose.status.contains(PoseStatus::DEGRADED)
        {
            out.flagged += 1;
        }
        out.resets = out.resets.max(m.pose.reset_counter);
        if self.record {
            out.estimated.push(TimedPose {
                sequence: m.pose.sequence,
                timestamp_ns: m.pose.timestamp_ns,
                t_world_rig: m.pose.t_world_rig,
                status: m.pose.status,
                cov_position: position_covariance(&m.pose.covariance),
            });
        }
        true
    }

    fn record_latency(&mut self, latency_ms: f64, times: StageTimes) {
        let out = &mut self.out;
        if out.latencies_ms.len() < MAX_LATENCY_SAMPLES {
            out.latencies_ms.push(latency_ms);
            out.stage_times.push(times);
        } else {
            let i = self.ring % MAX_LATENCY_SAMPLES;
            out.latencies_ms[i] = latency_ms;
            out.stage_times[i] = times;
            self.ring += 1;
        }
    }
}
