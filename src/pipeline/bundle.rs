//! The estimation stage's bundle-adjustment window (`[estimator.ba]`): which
//! keyframes and points go into a solve ([`crate::geometry::ba`]), how a
//! solve is handed to its own thread without ever blocking the estimation
//! thread, and how its result is folded back.
//!
//! # Window
//! Every keyframe of the odometry (`odometry` module doc, step 5) becomes a
//! record: its pose `t_world_rig` and its observations, one per tracked
//! feature, keyed by `(camera, track id)`, as pixels (the rig-frame bearing
//! mapped back through the camera model, [`BaCamera::pixel_of_bearing`]).
//! The keyframe's metric points (rig frame `K`) enter a map of world points
//! `X_world = T_world_K X_K` (the newest keyframe's estimate wins). The
//! window keeps the last `window` records; the map forgets points no
//! record observes.
//!
//! # Hand-over
//! After each keyframe the window is copied into a job (buffers recycled:
//! no allocation once they have grown) and offered to the BA thread by
//! `try_send`; while a job is in flight no other is offered (the next
//! keyframe's window supersedes the skipped one: coalescing, counted in
//! `coalesced`). Results come back on a bounded channel read by
//! `try_recv` at the start of each frame set (offline replay waits there for
//! the job in flight instead, so its trajectory is reproducible). Without a thread (unit tests,
//! a bare [`Odometry`](super::Odometry)) the job is solved in place and its
//! result read the same way at the next frame set (deterministic).
//!
//! # Result
//! The oldest `fixed_poses` records are the gauge (their poses and their
//! distance, hence the scale, are those already published). With `T_old`
//! the newest solved keyframe's pose as submitted and `T_new` as solved,
//! `C = T_new T_old^-1` is the correction of everything integrated since:
//! keyframes added after the job was made, the odometry's current keyframe,
//! the last pose. The published trajectory therefore moves by `C` once
//! (never by more), and `reset_counter` is untouched. A result of an
//! earlier trajectory (before a reset) is ignored. Points written by
//! keyframes integrated after the job move with `C`; points the solve
//! adjusted take its value (and, with `update_structure`, replace the
//! current keyframe's structure).
//!
//! # Offset scale
//! The trajectory's unit is the one `estimator.initial_baseline_m` gave the
//! first motion, not the metre of the camera offsets (`translation_rig_cam_m`):
//! on the built-in flight one metre is 4.23 units. Placing the cameras at
//! their metric offsets in such a window misplaces them by that factor, and
//! the solve fights the error instead of the drift. With
//! `estimate_offset_scale` every solve also estimates the units per metre
//! (`geometry::ba` module doc); the window starts the next jobs from it and
//! hands it to the per-frame refinement ([`BaWindow::cameras`]) and to the
//! odometry's camera centres (triangulation and resection). It starts at 1
//! and goes back to 1 when a trajectory restarts at the initial baseline
//! (new units); a reset that continues from the last speed keeps it.
//! Measured on the built-in flight: 4.29 after the first solve, then
//! 4.17-4.30 (ground truth 4.23).
//!
//! # Safety
//! A result is applied only if it is plausible (finite, final RMS within
//! `outlier_px`, at most 20 % of the observations rejected, the newest
//! keyframe moved by at most 2 % of the window's length and 3 degrees);
//! after two rejections in a row the window is emptied and rebuilt from the
//! next keyframes (`restarts`). Without a plausible result the odometry
//! simply runs as it does without bundle adjustment.
//!
//! # Measured (`replay --json`, ATE after the 7-DoF alignment)
//! With / without (`--no-ba`), 5 pyramid levels, the metric scale on (with
//! BA the figures start at the first metric pose, `metric_scale`): built-in
//! flight 0.005 % / 0.256 %, photo-textured flight (seed 7, six photographs)
//! 0.012 % / 0.242 %; 3000 frame sets (`sim --frames 3000`, the bag
//! replayed) 0.080 % with BA (115.7 m, rigid alignment 0.094 %, scale error
//! 1.91 %). With 3 levels and before the metric scale: 0.021 % / 0.257 %,
//! 0.046 % / 0.181 %, and 3000 frame sets 0.227 % without BA (its figure
//! with BA was written as 0.0059 % here and 0.011 % in the README; the
//! 0.080 % above, measured, replaces both). Before the offset scale the same
//! windows gave 0.180 %, 0.112 % and 0.243 % (and `update_structure` made the
//! long flight drift apart: 0.54 %, hence it was off then; it is on now).
//! Offline replay is reproducible: the estimation stage waits for the job in
//! flight.

use std::collections::{HashMap, VecDeque};

use crossbeam_channel::{Receiver, Sender, TryRecvError, TrySendError};
use nalgebra::{Isometry3, Point3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::geometry::ba::{
    BaCamera, BaObservation, BaOptions, BaProblem, BaReport, BundleAdjuster, LossKind,
};
use crate::geometry::rig::Rig;

/// `[estimator.ba]`: sliding-window bundle adjustment and the motion-only
/// refinement of every frame set against its keyframe's points.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BaConfig {
    /// Run the bundle adjustment (`spherevo replay --no-ba` turns it off).
    pub enabled: bool,
    /// Keyframes in the window.
    pub window: u32,
    /// Oldest keyframes of the window held fixed (gauge and scale), >= 2.
    pub fixed_keyframes: u32,
    /// Of the fixed keyframes, the newest keeps only its distance from the
    /// oldest (the scale); its rotation and direction are adjusted.
    pub distance_gauge: bool,
    /// Levenberg-Marquardt iterations per solve.
    pub iterations: u32,
    /// Robust loss: `huber` or `cauchy`.
    pub loss: LossKind,
    /// Scale of the robust loss, pixels.
    pub loss_scale_px: f64,
    /// Observations with a larger reprojection error after a solve are
    /// dropped, pixels.
    pub outlier_px: f64,
    /// Refine every frame set's pose (6-DoF, motion only) against its
    /// keyframe's points.
    pub refine_frames: bool,
    /// Replace the keyframe's points by the adjusted ones (the scale
    /// propagation then measures against them).
    pub update_structure: bool,
    /// Estimate, in every window, the ratio between the trajectory's length
    /// unit and the metre of the camera offsets (`translation_rig_cam_m`),
    /// and carry it to the next windows and the per-frame refinement (module
    /// doc, "Offset scale").
    pub estimate_offset_scale: bool,
}

impl Default for BaConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            window: 10,
            fixed_keyframes: 2,
            distance_gauge: true,
            iterations: 10,
            loss: LossKind::Huber,
            loss_scale_px: 1.0,
            outlier_px: 3.0,
            refine_frames: true,
            // On since the window estimates the offset scale: 3000-frame
            // flight 0.0059 % with it, 0.0071 % without (3 levels, before
            // the metric scale; before the offset scale it made the windows
            // drift apart: 0.54 %). With 5 levels and the metric scale the
            // 3000-frame flight measures 0.080 % with it (module doc).
            update_structure: true,
            estimate_offset_scale: true,
        }
    }
}

impl BaConfig {
    /// Checks values; `Err((key, expected))` with the key under `estimator.ba`.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let err = |k: &str, m: &str| Err((format!("estimator.ba.{k}"), m.to_string()));
        if self.window < 3 || self.window > 64 {
            return err("window", "expected 3..=64 keyframes");
        }
        if self.fixed_keyframes < 2 || self.fixed_keyframes >= self.window {
            return err(
                "fixed_keyframes",
                "expected at least 2 (gauge and scale) and fewer than window",
            );
        }
        if self.iterations == 0 || self.iterations > 100 {
            return err("iterations", "expected 1..=100");
        }
        if !(self.loss_scale_px.is_finite() && self.loss_scale_px > 0.0) {
            return err("loss_scale_px", "expected a positive number of pixels");
        }
        if !(self.outlier_px.is_finite() && self.outlier_px > 0.0) {
            return err("outlier_px", "expected a positive number of pixels");
        }
        Ok(())
    }

    /// The solver's options.
    pub fn options(&self) -> BaOptions {
        BaOptions {
            iterations: self.iterations,
            loss: self.loss,
            loss_scale_px: self.loss_scale_px,
            outlier_px: self.outlier_px,
            fixed_poses: self.fixed_keyframes as usize,
            distance_gauge: self.distance_gauge,
            estimate_offset_scale: self.estimate_offset_scale,
        }
    }
}

/// `scaled[k]` = `cams[k]` with its offset multiplied by `scale` (trajectory
/// units per metre).
fn scale_offsets(cams: &[BaCamera], scale: f64, scaled: &mut Vec<BaCamera>) {
    scaled.clear();
    scaled.extend(cams.iter().map(|c| BaCamera {
        t_cam_rig: c.t_cam_rig * scale,
        ..*c
    }));
}

/// Plausible offset scales (trajectory units per metre): a solve outside is
/// rejected.
const OFFSET_SCALE_RANGE: (f64, f64) = (1e-3, 1e3);

/// A point's key: camera in the top byte, tracker id below.
pub fn point_key(camera: usize, id: u64) -> u64 {
    ((camera as u64) << 56) | (id & ((1u64 << 56) - 1))
}

/// Largest fraction of a window's observations a solve may reject.
pub const MAX_OUTLIER_FRACTION: f64 = 0.2;
/// Largest move of the newest keyframe by a solve, fraction of the
/// window's path length.
pub const MAX_CORRECTION_FRACTION: f64 = 0.02;
/// Largest rotation of the newest keyframe by a solve, degrees.
pub const MAX_CORRECTION_DEG: f64 = 3.0;

/// Rejected solves in a row after which the window starts again.
pub const MAX_REJECTED_IN_ROW: u32 = 2;

/// One window solve in flight (see module doc); recycled.
#[derive(Debug, Default)]
pub struct BaJob {
    /// Trajectory the job belongs to (a reset starts a new one).
    epoch: u64,
    /// Sequence number of the job.
    seq: u64,
    /// Keyframe id of each pose of `problem`.
    kf_ids: Vec<u64>,
    /// Point key of each point of `problem`.
    keys: Vec<u64>,
    /// Poses as submitted.
    submitted: Vec<Isometry3<f64>>,
    /// Trajectory units per metre of the camera offsets: as submitted, then
    /// as solved.
    offset_scale: f64,
    pub problem: BaProblem,
    pub report: BaReport,
    /// Per point: moved by the solve (at least two inlier observations).
    adjusted: Vec<bool>,
    /// Wall time of the solve, milliseconds.
    pub solve_ms: f64,
}

/// The solver side: what the BA thread owns.
#[derive(Debug)]
pub struct BaWorker {
    /// The rig's cameras, offsets in metres.
    cams: Vec<BaCamera>,
    /// The same with the offsets in trajectory units (the job's scale).
    scaled: Vec<BaCamera>,
    adjuster: BundleAdjuster,
    first_pose: Vec<u32>,
}

impl BaWorker {
    pub fn new(cfg: &BaConfig, rig: &Rig) -> Self {
        Self {
            cams: BaCamera::from_rig(rig),
            scaled: BaCamera::from_rig(rig),
            adjuster: BundleAdjuster::new(cfg.options()),
            first_pose: Vec::new(),
        }
    }

    /// Solves a job in place.
    pub fn solve(&mut self, job: &mut BaJob) {
        let t0 = std::time::Instant::now();
        scale_offsets(&self.cams, job.offset_scale, &mut self.scaled);
        job.report = self.adjuster.solve(&self.scaled, &mut job.problem);
        job.offset_scale *= job.report.offset_scale;
        job.solve_ms = t0.elapsed().as_secs_f64() * 1e3;
        job.adjusted.clear();
        job.adjusted.resize(job.problem.points.len(), false);
        // Moved by the solver: inlier observations from two poses.
        self.first_pose.clear();
        self.first_pose.resize(job.problem.points.len(), u32::MAX);
        for o in job.problem.observations.iter().filter(|o| o.inlier) {
            let l = o.point as usize;
            if self.first_pose[l] == u32::MAX {
                self.first_pose[l] = o.pose;
            } else if self.first_pose[l] != o.pose {
                job.adjusted[l] = true;
            }
        }
        if !job.report.solved {
            job.adjusted.iter_mut().for_each(|a| *a = false);
        }
    }

    /// The BA thread's loop: solve every job received, send it back; ends
    /// when either channel closes.
    pub fn run(&mut self, jobs: &Receiver<BaJob>, results: &Sender<BaJob>) {
        while let Ok(mut job) = jobs.recv() {
            self.solve(&mut job);
            if results.send(job).is_err() {
                break;
            }
        }
    }
}

enum Link {
    Inline(Box<BaWorker>),
    Thread {
        jobs: Sender<BaJob>,
        results: Receiver<BaJob>,
        /// Offline: `poll` waits for the job in flight (deterministic).
        wait: bool,
    },
}

#[derive(Debug, Clone)]
struct KfRecord {
    id: u64,
    t_world_rig: Isometry3<f64>,
    /// (point key, camera, pixel).
    obs: Vec<(u64, u8, Vector2<f64>)>,
}

/// A world point of the window.
#[derive(Debug, Clone, Copy)]
struct WindowPoint {
    x_world: Vector3<f64>,
    /// Newest keyframe observing it.
    last_kf: u64,
    /// Keyframe whose structure gave `x_world`.
    written_kf: u64,
    /// Job that last adjusted it (0: none).
    adjusted_by: u64,
}

/// Counters of the bundle adjustment.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BaStats {
    /// Jobs handed over / results applied.
    pub submitted: u64,
    pub applied: u64,
    /// Keyframes whose window was not handed over (a solve was in flight).
    pub coalesced: u64,
    /// Solves not applied: diverged, poor fit or implausible correction.
    pub rejected: u64,
    /// Windows emptied after [`MAX_REJECTED_IN_ROW`] rejections in a row
    /// (or a reset).
    pub restarts: u64,
    /// Last applied solve.
    pub last: BaReport,
    /// Translation of the last applied correction, metres.
    pub last_correction_m: f64,
    /// Wall time of the last applied solve, milliseconds.
    pub last_solve_ms: f64,
    /// Wall time of every applied solve, milliseconds.
    pub total_solve_ms: f64,
    /// Trajectory units per metre after the last applied solve.
    pub offset_scale: f64,
    /// Its relative standard deviation from that window's information
    /// (infinite when the window could not tell, e.g. without rotation).
    pub offset_scale_sigma: f64,
    /// Largest rotation between that window's oldest keyframe and any
    /// other, degrees: what makes the offset scale observable.
    pub rotation_spread_deg: f64,
}

/// The window and its link to the solver (see module doc).
pub struct BaWindow {
    cfg: BaConfig,
    /// The rig's cameras, offsets in metres.
    metric: Vec<BaCamera>,
    /// Offsets in trajectory units (`offset_scale`), for the per-frame
    /// refinement.
    cams: Vec<BaCamera>,
    /// Trajectory units per metre, from the last applied solve (1 until
    /// then, and after a reset: the trajectory starts in metres at the
    /// scale of `estimator.initial_baseline_m`).
    offset_scale: f64,
    records: VecDeque<KfRecord>,
    spare_records: Vec<KfRecord>,
    points: HashMap<u64, WindowPoint>,
    next_id: u64,
    epoch: u64,
    seq: u64,
    in_flight: bool,
    link: Link,
    spare: Option<BaJob>,
    ready: Option<BaJob>,
    index: HashMap<u64, u32>,
    stats: BaStats,
    rejected_in_row: u32,
}

/// What [`BaWindow::apply`] tells the odometry.
#[derive(Debug, Clone, Copy)]
pub struct BaCorrection {
    /// `C = T_new T_old^-1` of the newest solved keyframe (module doc).
    pub c_world: Isometry3<f64>,
    /// That keyframe's id and solved pose.
    pub newest_id: u64,
    pub newest_pose: Isometry3<f64>,
    /// Job sequence (see [`BaWindow::adjusted_point`]).
    pub seq: u64,
}

impl BaCorrection {
    /// The odometry's current keyframe (`kf_ba_id` in the window, 0: none)
    /// after the correction: the solved pose if it is the newest solved
    /// keyframe, `C T_world_K` if it came later, `None` (the correction is
    /// held) if it is not in the window or older than the newest solved one
    /// (module doc, "Result").
    pub fn keyframe_pose(
        &self,
        kf_ba_id: u64,
        t_world_kf: &Isometry3<f64>,
    ) -> Option<Isometry3<f64>> {
        if kf_ba_id == 0 || kf_ba_id < self.newest_id {
            return None;
        }
        Some(if kf_ba_id == self.newest_id {
            self.newest_pose
        } else {
            self.c_world * t_world_kf
        })
    }
}

impl BaWindow {
    pub fn new(cfg: &BaConfig, rig: &Rig) -> Self {
        Self {
            cfg: cfg.clone(),
            metric: BaCamera::from_rig(rig),
            cams: BaCamera::from_rig(rig),
            offset_scale: 1.0,
            records: VecDeque::with_capacity(cfg.window as usize + 1),
            spare_records: Vec::new(),
            points: HashMap::new(),
            next_id: 1,
            epoch: 0,
            seq: 0,
            in_flight: false,
            link: Link::Inline(Box::new(BaWorker::new(cfg, rig))),
            spare: None,
            ready: None,
            index: HashMap::new(),
            stats: BaStats {
                offset_scale: 1.0,
                ..BaStats::default()
            },
            rejected_in_row: 0,
        }
    }

    pub fn config(&self) -> &BaConfig {
        &self.cfg
    }

    pub fn cameras(&self) -> &[BaCamera] {
        &self.cams
    }

    pub fn stats(&self) -> BaStats {
        self.stats
    }

    /// Trajectory units per metre of the camera offsets (module doc).
    pub fn offset_scale(&self) -> f64 {
        self.offset_scale
    }

    /// Solve on another thread from now on (its [`BaWorker::run`] holds the
    /// other ends of the channels). `wait` (offline replay): [`poll`](Self::poll)
    /// waits for the job in flight, so every result lands at the frame set
    /// after its keyframe, as when solved in place, and a replay gives the
    /// same trajectory every time; the BA thread still overlaps with the
    /// tracking workers. Realtime runs pass `false`: never block.
    pub fn connect(&mut self, jobs: Sender<BaJob>, results: Receiver<BaJob>, wait: bool) {
        self.link = Link::Thread {
            jobs,
            results,
            wait,
        };
        self.in_flight = false;
        self.epoch += 1;
    }

    /// Back to solving in place; closes the channels (the BA thread ends).
    pub fn disconnect(&mut self, rig: &Rig) {
        self.link = Link::Inline(Box::new(BaWorker::new(&self.cfg, rig)));
        self.in_flight = false;
        self.ready = None;
        self.epoch += 1;
    }

    /// Forgets the window (a new trajectory starts); results in flight are
    /// ignored when they land.
    pub fn reset(&mut self) {
        self.restart_window();
        self.stats = BaStats {
            offset_scale: self.offset_scale,
            ..BaStats::default()
        };
    }

    /// Back to offsets in metres (a trajectory restarted at the initial
    /// baseline, in new units). A reset keeps the scale: a trajectory that
    /// restarts from the last speed keeps its units.
    pub fn forget_offset_scale(&mut self) {
        self.offset_scale = 1.0;
        self.stats.offset_scale = 1.0;
        scale_offsets(&self.metric, 1.0, &mut self.cams);
    }

    /// Empties the window, keeping the counters.
    fn restart_window(&mut self) {
        while let Some(r) = self.records.pop_front() {
            self.spare_records.push(r);
        }
        self.points.clear();
        self.ready = None;
        self.epoch += 1;
        self.rejected_in_row = 0;
        self.stats.restarts += 1;
    }

    /// Adds a keyframe: `features` yields `(camera, track id, bearing_rig,
    /// point in rig frame K if known)`. Returns its id.
    pub fn add_keyframe<'a>(
        &mut self,
        t_world_rig: &Isometry3<f64>,
        features: impl Iterator<Item = (usize, u64, &'a Vector3<f64>, Option<&'a Vector3<f64>>)>,
    ) -> u64 {
        let id = self.next_id;
        self.next_id += 1;
        let mut rec = self.spare_records.pop().unwrap_or(KfRecord {
            id,
            t_world_rig: *t_world_rig,
            obs: Vec::new(),
        });
        rec.id = id;
        rec.t_world_rig = *t_world_rig;
        rec.obs.clear();
        for (cam, tid, bearing, point) in features {
            let key = point_key(cam, tid);
            let Some(c) = self.cams.get(cam) else {
                continue;
            };
            let Some(px) = c.pixel_of_bearing(bearing) else {
                continue;
            };
            rec.obs.push((key, cam as u8, px));
            if let Some(x_k) = point {
                let x_world = (t_world_rig * Point3::from(*x_k)).coords;
                let prev = self.points.get(&key).map_or(0, |p| p.adjusted_by);
                self.points.insert(
                    key,
                    WindowPoint {
                        x_world,
                        last_kf: id,
                        written_kf: id,
                        adjusted_by: prev,
                    },
                );
            } else if let Some(p) = self.points.get_mut(&key) {
                p.last_kf = id;
            }
        }
        self.records.push_back(rec);
        while self.records.len() > self.cfg.window as usize {
            if let Some(r) = self.records.pop_front() {
                self.spare_records.push(r);
            }
        }
        let oldest = self.records.front().map_or(0, |r| r.id);
        self.points.retain(|_, p| p.last_kf >= oldest);
        id
    }

    /// Hands the window to the solver unless one is in flight (module doc).
    pub fn submit(&mut self) {
        if self.records.len() <= self.cfg.fixed_keyframes as usize {
            return;
        }
        if self.in_flight {
            self.stats.coalesced += 1;
            return;
        }
        let mut job = self.spare.take().unwrap_or_default();
        self.seq += 1;
        job.epoch = self.epoch;
        job.seq = self.seq;
        job.kf_ids.clear();
        job.keys.clear();
        job.submitted.clear();
        job.offset_scale = self.offset_scale;
        job.problem.clear();
        self.index.clear();
        for (p, r) in self.records.iter().enumerate() {
            job.kf_ids.push(r.id);
            job.submitted.push(r.t_world_rig);
            job.problem.poses.push(r.t_world_rig);
            for &(key, cam, px) in &r.obs {
                let Some(wp) = self.points.get(&key) else {
                    continue;
                };
                let l = *self.index.entry(key).or_insert_with(|| {
                    job.keys.push(key);
                    job.problem.points.push(wp.x_world);
                    (job.keys.len() - 1) as u32
                });
                job.problem.observations.push(BaObservation {
                    pose: p as u32,
                    point: l,
                    camera: cam,
                    pixel: px,
                    inlier: true,
                });
            }
        }
        self.stats.submitted += 1;
        match &mut self.link {
            Link::Inline(worker) => {
                worker.solve(&mut job);
                self.ready = Some(job);
            }
            Link::Thread { jobs, .. } => match jobs.try_send(job) {
                Ok(()) => self.in_flight = true,
                Err(TrySendError::Full(j)) | Err(TrySendError::Disconnected(j)) => {
                    self.stats.coalesced += 1;
                    self.spare = Some(j);
                }
            },
        }
    }

    /// A landed result of the current trajectory, if any (never blocks,
    /// except offline: see [`connect`](Self::connect)).
    pub fn poll(&mut self) -> Option<BaJob> {
        let job = match &self.link {
            Link::Inline(_) => self.ready.take()?,
            Link::Thread { results, wait, .. } => {
                let got = if *wait && self.in_flight {
                    results.recv().map_err(|_| TryRecvError::Disconnected)
                } else {
                    results.try_recv()
                };
                match got {
                    Ok(j) => {
                        self.in_flight = false;
                        j
                    }
                    Err(TryRecvError::Empty) => return None,
                    Err(TryRecvError::Disconnected) => {
                        self.in_flight = false;
                        return None;
                    }
                }
            }
        };
        if job.epoch != self.epoch || !job.report.solved {
            self.spare = Some(job);
            return None;
        }
        if !self.plausible(&job) {
            self.stats.rejected += 1;
            self.spare = Some(job);
            // The window no longer agrees with the odometry: start it again
            // from the current keyframes rather than rejecting forever.
            self.rejected_in_row += 1;
            if self.rejected_in_row >= MAX_REJECTED_IN_ROW {
                self.restart_window();
            }
            return None;
        }
        self.rejected_in_row = 0;
        Some(job)
    }

    /// A solve is applied only if it is finite, fits (final RMS within
    /// `outlier_px`, at most [`MAX_OUTLIER_FRACTION`] rejected) and moves
    /// the newest keyframe by less than [`MAX_CORRECTION_FRACTION`] of the
    /// window's length and [`MAX_CORRECTION_DEG`]: a diverged or degenerate
    /// window is dropped, never published.
    fn plausible(&self, job: &BaJob) -> bool {
        let r = &job.report;
        let n = job.kf_ids.len();
        if n == 0 || !(r.final_rms_px <= self.cfg.outlier_px) {
            return false;
        }
        if r.outliers as f64 > MAX_OUTLIER_FRACTION * (r.observations + r.outliers) as f64 {
            return false;
        }
        let finite = |p: &Isometry3<f64>| {
            p.translation.vector.iter().all(|v| v.is_finite())
                && p.rotation.coords.iter().all(|v| v.is_finite())
        };
        if !job.problem.poses.iter().all(finite) {
            return false;
        }
        let (lo, hi) = OFFSET_SCALE_RANGE;
        if !(job.offset_scale >= lo && job.offset_scale <= hi) {
            return false;
        }
        let length: f64 = job
            .submitted
            .windows(2)
            .map(|w| (w[1].translation.vector - w[0].translation.vector).norm())
            .sum();
        let c = job.problem.poses[n - 1] * job.submitted[n - 1].inverse();
        let moved = (job.problem.poses[n - 1].translation.vector
            - job.submitted[n - 1].translation.vector)
            .norm();
        moved <= MAX_CORRECTION_FRACTION * length
            && c.rotation.angle().to_degrees() <= MAX_CORRECTION_DEG
    }

    /// Folds a result into the window (records, points) and returns the
    /// correction for what the odometry integrated since (module doc). The
    /// job is kept for reuse.
    pub fn apply(&mut self, job: BaJob) -> Option<BaCorrection> {
        let n = job.kf_ids.len();
        let out = (n > 0).then(|| {
            let newest_id = job.kf_ids[n - 1];
            let newest_pose = job.problem.poses[n - 1];
            let c_world = newest_pose * job.submitted[n - 1].inverse();
            (newest_id, newest_pose, c_world)
        });
        if let Some((newest_id, _, c_world)) = out {
            for r in self.records.iter_mut() {
                if r.id > newest_id {
                    r.t_world_rig = c_world * r.t_world_rig;
                } else if let Some(i) = job.kf_ids.iter().position(|&id| id == r.id) {
                    r.t_world_rig = job.problem.poses[i];
                }
            }
            // Points written by keyframes integrated after the job was made
            // move with them; the adjusted ones take the solve's value.
            for p in self.points.values_mut() {
                if p.written_kf > newest_id {
                    p.x_world = (c_world * Point3::from(p.x_world)).coords;
                }
            }
            for (l, key) in job.keys.iter().enumerate() {
                if !job.adjusted[l] {
                    continue;
                }
                if let Some(p) = self.points.get_mut(key) {
                    p.x_world = job.problem.points[l];
                    p.adjusted_by = job.seq;
                }
            }
            self.offset_scale = job.offset_scale;
            scale_offsets(&self.metric, self.offset_scale, &mut self.cams);
            self.stats.applied += 1;
            self.stats.offset_scale = self.offset_scale;
            self.stats.offset_scale_sigma = if self.cfg.estimate_offset_scale {
                job.report.offset_scale_sigma / job.report.offset_scale
            } else {
                f64::INFINITY
            };
            self.stats.rotation_spread_deg = job.submitted.first().map_or(0.0, |first| {
                job.submitted
                    .iter()
                    .map(|p| first.rotation.angle_to(&p.rotation).to_degrees())
                    .fold(0.0, f64::max)
            });
            self.stats.last = job.report;
            self.stats.last_correction_m = c_world.translation.vector.norm();
            self.stats.last_solve_ms = job.solve_ms;
            self.stats.total_solve_ms += job.solve_ms;
        }
        let seq = job.seq;
        self.spare = Some(job);
        let (newest_id, newest_pose, c_world) = out?;
        Some(BaCorrection {
            c_world,
            newest_id,
            newest_pose,
            seq,
        })
    }

    /// The adjusted world point of `(camera, id)` if job `seq` moved it.
    pub fn adjusted_point(&self, camera: usize, id: u64, seq: u64) -> Option<Vector3<f64>> {
        self.points
            .get(&point_key(camera, id))
            .filter(|p| p.adjusted_by == seq)
            .map(|p| p.x_world)
    }

    /// Keyframes in the window.
    pub fn len(&self) -> usize {
        self.records.len()
    }

    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }
}

#[cfg(test)]
#[path = "bundle_tests.rs"]
mod tests;
