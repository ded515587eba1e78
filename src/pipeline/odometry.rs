//! The estimation stage: keyframe-based motion estimation, scale propagation
//! and trajectory integration (paper Sec. IV-B), on rig-frame bearings of
//! tracked features. Single-threaded and deterministic; the runner feeds it
//! one assembled frame set at a time.
//!
//! # Per frame set `c`
//! 1. **Correspondences** with the current keyframe `K`: per camera, the
//!    features alive in both (same tracker id), by a merge of the two
//!    id-sorted lists: `b_K <-> b_c`.
//! 2. **Motion** `(R_c_K, t_c_K)`, `t` unit: the configured
//!    [`RigMotionEstimator`] (five-point RANSAC on the sphere, LM, optional
//!    generalized refinement).
//! 3. **Scale** `s` (metres of `t_c_K`): `K` carries metric points (in rig
//!    frame `K`, triangulated between earlier keyframes and fused); each
//!    inlier with a point observes `s` linearly (resection,
//!    [`structure`](super::structure) module doc), robustly combined.
//!    The first keyframe pair after a (re)start has no structure: its length
//!    is `estimator.initial_baseline_m` (or the last known speed times the
//!    elapsed time after a reset), the frame sets before it get the same
//!    length scaled by their parallax (flagged `SCALE_UNOBSERVED`).
//! 4. **Pose** (Eq. 2, `geometry::scale::integrate`):
//!    `T_world_c = T_world_K (R_c_K, s t_c_K)^-1`. A pure rotation keeps the
//!    position and updates the orientation (`s = 0`).
//! 5. **Keyframe** when the median rotation-compensated parallax
//!    `angle(R_c_K b_K, b_c)` over the inliers exceeds
//!    `odometry.keyframe_parallax_deg`, or the inliers fall below
//!    `keyframe_min_tracked_ratio` of the keyframe's features. The pair's
//!    scale is re-measured against `K`'s structure (`scale_method`:
//!    resection as above, or the paper's ratio of the points triangulated
//!    from `(K_prev -> K)` and from `(K -> c)`, `geometry::scale::scale_ratio`,
//!    iterated to a fixed point because the camera offsets make a
//!    triangulation not exactly proportional to the scale). Then every
//!    inlier is triangulated at that scale with the true camera centres, the
//!    point `K` knew is carried into frame `c` (`X_c = R X_K + s t`, its
//!    variance inflated by 0.3 % of the depth per keyframe), and the two are
//!    fused by inverse variance (paper: "the 3D points should be updated
//!    using correspondences of all the frames").
//! 6. **Failure** (too few correspondences, no consensus): the last pose is
//!    repeated, flagged `LOST`; after `odometry.max_failures` consecutive
//!    failures the trajectory is re-initialised (`reset_counter` += 1): the
//!    next frame set with enough features becomes the first keyframe of a new
//!    trajectory anchored at the last pose.
//!
//! # State
//! [`Odometry`] holds its settings (fixed at construction), its [`State`]
//! (initialising: no keyframe; tracking; lost: a keyframe but the last
//! motions failed, with their count), the current keyframe and trajectory
//! (last pose, covariance, speed) and a scratch struct of per-frame-set
//! buffers. Thresholds and bearing sigmas are per camera: pixels over each
//! camera's own focal length (`rig_motion` module doc).
//!
//! # With the IMU ([`Odometry::set_imu`], `gyro` module doc)
//! The frame sets' samples are integrated here too, with the bias estimate
//! (`Odometry::push_imu`), and give the rotation `R_c_K` since the keyframe
//! with its variance: a prior. In step 2, a five-point motion whose rotation
//! agrees with the prior (within 4 sigma of both, at least 0.5 deg) is fused
//! with it (`gyro::fuse_rotation_prior`: one Gauss-Newton step with the
//! prior's information, the direction moving with the rotation); one that
//! disagrees, or no five-point motion at all, is compared with the
//! translation RANSAC given the gyro's rotation
//! (`RigMotionEstimator::estimate_given_rotation`), and the one with more
//! inliers is kept. At every keyframe the vision rotation over the keyframe
//! interval updates the gyro bias. When vision fails (step 6) the
//! orientation follows the gyro from the last good pose while the position
//! stays (still `LOST`: the translation is not known), so a trajectory
//! re-initialised after a failure starts with the right orientation.
//! Published poses are rotated into the gravity-level world
//! (`GyroAid::level`). Without a mount or without samples, none of this
//! runs and every result is as without an IMU.
//!
//! Covariances: [`covariance`](super::covariance). Every buffer is sized at
//! construction or grows to the feature count once; the steady state does
//! not allocate.

use nalgebra::{Isometry3, Matrix6, Point3, Translation3, UnitQuaternion, Vector3};

use super::bundle::{BaStats, BaWindow};
use super::covariance::{inflate, propagate, relative_covariance, upper_triangle};
use super::frontend::CameraFeatures;
use super::gyro::{fuse_rotation_prior, GyroAid, GyroStamp, RotationPrior};
use super::metric_scale::{MetricScale, MetricScaleOptions, MetricStats, WindowScale};
use super::options::{OdometryConfig, PipelineOptions, ScaleMethod};
use super::rig_motion::{camera_angles_rad, RigMotion, RigMotionEstimator};
use super::structure::{
    fuse, robust_weighted_mean, scale_observation, triangulate_metric, MIN_OBSERVATIONS,
};
use super::{PoseEstimate, PoseStatus, MAX_CAMERAS};
use crate::geometry::ba::{refine_pose, PoseObservation};
use crate::geometry::rig::Rig;
use crate::geometry::scale::{integrate, scale_ratio};
use crate::geometry::{angle_between_deg, RelPose};
use crate::rig_file::ImuMount;
use crate::stream::ImuSample;

/// Inliers a camera needs to count in `cameras_used`.
pub const MIN_CAMERA_INLIERS: usize = 10;
/// Relative depth standard deviation added to a point per keyframe it is
/// carried over (motion errors the point's own variance does not know).
const CARRY_REL_SIGMA: f64 = 0.003;
/// Points whose depth sigma exceeds this fraction of their depth are dropped.
const MAX_REL_SIGMA: f64 = 0.25;
/// Points beyond this distance are dropped, metres.
const MAX_DEPTH_M: f64 = 500.0;
/// Model-error floor of one keyframe-to-frame motion (rotation, translation
/// direction, relative scale): the information of the epipolar fit alone
/// ignores tracking biases, structure and calibration errors, and is 10-20x
/// too confident; these values make the propagated sigmas match the errors
/// measured on the built-in rendered flight.
const MODEL_ROT_SIGMA_RAD: f64 = 0.05 * std::f64::consts::PI / 180.0;
const MODEL_DIR_SIGMA_RAD: f64 = 0.01;
const MODEL_REL_SCALE_SIGMA: f64 = 0.01;
/// Relative sigma of a scale carried by the last speed (`speed * dt`):
/// the vehicle may have sped up or slowed down since it was measured.
const SPEED_CARRY_SIGMA: f64 = 0.3;
/// Position and angle variance added per frame set while lost.
const LOST_VAR_M2: f64 = 0.05 * 0.05;
const LOST_VAR_RAD2: f64 = 0.01 * 0.01;
/// A vision rotation within this many sigmas (of gyro and vision together)
/// of the gyro's agrees with it.
const GYRO_GATE_SIGMAS: f64 = 4.0;
/// The smallest disagreement that counts, radians (0.5 deg).
const GYRO_MIN_GATE_RAD: f64 = 0.5 * std::f64::consts::PI / 180.0;

#[derive(Debug, Clone, Copy, PartialEq)]
struct KfFeature {
    id: u64,
    /// Rig-frame bearing at the keyframe.
    bearing: Vector3<f64>,
    /// Metric point in rig frame K; valid when `var` is finite.
    point: Vector3<f64>,
    /// Depth variance, m^2 (infinite: no point).
    var: f64,
}

/// The inliers `j` of the current correspondences whose keyframe feature
/// carries a metric point (finite variance): `(j, camera, feature)`. Shared
/// by the resection scale and the motion-only refinement. Takes the fields
/// rather than `&Odometry` so the callers can fill their own buffers.
fn inliers_with_points<'a>(
    mask: &'a [bool],
    cam_idx: &'a [u8],
    kf_ref: &'a [u32],
    kf: &'a Keyframe,
) -> impl Iterator<Item = (usize, usize, &'a KfFeature)> + 'a {
    mask.iter()
        .enumerate()
        .filter(|(_, &m)| m)
        .filter_map(move |(j, _)| {
            let k = usize::from(cam_idx[j]);
            let f = &kf.cams[k][kf_ref[j] as usize];
            f.var.is_finite().then_some((j, k, f))
        })
}

#[derive(Debug, Clone)]
struct Keyframe {
    timestamp_ns: u64,
    t_world_rig: Isometry3<f64>,
    cov: Matrix6<f64>,
    /// Per camera, sorted by id.
    cams: Vec<Vec<KfFeature>>,
    num_features: usize,
    num_points: usize,
    /// Id in the bundle-adjustment window (0: none).
    ba_id: u64,
    /// The gyro orientation at the keyframe (with the IMU).
    gyro: Option<GyroStamp>,
}

impl Keyframe {
    fn new(n_cams: usize, capacity: usize) -> Self {
        Self {
            timestamp_ns: 0,
            t_world_rig: Isometry3::identity(),
            cov: Matrix6::zeros(),
            cams: (0..n_cams).map(|_| Vec::with_capacity(capacity)).collect(),
            num_features: 0,
            num_points: 0,
            ba_id: 0,
            gyro: None,
        }
    }
}

/// Counters of the estimation stage.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct OdometryStats {
    pub frames: u64,
    pub keyframes: u64,
    /// Frame sets whose motion could not be estimated.
    pub failures: u64,
    pub resets: u32,
    pub pure_rotations: u64,
    /// Frame sets whose scale came from the constant-speed fallback.
    pub scale_fallbacks: u64,
    /// Frame sets whose pose the motion-only refinement set.
    pub refined: u64,
    /// Motions fused with the gyro's rotation prior.
    pub gyro_fused: u64,
    /// Motions estimated from the gyro's rotation (five-point failed or
    /// contradicted by the gyro).
    pub gyro_hypotheses: u64,
    /// Failed frame sets whose orientation the gyro carried.
    pub gyro_bridged: u64,
}

/// Settings fixed at construction.
struct Settings {
    opts: OdometryConfig,
    initial_baseline_m: f64,
    min_inliers: usize,
    /// Camera centres in the rig frame, metres (see [`Odometry::centres`]).
    metric_centres: Vec<Vector3<f64>>,
    n_cams: usize,
    /// `odometry.bearing_sigma_px` per camera focal, radians.
    sigma_rad: [f64; MAX_CAMERAS],
    /// `estimator.ransac_threshold_px` per camera focal, radians.
    threshold_rad: [f64; MAX_CAMERAS],
    rig: Rig,
}

/// Buffers of one frame set, sized at construction and reused (no
/// allocation in the steady state). Correspondence `j` is `b_k[j] <->
/// b_c[j]`, camera `cam_idx[j]`, keyframe feature `kf_ref[j]`, current
/// feature `cur_ref[j]`; camera `k`'s are `cam_range[k]`.
struct Scratch {
    b_k: Vec<Vector3<f64>>,
    b_c: Vec<Vector3<f64>>,
    cam_idx: Vec<u8>,
    kf_ref: Vec<u32>,
    cur_ref: Vec<u32>,
    cam_range: [(usize, usize); MAX_CAMERAS],
    /// Inliers of the last motion.
    mask: Vec<bool>,
    values: Vec<f64>,
    obs: Vec<(f64, f64)>,
    xs: Vec<Vector3<f64>>,
    ys: Vec<Vector3<f64>>,
    pose_obs: Vec<PoseObservation>,
    /// The keyframe being built (swapped with the current one).
    next: Keyframe,
}

impl Scratch {
    fn new(n_cams: usize, per_cam: usize) -> Self {
        let cap = per_cam * n_cams;
        Self {
            b_k: Vec::with_capacity(cap),
            b_c: Vec::with_capacity(cap),
            cam_idx: Vec::with_capacity(cap),
            kf_ref: Vec::with_capacity(cap),
            cur_ref: Vec::with_capacity(cap),
            cam_range: [(0, 0); MAX_CAMERAS],
            mask: Vec::with_capacity(cap),
            values: Vec::with_capacity(cap),
            obs: Vec::with_capacity(cap),
            xs: Vec::with_capacity(cap),
            ys: Vec::with_capacity(cap),
            pose_obs: Vec::with_capacity(cap),
            next: Keyframe::new(n_cams, per_cam),
        }
    }
}

/// Where the odometry stands (module doc, steps 3 and 6).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    /// No keyframe: the next frame set with enough features starts a
    /// trajectory at the last pose.
    Initialising,
    /// A keyframe, the last motion estimated. `scale_known`: the first
    /// keyframe pair after the start was made (a metric reference exists).
    Tracking { scale_known: bool },
    /// A keyframe, but the last `failures` frame sets' motions failed
    /// (fewer than `odometry.max_failures`).
    Lost { scale_known: bool, failures: u32 },
}

impl State {
    fn has_keyframe(self) -> bool {
        self != State::Initialising
    }

    fn scale_known(self) -> bool {
        match self {
            State::Initialising => false,
            State::Tracking { scale_known } | State::Lost { scale_known, .. } => scale_known,
        }
    }
}

/// The estimation stage's state (see module doc).
pub struct Odometry {
    settings: Settings,
    state: State,
    estimator: RigMotionEstimator,
    /// The current keyframe (valid unless [`State::Initialising`]).
    kf: Keyframe,
    /// Last measured speed, m/s (keyframe pair length / duration).
    speed_m_s: Option<f64>,
    last_pose: Isometry3<f64>,
    last_cov: Matrix6<f64>,
    reset_counter: u32,
    stats: OdometryStats,
    scratch: Scratch,
    /// Bundle adjustment (`[estimator.ba]`), when enabled.
    ba: Option<BaWindow>,
    /// Units per metre from the windows' offset scale; what is published
    /// is in metres (`metric_scale` module doc).
    metric: MetricScale,
    /// The IMU's use (module doc), when a mount was given.
    gyro: Option<GyroAid>,
    /// The gyro orientation at the frame set being processed.
    gyro_now: Option<GyroStamp>,
    /// The gyro orientation and the pose's orientation at the last frame
    /// set whose motion was estimated (bridging failures).
    gyro_anchor: Option<(GyroStamp, UnitQuaternion<f64>)>,
}

/// One inlier angle for the fallback covariance of a motion whose inliers
/// come from cameras with their own angles (`per_cam[k]` inliers at
/// `threshold_rad[k]`): the angle whose information equals theirs summed,
/// `sqrt(n / sum(n_k / tau_k^2))`; the common angle when the cameras share one.
fn inlier_threshold_rad(per_cam: &[usize; MAX_CAMERAS], threshold_rad: &[f64; MAX_CAMERAS]) -> f64 {
    let used = || (0..MAX_CAMERAS).filter(|&k| per_cam[k] > 0);
    let first = used().next().map_or(threshold_rad[0], |k| threshold_rad[k]);
    if used().all(|k| threshold_rad[k] == first) {
        return first;
    }
    let (n, info) = used().fold((0.0, 0.0), |(n, info), k| {
        let c = per_cam[k] as f64;
        (n + c, info + c / (threshold_rad[k] * threshold_rad[k]))
    });
    (n / info).sqrt()
}

/// Largest difference between the refined and the epipolar translation
/// accepted, as a fraction of the keyframe distance (plus 2 cm).
const MAX_REFINE_SHIFT: f64 = 0.3;

/// A vision rotation `R_c_K` and its per-axis variance (rad^2).
type VisionRotation = (nalgebra::Rotation3<f64>, f64);

/// The scale of one frame set and how it was obtained.
#[derive(Debug, Clone, Copy)]
struct ScaleChoice {
    scale: f64,
    var: f64,
    observed: bool,
    fallback: bool,
}

impl Odometry {
    pub fn new(opts: &PipelineOptions, rig: &Rig) -> Self {
        let n_cams = rig.cameras.len().min(MAX_CAMERAS);
        let per_cam = opts.tracker.max_features.max(1) as usize;
        let per_camera = |px: f64| {
            let a = camera_angles_rad(px, rig);
            std::array::from_fn(|k| a.get(k).copied().unwrap_or(f64::INFINITY))
        };
        Self {
            settings: Settings {
                opts: opts.odometry.clone(),
                initial_baseline_m: opts.estimator.initial_baseline_m,
                min_inliers: opts.estimator.min_inliers as usize,
                metric_centres: rig.centres_rig(),
                n_cams,
                sigma_rad: per_camera(opts.odometry.bearing_sigma_px),
                threshold_rad: per_camera(opts.estimator.ransac_threshold_px),
                rig: rig.clone(),
            },
            state: State::Initialising,
            estimator: RigMotionEstimator::new(&opts.estimator, rig),
            kf: Keyframe::new(n_cams, per_cam),
            speed_m_s: None,
            last_pose: Isometry3::identity(),
            last_cov: Matrix6::zeros(),
            reset_counter: 0,
            stats: OdometryStats::default(),
            scratch: Scratch::new(n_cams, per_cam),
            ba: opts
                .estimator
                .ba
                .enabled
                .then(|| BaWindow::new(&opts.estimator.ba, rig)),
            metric: MetricScale::new(MetricScaleOptions::default()),
            gyro: None,
            gyro_now: None,
            gyro_anchor: None,
        }
    }

    /// Uses the IMU mounted as `mount` (module doc); gravity is aligned with
    /// the rig axis `down_rig` of the world.
    pub fn set_imu(&mut self, mount: &ImuMount, down_rig: Vector3<f64>) {
        self.gyro = Some(GyroAid::new(mount, down_rig));
    }

    /// A frame set's IMU samples, in the order of the frame sets (before
    /// its [`Odometry::process`]; ignored without [`Odometry::set_imu`]).
    pub fn push_imu(&mut self, samples: &[ImuSample]) {
        if let Some(g) = self.gyro.as_mut() {
            g.push(samples);
        }
    }

    /// The IMU was used in this run (a mount and samples).
    pub fn imu_used(&self) -> bool {
        self.gyro.as_ref().is_some_and(|g| g.samples > 0)
    }

    /// The gyro's state (bias, gravity), with the IMU.
    pub fn gyro(&self) -> Option<&GyroAid> {
        self.gyro.as_ref()
    }

    /// The bundle-adjustment window, when enabled.
    pub fn bundle_adjustment(&mut self) -> Option<&mut BaWindow> {
        self.ba.as_mut()
    }

    /// Counters of the bundle adjustment, when enabled.
    pub fn ba_stats(&self) -> Option<BaStats> {
        self.ba.as_ref().map(|b| b.stats())
    }

    /// Solves in place again (ends a BA thread's channels).
    pub fn disconnect_ba(&mut self) {
        if let Some(b) = self.ba.as_mut() {
            b.disconnect(&self.settings.rig);
        }
    }

    pub fn stats(&self) -> OdometryStats {
        self.stats
    }

    /// Counters of the metric scale's fusion.
    pub fn metric_stats(&self) -> MetricStats {
        self.metric.stats()
    }

    /// The metric scale's fusion and publishing map.
    pub fn metric(&self) -> &MetricScale {
        &self.metric
    }

    pub fn reset_counter(&self) -> u32 {
        self.reset_counter
    }

    /// Forgets everything: the next frame set starts a new world at identity.
    pub fn restart(&mut self) {
        self.state = State::Initialising;
        self.speed_m_s = None;
        self.last_pose = Isometry3::identity();
        self.last_cov = Matrix6::zeros();
        self.reset_counter = 0;
        self.stats = OdometryStats::default();
        if let Some(b) = self.ba.as_mut() {
            b.reset();
            b.forget_offset_scale();
        }
        self.metric = MetricScale::new(*self.metric.options());
        if let Some(g) = self.gyro.as_mut() {
            g.restart();
        }
        self.gyro_now = None;
        self.gyro_anchor = None;
    }

    /// Processes one frame set (`cams[k]` is camera `k`; missing or `!ok`
    /// cameras contribute nothing) and returns the pose to publish.
    pub fn process(
        &mut self,
        sequence: u64,
        timestamp_ns: u64,
        cams: &[CameraFeatures],
    ) -> PoseEstimate {
        self.stats.frames += 1;
        self.poll_ba();
        self.gyro_now = self.gyro.as_mut().and_then(|g| g.at_frame(timestamp_ns));
        let mut pose = if !self.state.has_keyframe() {
            self.try_start(sequence, timestamp_ns, cams)
        } else {
            match self.track(sequence, timestamp_ns, cams) {
                Some(pose) => pose,
                None => self.fail(sequence, timestamp_ns),
            }
        };
        // Internally in trajectory units; published in metres.
        self.metric.step(&self.last_pose.translation.vector);
        self.metric.publish(&mut pose);
        if let Some(g) = &self.gyro {
            g.level(&mut pose);
        }
        pose
    }

    fn camera<'a>(&self, cams: &'a [CameraFeatures], k: usize) -> Option<&'a CameraFeatures> {
        cams.get(k).filter(|c| c.ok && c.camera == k)
    }

    fn pose_estimate(
        &self,
        sequence: u64,
        timestamp_ns: u64,
        status: PoseStatus,
        inliers: usize,
        cameras_used: usize,
    ) -> PoseEstimate {
        PoseEstimate {
            sequence,
            timestamp_ns,
            t_world_rig: self.last_pose,
            status,
            inliers: inliers as u32,
            cameras_used: cameras_used as u32,
            reset_counter: self.reset_counter,
            covariance: upper_triangle(&self.last_cov),
        }
    }

    /// No keyframe: start one if the frame set has enough features.
    fn try_start(
        &mut self,
        sequence: u64,
        timestamp_ns: u64,
        cams: &[CameraFeatures],
    ) -> PoseEstimate {
        let total: usize = (0..self.settings.n_cams)
            .filter_map(|k| self.camera(cams, k))
            .map(|c| c.features.len())
            .sum();
        if total < self.settings.opts.min_init_features as usize {
            self.bridge_orientation();
            return self.pose_estimate(sequence, timestamp_ns, PoseStatus::LOST, 0, 0);
        }
        // A restart after a failure begins at the gyro's orientation now.
        self.bridge_orientation();
        self.gyro_anchor = self.gyro_now.map(|g| (g, self.last_pose.rotation));
        let (mut n, mut used) = (0usize, 0usize);
        for k in 0..self.settings.n_cams {
            self.kf.cams[k].clear();
            let Some(c) = cams.get(k).filter(|c| c.ok && c.camera == k) else {
                continue;
            };
            used += usize::from(!c.features.is_empty());
            for f in &c.features {
                self.kf.cams[k].push(KfFeature {
                    id: f.id,
                    bearing: f.bearing_rig,
                    point: Vector3::zeros(),
                    var: f64::INFINITY,
                });
            }
            n += c.features.len();
        }
        self.kf.timestamp_ns = timestamp_ns;
        self.kf.t_world_rig = self.last_pose;
        self.kf.cov = self.last_cov;
        self.kf.num_features = n;
        self.kf.num_points = 0;
        self.kf.ba_id = 0;
        self.kf.gyro = self.gyro_now;
        if let Some(b) = self.ba.as_mut() {
            b.reset();
            let kf = &self.kf;
            self.kf.ba_id = b.add_keyframe(
                &kf.t_world_rig,
                kf.cams
                    .iter()
                    .enumerate()
                    .flat_map(|(k, c)| c.iter().map(move |f| (k, f.id, &f.bearing, None))),
            );
        }
        self.state = State::Tracking { scale_known: false };
        self.stats.keyframes += 1;
        self.pose_estimate(
            sequence,
            timestamp_ns,
            PoseStatus::OK | PoseStatus::SCALE_UNOBSERVED,
            0,
            used,
        )
    }

    fn fail(&mut self, sequence: u64, timestamp_ns: u64) -> PoseEstimate {
        let failures = match self.state {
            State::Lost { failures, .. } => failures + 1,
            _ => 1,
        };
        self.state = State::Lost {
            scale_known: self.state.scale_known(),
            failures,
        };
        self.stats.failures += 1;
        self.last_cov = inflate(&self.last_cov, LOST_VAR_M2, LOST_VAR_RAD2);
        self.bridge_orientation();
        if failures >= self.settings.opts.max_failures {
            // Re-initialise: the next frame set with features starts a new
            // trajectory at the last pose.
            self.state = State::Initialising;
            self.reset_counter += 1;
            self.stats.resets += 1;
            if let Some(b) = self.ba.as_mut() {
                b.reset();
                // Without a speed the new trajectory starts at the initial
                // baseline: new length units.
                if self.speed_m_s.is_none() {
                    b.forget_offset_scale();
                }
            }
            // The new trajectory's units: the initial baseline (new units,
            // nothing known), or the last speed carried across the gap (a
            // guess: frame_scale gives it 30 %), to be re-observed.
            if self.speed_m_s.is_none() {
                self.metric.forget();
            } else {
                self.metric.bridge(SPEED_CARRY_SIGMA);
            }
        }
        self.pose_estimate(sequence, timestamp_ns, PoseStatus::LOST, 0, 0)
    }

    /// Vision failed: the orientation follows the gyro from the last good
    /// pose (module doc); the position stays.
    fn bridge_orientation(&mut self) {
        let (Some(g), Some((a, q)), Some(now)) = (&self.gyro, self.gyro_anchor, self.gyro_now)
        else {
            return;
        };
        if let Some(p) = g.prior(&a, &now) {
            // R_world_c = R_world_a R_c_a^T.
            self.last_pose.rotation = q * UnitQuaternion::from_rotation_matrix(&p.r_c_k.inverse());
            self.stats.gyro_bridged += 1;
        }
    }

    /// The gyro's rotation prior since the keyframe, with the IMU.
    fn gyro_prior(&self) -> Option<RotationPrior> {
        let g = self.gyro.as_ref()?;
        g.prior(self.kf.gyro.as_ref()?, self.gyro_now.as_ref()?)
    }

    /// The motion K -> c from the five-point result `vision` and the gyro
    /// prior (module doc, "With the IMU"); fills the inlier mask. Also the
    /// vision rotation and its variance when it agreed with the gyro (the
    /// bias observation).
    fn choose_motion(
        &mut self,
        vision: Result<RigMotion, crate::geometry::EstimateError>,
        prior: Option<RotationPrior>,
    ) -> Option<(RigMotion, Option<VisionRotation>)> {
        self.scratch.mask.clear();
        if vision.is_ok() {
            self.scratch
                .mask
                .extend_from_slice(self.estimator.inliers());
        }
        let Some(p) = prior else {
            return vision.ok().map(|m| (m, None));
        };
        let thr = self.settings.threshold_rad[0];
        let floor = MODEL_ROT_SIGMA_RAD * MODEL_ROT_SIGMA_RAD;
        let vision_var = |m: &RigMotion| {
            let c = relative_covariance(&m.information, m.num_inliers, thr);
            (c[(0, 0)] + c[(1, 1)] + c[(2, 2)]) / 3.0 + floor
        };
        let min = self.settings.min_inliers;
        let vision = vision.ok();
        if let Some(v) = vision.filter(|v| v.num_inliers >= min) {
            let var = vision_var(&v);
            let err = (p.r_c_k * v.pose.rotation.inverse()).angle();
            let gate = (GYRO_GATE_SIGMAS * (3.0 * (var + p.var)).sqrt()).max(GYRO_MIN_GATE_RAD);
            if err <= gate {
                let fused =
                    fuse_rotation_prior(&v.pose, &v.information, v.num_inliers, thr, floor, &p);
                let mut m = v;
                if let Some((pose, information)) = fused {
                    m.pose = pose;
                    m.information = information;
                    self.stats.gyro_fused += 1;
                }
                return Some((m, Some((v.pose.rotation, var))));
            }
        }
        let given = self
            .estimator
            .estimate_given_rotation(
                &self.scratch.b_k,
                &self.scratch.b_c,
                &self.scratch.cam_idx,
                &p.r_c_k,
                p.var,
            )
            .ok();
        match (vision, given) {
            (v, Some(g))
                if g.num_inliers >= min && g.num_inliers > v.map_or(0, |v| v.num_inliers) =>
            {
                self.scratch.mask.clear();
                self.scratch
                    .mask
                    .extend_from_slice(self.estimator.inliers());
                self.stats.gyro_hypotheses += 1;
                Some((g, None))
            }
            (Some(v), _) => Some((v, None)),
            _ => None,
        }
    }

    /// Merge of the keyframe's and the frame set's id-sorted feature lists.
    fn build_correspondences(&mut self, cams: &[CameraFeatures]) {
        self.scratch.b_k.clear();
        self.scratch.b_c.clear();
        self.scratch.cam_idx.clear();
        self.scratch.kf_ref.clear();
        self.scratch.cur_ref.clear();
        for k in 0..self.settings.n_cams {
            let start = self.scratch.b_k.len();
            if let Some(c) = cams.get(k).filter(|c| c.ok && c.camera == k) {
                let kf = &self.kf.cams[k];
                let (mut i, mut j) = (0usize, 0usize);
                while i < kf.len() && j < c.features.len() {
                    let (a, b) = (kf[i].id, c.features[j].id);
                    if a == b {
                        self.scratch.b_k.push(kf[i].bearing);
                        self.scratch.b_c.push(c.features[j].bearing_rig);
                        self.scratch.cam_idx.push(k as u8);
                        self.scratch.kf_ref.push(i as u32);
                        self.scratch.cur_ref.push(j as u32);
                        i += 1;
                        j += 1;
                    } else if a < b {
                        i += 1;
                    } else {
                        j += 1;
                    }
                }
            }
            self.scratch.cam_range[k] = (start, self.scratch.b_k.len());
        }
    }

    fn track(
        &mut self,
        sequence: u64,
        timestamp_ns: u64,
        cams: &[CameraFeatures],
    ) -> Option<PoseEstimate> {
        self.build_correspondences(cams);
        if self.scratch.b_k.len() < self.settings.min_inliers.max(8) {
            return None;
        }
        let vision =
            self.estimator
                .estimate(&self.scratch.b_k, &self.scratch.b_c, &self.scratch.cam_idx);
        let prior = self.gyro_prior();
        let (m, vision_rot) = self.choose_motion(vision, prior)?;
        if m.num_inliers < self.settings.min_inliers
            || (!m.pure_rotation && !(m.pose.translation.norm() > 0.5))
        {
            return None;
        }
        if self.scratch.mask.len() != self.scratch.b_k.len() {
            return None;
        }
        let scale_known = self.state.scale_known();
        self.state = State::Tracking { scale_known };

        // Per-camera support and median parallax over the inliers.
        let mut per_cam = [0usize; MAX_CAMERAS];
        self.scratch.values.clear();
        for j in 0..self.scratch.b_k.len() {
            if self.scratch.mask[j] {
                per_cam[usize::from(self.scratch.cam_idx[j])] += 1;
                self.scratch.values.push(angle_between_deg(
                    &(m.pose.rotation * self.scratch.b_k[j]),
                    &self.scratch.b_c[j],
                ));
            }
        }
        let cameras_used = per_cam.iter().filter(|&&n| n >= MIN_CAMERA_INLIERS).count();
        let parallax_deg = if self.scratch.values.is_empty() {
            0.0
        } else {
            let mid = self.scratch.values.len() / 2;
            *self
                .scratch
                .values
                .select_nth_unstable_by(mid, |a, b| a.total_cmp(b))
                .1
        };
        let dt_s = timestamp_ns.saturating_sub(self.kf.timestamp_ns) as f64 * 1e-9;

        let mut status = PoseStatus::OK;
        if cameras_used < self.settings.n_cams || m.num_inliers < 2 * self.settings.min_inliers {
            status.insert(PoseStatus::DEGRADED);
        }
        let mut sc = self.frame_scale(&m, parallax_deg, dt_s);

        let o = &self.settings.opts;
        let first_pair = !scale_known;
        let kf_parallax = if first_pair {
            o.first_keyframe_parallax_deg
        } else {
            o.keyframe_parallax_deg
        };
        let by_parallax = !m.pure_rotation && parallax_deg >= kf_parallax;
        let by_count =
            (m.num_inliers as f64) < o.keyframe_min_tracked_ratio * self.kf.num_features as f64;
        let promote = if first_pair {
            !m.pure_rotation
                && (by_parallax || (by_count && parallax_deg >= 2.0 * o.min_triangulation_deg))
        } else {
            by_parallax || by_count
        };
        if promote && !m.pure_rotation {
            if first_pair {
                sc = ScaleChoice {
                    scale: match self.speed_m_s {
                        Some(v) if dt_s > 0.0 => v * dt_s,
                        _ => self.settings.initial_baseline_m,
                    },
                    var: 0.0,
                    observed: false,
                    fallback: false,
                };
            } else if self.settings.opts.scale_method == ScaleMethod::Ratio && sc.observed {
                if let Some(s) = self.ratio_scale(&m.pose, sc.scale) {
                    sc.scale = s;
                }
            }
        }
        if !sc.observed && !m.pure_rotation {
            status.insert(PoseStatus::SCALE_UNOBSERVED);
        }
        if sc.fallback {
            status.insert(PoseStatus::DEGRADED);
            self.stats.scale_fallbacks += 1;
        }
        if m.pure_rotation {
            self.stats.pure_rotations += 1;
        }

        // Motion-only refinement against the keyframe's points.
        let (mut rel, mut scale) = (m.pose, sc.scale);
        if sc.observed && !m.pure_rotation {
            if let Some((p, s)) = self.refine_frame(&m.pose, sc.scale) {
                (rel, scale) = (p, s);
                self.stats.refined += 1;
            }
        }
        let pose_c = integrate(&self.kf.t_world_rig, &rel, scale);
        let threshold_rad = inlier_threshold_rad(&per_cam, &self.settings.threshold_rad);
        let mut cov_rel = relative_covariance(&m.information, m.num_inliers, threshold_rad);
        for i in 0..3 {
            cov_rel[(i, i)] += MODEL_ROT_SIGMA_RAD * MODEL_ROT_SIGMA_RAD;
        }
        for i in 3..5 {
            cov_rel[(i, i)] += MODEL_DIR_SIGMA_RAD * MODEL_DIR_SIGMA_RAD;
        }
        let scale_var = sc.var + (MODEL_REL_SCALE_SIGMA * sc.scale).powi(2);
        let cov_c = propagate(
            &self.kf.cov,
            &self.kf.t_world_rig,
            &rel,
            scale,
            scale_var,
            &cov_rel,
        );
        self.last_pose = pose_c;
        self.last_cov = cov_c;

        self.gyro_anchor = self.gyro_now.map(|g| (g, pose_c.rotation));
        if promote {
            if let (Some(g), Some(p), Some((r_v, var))) = (self.gyro.as_mut(), prior, vision_rot) {
                g.observe_bias(&p, &r_v, var);
            }
            self.make_keyframe(cams, &rel, scale, m.pure_rotation, timestamp_ns);
            if first_pair {
                self.state = State::Tracking { scale_known: true };
            }
            if !m.pure_rotation && !sc.fallback && dt_s > 0.0 {
                self.speed_m_s = Some(scale / dt_s);
            }
        }
        Some(self.pose_estimate(sequence, timestamp_ns, status, m.num_inliers, cameras_used))
    }

    /// Scale of the motion K -> c for publishing (module doc, step 3).
    fn frame_scale(&mut self, m: &RigMotion, parallax_deg: f64, dt_s: f64) -> ScaleChoice {
        if m.pure_rotation {
            return ScaleChoice {
                scale: 0.0,
                var: 0.0,
                observed: true,
                fallback: false,
            };
        }
        if !self.state.scale_known() {
            let scale = match self.speed_m_s {
                Some(v) if dt_s > 0.0 => v * dt_s,
                _ => {
                    self.settings.initial_baseline_m
                        * (parallax_deg / self.settings.opts.first_keyframe_parallax_deg)
                            .clamp(0.0, 1.5)
                }
            };
            return ScaleChoice {
                scale,
                var: (SPEED_CARRY_SIGMA * scale).powi(2),
                observed: false,
                fallback: false,
            };
        }
        if self.kf.num_points >= MIN_OBSERVATIONS {
            if let Some(r) = self.resect(&m.pose) {
                if r.0 > 0.0 {
                    return ScaleChoice {
                        scale: r.0,
                        var: r.1,
                        observed: true,
                        fallback: false,
                    };
                }
            }
        }
        let scale = match self.speed_m_s {
            Some(v) if dt_s > 0.0 => v * dt_s,
            _ => {
                self.settings.initial_baseline_m
                    * (parallax_deg / self.settings.opts.keyframe_parallax_deg).clamp(0.0, 1.5)
            }
        };
        ScaleChoice {
            scale,
            var: (SPEED_CARRY_SIGMA * scale).powi(2),
            observed: false,
            fallback: true,
        }
    }

    /// Robust resection scale `(s, var_s)` of `pose` from the keyframe's points.
    fn resect(&mut self, pose: &RelPose) -> Option<(f64, f64)> {
        let centres = self.centres();
        self.scratch.obs.clear();
        for (j, k, f) in inliers_with_points(
            &self.scratch.mask,
            &self.scratch.cam_idx,
            &self.scratch.kf_ref,
            &self.kf,
        ) {
            if let Some(o) = scale_observation(
                pose,
                &centres[k],
                &f.point,
                f.var,
                &self.scratch.b_c[j],
                self.settings.sigma_rad[k],
            ) {
                self.scratch.obs.push(o);
            }
        }
        let r = robust_weighted_mean(&mut self.scratch.obs, &mut self.scratch.values)?;
        Some((r.value, r.sigma * r.sigma))
    }

    /// The paper's scale: ratio of the keyframe's points to the points
    /// triangulated from (K -> c), iterated from `s0` (module doc, step 5).
    fn ratio_scale(&mut self, pose: &RelPose, s0: f64) -> Option<f64> {
        let centres = self.centres();
        let min_angle = self.settings.opts.min_triangulation_deg.to_radians();
        let r_k_c = pose.rotation.inverse();
        let mut s = s0;
        for _ in 0..4 {
            self.scratch.xs.clear();
            self.scratch.ys.clear();
            for j in 0..self.scratch.b_k.len() {
                if !self.scratch.mask[j] {
                    continue;
                }
                let k = usize::from(self.scratch.cam_idx[j]);
                let f = &self.kf.cams[k][self.scratch.kf_ref[j] as usize];
                if !f.var.is_finite() {
                    continue;
                }
                let Some(t) = triangulate_metric(
                    pose,
                    s,
                    &centres[k],
                    &self.scratch.b_k[j],
                    &self.scratch.b_c[j],
                    self.settings.sigma_rad[k],
                ) else {
                    continue;
                };
                if t.angle_rad < min_angle {
                    continue;
                }
                self.scratch.xs.push(f.point);
                self.scratch.ys.push(r_k_c * (t.x_c - pose.translation * s));
            }
            let r = scale_ratio(&self.scratch.xs, &self.scratch.ys, &mut self.scratch.values)
                .ok()?
                .scale;
            s *= r;
            if !(s.is_finite() && s > 0.0) {
                return None;
            }
            if (r - 1.0).abs() < 1e-6 {
                break;
            }
        }
        Some(s)
    }

    /// Makes frame set `c` the keyframe (module doc, step 5).
    // `k` indexes several per-camera arrays at once.
    #[allow(clippy::needless_range_loop)]
    fn make_keyframe(
        &mut self,
        cams: &[CameraFeatures],
        pose: &RelPose,
        scale: f64,
        pure_rotation: bool,
        timestamp_ns: u64,
    ) {
        let min_angle = self.settings.opts.min_triangulation_deg.to_radians();
        let centres = self.centres();
        let t_m = pose.translation * scale;
        let (mut n, mut n_pts) = (0usize, 0usize);
        for k in 0..self.settings.n_cams {
            self.scratch.next.cams[k].clear();
            let Some(c) = cams.get(k).filter(|c| c.ok && c.camera == k) else {
                continue;
            };
            let centre = centres[k];
            let (mut j, end) = self.scratch.cam_range[k];
            for (i, f) in c.features.iter().enumerate() {
                let mut point = None;
                if j < end && self.scratch.cur_ref[j] as usize == i {
                    if self.scratch.mask[j] {
                        let old = &self.kf.cams[k][self.scratch.kf_ref[j] as usize];
                        let carried = old.var.is_finite().then(|| {
                            let x_c = pose.rotation * old.point + t_m;
                            let d_k = (old.point - centre).norm().max(1e-9);
                            let d_c = (x_c - centre).norm();
                            let var =
                                old.var * (d_c / d_k).powi(2) + (CARRY_REL_SIGMA * d_c).powi(2);
                            (x_c, var)
                        });
                        let fresh = if pure_rotation || !(scale > 0.0) {
                            None
                        } else {
                            triangulate_metric(
                                pose,
                                scale,
                                &centre,
                                &self.scratch.b_k[j],
                                &self.scratch.b_c[j],
                                self.settings.sigma_rad[k],
                            )
                            .filter(|t| t.angle_rad >= min_angle)
                        };
                        point = match (carried, fresh) {
                            (Some(a), Some(b)) => fuse(&a.0, a.1, &b.x_c, b.depth_var),
                            (Some(a), None) => Some(a),
                            (None, Some(b)) => Some((b.x_c, b.depth_var)),
                            (None, None) => None,
                        };
                        point = point.filter(|(x, var)| {
                            let d = (x - centre).norm();
                            d < MAX_DEPTH_M && var.sqrt() < MAX_REL_SIGMA * d
                        });
                    }
                    j += 1;
                }
                let (p, var) = point.unwrap_or((Vector3::zeros(), f64::INFINITY));
                n_pts += usize::from(var.is_finite());
                self.scratch.next.cams[k].push(KfFeature {
                    id: f.id,
                    bearing: f.bearing_rig,
                    point: p,
                    var,
                });
            }
            n += c.features.len();
        }
        self.scratch.next.timestamp_ns = timestamp_ns;
        self.scratch.next.t_world_rig = self.last_pose;
        self.scratch.next.cov = self.last_cov;
        self.scratch.next.num_features = n;
        self.scratch.next.num_points = n_pts;
        self.scratch.next.gyro = self.gyro_now;
        std::mem::swap(&mut self.kf, &mut self.scratch.next);
        self.stats.keyframes += 1;
        self.kf.ba_id = 0;
        if let Some(b) = self.ba.as_mut() {
            let kf = &self.kf;
            self.kf.ba_id = b.add_keyframe(
                &kf.t_world_rig,
                kf.cams.iter().enumerate().flat_map(|(k, c)| {
                    c.iter()
                        .map(move |f| (k, f.id, &f.bearing, f.var.is_finite().then_some(&f.point)))
                }),
            );
            b.submit();
        }
    }

    /// Motion-only refinement of `(pose, scale)` (K -> c) against the
    /// keyframe's points seen by the inliers (`geometry::ba::refine_pose`);
    /// `None` when disabled, with too few points, or when the result strays
    /// from the epipolar estimate by more than [`MAX_REFINE_SHIFT`].
    fn refine_frame(&mut self, pose: &RelPose, scale: f64) -> Option<(RelPose, f64)> {
        let ba = self.ba.as_ref()?;
        if !ba.config().refine_frames || self.kf.num_points < 2 * MIN_OBSERVATIONS {
            return None;
        }
        let cams = ba.cameras();
        self.scratch.pose_obs.clear();
        for (j, k, f) in inliers_with_points(
            &self.scratch.mask,
            &self.scratch.cam_idx,
            &self.scratch.kf_ref,
            &self.kf,
        ) {
            let Some(px) = cams
                .get(k)
                .and_then(|c| c.pixel_of_bearing(&self.scratch.b_c[j]))
            else {
                continue;
            };
            self.scratch.pose_obs.push(PoseObservation {
                camera: k as u8,
                point: f.point,
                pixel: px,
            });
        }
        let t0 = Isometry3::from_parts(
            Translation3::from(pose.translation * scale),
            UnitQuaternion::from_rotation_matrix(&pose.rotation),
        );
        let r = refine_pose(cams, &t0, &self.scratch.pose_obs, &ba.config().options())?;
        let t = r.t_rig_ref.translation.vector;
        let s = t.norm();
        if !(s > 1e-6) || !((t - t0.translation.vector).norm() <= MAX_REFINE_SHIFT * scale + 0.02) {
            return None;
        }
        Some((
            RelPose {
                rotation: r.t_rig_ref.rotation.to_rotation_matrix(),
                translation: t / s,
            },
            s,
        ))
    }

    /// Applies a landed bundle-adjustment result (`bundle` module doc): the
    /// correction of the current keyframe and the last pose, and the
    /// adjusted points into the keyframe's structure.
    fn poll_ba(&mut self) {
        let Some(b) = self.ba.as_mut() else {
            return;
        };
        let Some(job) = b.poll() else {
            return;
        };
        let Some(c) = b.apply(job) else {
            return;
        };
        let st = b.stats();
        tracing::debug!(
            offset_scale = st.offset_scale,
            rms_before_px = st.last.initial_rms_px,
            rms_after_px = st.last.final_rms_px,
            iterations = st.last.iterations,
            outliers = st.last.outliers,
            points = st.last.points,
            correction_m = st.last_correction_m,
            solve_ms = st.last_solve_ms,
            observations = st.last.observations,
            "bundle adjustment applied"
        );
        if b.config().estimate_offset_scale {
            let w = WindowScale {
                units_per_m: st.offset_scale,
                sigma_rel: st.offset_scale_sigma,
                rotation_deg: st.rotation_spread_deg,
            };
            let outcome = self.metric.observe(&w, &self.last_pose.translation.vector);
            tracing::debug!(
                units_per_m = w.units_per_m,
                sigma_pct = 100.0 * w.sigma_rel,
                rotation_deg = w.rotation_deg,
                ?outcome,
                fused_units_per_m = self.metric.units_per_m(),
                "offset scale window"
            );
        }
        if !self.state.has_keyframe() {
            return;
        }
        let Some(t_world_kf) = c.keyframe_pose(self.kf.ba_id, &self.kf.t_world_rig) else {
            return;
        };
        self.kf.t_world_rig = t_world_kf;
        self.last_pose = c.c_world * self.last_pose;
        if b.config().update_structure {
            let inv = self.kf.t_world_rig.inverse();
            for (k, cam) in self.kf.cams.iter_mut().enumerate() {
                for f in cam.iter_mut().filter(|f| f.var.is_finite()) {
                    if let Some(x) = b.adjusted_point(k, f.id, c.seq) {
                        f.point = (inv * Point3::from(x)).coords;
                    }
                }
            }
        }
    }

    /// Camera centres in the rig frame in trajectory units: the metric
    /// centres times the bundle adjustment's offset scale (1 without it;
    /// `bundle` module doc, "Offset scale").
    fn centres(&self) -> [Vector3<f64>; MAX_CAMERAS] {
        let s = self.ba.as_ref().map_or(1.0, |b| b.offset_scale());
        std::array::from_fn(|k| {
            self.settings
                .metric_centres
                .get(k)
                .map_or(Vector3::zeros(), |c| c * s)
        })
    }

    /// Points of the current keyframe (for diagnostics and tests).
    pub fn keyframe_points(&self) -> usize {
        self.kf.num_points
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::eval::{ate, path_length};
    use crate::sim::sources::PointFeatureScene;

    fn run(
        scene: &mut PointFeatureScene,
        odo: &mut Odometry,
        frames: usize,
    ) -> (Vec<Isometry3<f64>>, Vec<Isometry3<f64>>, Vec<PoseEstimate>) {
        let mut est = Vec::new();
        let mut gt = Vec::new();
        let mut out = Vec::new();
        let mut cams = scene.new_buffers();
        for n in 0..frames {
            let (ts, t_gt) = scene.frame(n, &mut cams);
            let p = odo.process(n as u64, ts, &cams);
            est.push(p.t_world_rig);
            gt.push(t_gt);
            out.push(p);
        }
        (est, gt, out)
    }

    #[test]
    fn curved_flight_matches_ground_truth() {
        let rig = Rig::builtin_uav();
        let opts = PipelineOptions::default();
        let mut scene = PointFeatureScene::curved(&rig, 0.3, 7);
        let mut odo = Odometry::new(&opts, &rig);
        let (est, gt, out) = run(&mut scene, &mut odo, 240);
        let a = ate(&est, &gt).unwrap();
        let len = path_length(&gt);
        eprintln!(
            "curved: ATE {:.4} m over {:.2} m ({:.3} %), scale {:.4}, kfs {}, stats {:?}",
            a.rmse_m,
            len,
            100.0 * a.rmse_m / len,
            a.scale,
            odo.stats().keyframes,
            odo.stats()
        );
        assert!(len > 6.0, "{len}");
        assert!(
            100.0 * a.rmse_m / len < 0.5,
            "ATE {} m over {len} m",
            a.rmse_m
        );
        assert_eq!(odo.stats().resets, 0);
        assert!(out
            .iter()
            .skip(1)
            .all(|p| p.status.contains(PoseStatus::OK)));
        assert!(out
            .iter()
            .all(|p| p.covariance.iter().all(|v| v.is_finite())));
        assert!(odo.stats().keyframes > 5);
    }

    #[test]
    fn bundle_adjustment_lowers_the_ate_and_keeps_the_reset_counter() {
        let rig = Rig::builtin_uav();
        // With the adjusted points in the structure (`update_structure`):
        // on this point scene that is what lowers the error (0.0096 ->
        // 0.0076 m); the default (refinement against the unadjusted
        // structure) is checked not to diverge below.
        let mut with = PipelineOptions::default();
        with.estimator.ba.enabled = true;
        with.estimator.ba.update_structure = true;
        let mut without = with.clone();
        without.estimator.ba.enabled = false;
        let mut default = PipelineOptions::default();
        default.estimator.ba.enabled = true;
        let mut res = Vec::new();
        for opts in [&without, &with, &default] {
            let mut scene = PointFeatureScene::curved(&rig, 0.5, 11);
            let mut odo = Odometry::new(opts, &rig);
            let (est, gt, out) = run(&mut scene, &mut odo, 240);
            let a = ate(&est, &gt).unwrap();
            assert!(out.iter().all(|p| p.reset_counter == 0));
            // No jump: consecutive poses stay within the flight's speed
            // plus a correction (a few centimetres).
            let steps: Vec<f64> = est
                .windows(2)
                .map(|w| (w[1].translation.vector - w[0].translation.vector).norm())
                .collect();
            let mut sorted = steps.clone();
            sorted.sort_by(f64::total_cmp);
            let median = sorted[sorted.len() / 2];
            eprintln!("median step {median}, max {:?}", sorted.last());
            for (i, d) in steps.iter().enumerate().skip(20) {
                assert!(*d < 3.0 * median, "{i}: {d} vs median {median}");
            }
            res.push((a.rmse_m, odo.ba_stats(), odo.stats()));
        }
        eprintln!(
            "curved, 0.5 px: without BA {:?}\nwith BA {:?}",
            res[0], res[1]
        );
        let ba = res[1].1.unwrap();
        assert!(ba.applied > 5, "{ba:?}");
        assert!(res[1].2.refined > 100, "{:?}", res[1].2);
        assert!(res[1].0 < 0.9 * res[0].0, "{} vs {}", res[1].0, res[0].0);
        assert!(res[2].0 < 1.5 * res[0].0, "{} vs {}", res[2].0, res[0].0);
    }

    #[test]
    fn scale_does_not_drift_on_a_straight_flight() {
        let rig = Rig::builtin_uav();
        let opts = PipelineOptions::default();
        let mut scene = PointFeatureScene::straight(&rig, 0.3, 8);
        let mut odo = Odometry::new(&opts, &rig);
        let (est, gt, _) = run(&mut scene, &mut odo, 240);
        // Speed (m per frame) in the first and last thirds, relative to GT.
        let ratio = |a: usize, b: usize| {
            let de = (est[b].translation.vector - est[a].translation.vector).norm();
            let dg = (gt[b].translation.vector - gt[a].translation.vector).norm();
            de / dg
        };
        let early = ratio(40, 100);
        let late = ratio(170, 230);
        eprintln!(
            "straight: early {early:.4} late {late:.4}, stats {:?}",
            odo.stats()
        );
        assert!(
            (late / early - 1.0).abs() < 0.02,
            "early {early} late {late}"
        );
    }

    #[test]
    fn no_features_fail_then_reset_without_panic() {
        let rig = Rig::builtin_uav();
        let mut opts = PipelineOptions::default();
        opts.odometry.max_failures = 3;
        let mut scene = PointFeatureScene::straight(&rig, 0.3, 9);
        let mut odo = Odometry::new(&opts, &rig);
        let mut cams = scene.new_buffers();
        for n in 0..20 {
            let (ts, _) = scene.frame(n, &mut cams);
            let p = odo.process(n as u64, ts, &cams);
            assert!(p.status.contains(PoseStatus::OK), "{n}: {:?}", p.status);
        }
        let before = odo.last_pose;
        // Blackout: every camera empty.
        for c in cams.iter_mut() {
            c.features.clear();
        }
        let mut resets = Vec::new();
        for n in 20..30 {
            let p = odo.process(n, n * 33_333_333, &cams);
            assert!(p.status.contains(PoseStatus::LOST));
            assert_eq!(p.t_world_rig, before);
            assert!(p.covariance.iter().all(|v| v.is_finite()));
            resets.push(p.reset_counter);
        }
        // One reset, not one per lost frame set.
        assert_eq!(resets.last(), Some(&1), "{resets:?}");
        // Features return: a new trajectory starts at the held pose.
        let (ts, _) = scene.frame(40, &mut cams);
        let p = odo.process(40, ts, &cams);
        assert!(p
            .status
            .contains(PoseStatus::OK | PoseStatus::SCALE_UNOBSERVED));
        assert_eq!(p.t_world_rig, before);
        assert_eq!(p.reset_counter, 1);
        for n in 41..60 {
            let (ts, _) = scene.frame(n, &mut cams);
            let p = odo.process(n as u64, ts, &cams);
            assert!(p.status.contains(PoseStatus::OK), "{n}: {:?}", p.status);
        }
    }

    #[test]
    fn the_state_goes_lost_then_initialising_then_tracking() {
        let rig = Rig::builtin_uav();
        let mut opts = PipelineOptions::default();
        opts.odometry.max_failures = 3;
        let mut scene = PointFeatureScene::straight(&rig, 0.3, 9);
        let mut odo = Odometry::new(&opts, &rig);
        assert_eq!(odo.state, State::Initialising);
        let mut cams = scene.new_buffers();
        for n in 0..20 {
            let (ts, _) = scene.frame(n, &mut cams);
            odo.process(n as u64, ts, &cams);
            assert!(matches!(odo.state, State::Tracking { .. }), "{n}");
        }
        let scale_known = odo.state.scale_known();
        for c in cams.iter_mut() {
            c.features.clear();
        }
        for (n, failures) in [(20, 1), (21, 2)] {
            odo.process(n, n * 33_333_333, &cams);
            assert_eq!(
                odo.state,
                State::Lost {
                    scale_known,
                    failures
                }
            );
        }
        // The third failure in a row (max_failures) drops the keyframe;
        // without features nothing starts and nothing counts as a failure.
        odo.process(22, 22 * 33_333_333, &cams);
        assert_eq!(odo.state, State::Initialising);
        odo.process(23, 23 * 33_333_333, &cams);
        assert_eq!(odo.state, State::Initialising);
        assert_eq!(odo.stats().failures, 3);
        assert_eq!(odo.stats().resets, 1);
        let (ts, _) = scene.frame(40, &mut cams);
        odo.process(40, ts, &cams);
        assert_eq!(odo.state, State::Tracking { scale_known: false });
        for n in 41..60 {
            let (ts, _) = scene.frame(n, &mut cams);
            odo.process(n as u64, ts, &cams);
            assert!(matches!(odo.state, State::Tracking { .. }), "{n}");
        }
    }

    #[test]
    fn a_missing_camera_degrades() {
        let rig = Rig::builtin_uav();
        let opts = PipelineOptions::default();
        let mut scene = PointFeatureScene::straight(&rig, 0.3, 10);
        let mut odo = Odometry::new(&opts, &rig);
        let mut cams = scene.new_buffers();
        for n in 0..30 {
            let (ts, _) = scene.frame(n, &mut cams);
            if n == 20 {
                cams[1].clear();
            }
            let p = odo.process(n as u64, ts, &cams);
            assert!(p.status.contains(PoseStatus::OK), "{n}: {:?}", p.status);
            if n == 20 {
                assert!(p.status.contains(PoseStatus::DEGRADED));
                assert_eq!(p.cameras_used, 2);
            } else if (1..20).contains(&n) {
                assert_eq!(p.cameras_used, 3, "{n}");
            }
        }
    }
}
