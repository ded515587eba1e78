//! Sliding-window bundle adjustment on the multi-camera rig (paper Sec.
//! IV-C), and the motion-only (pose-only) refinement of one frame set
//! against known points.
//!
//! # Frames and cost
//! A window holds rig poses `T_world_rig_p` (keyframes) and world points
//! `X_l`. Internally a pose is kept as its inverse `(R_p, t_p) = T_rig_world`,
//! so that the paper's cost reads directly: an observation `o` of point `l`
//! by camera `k` of pose `p` at pixel `x_o` costs
//! ```text
//! X_rig = R_p X_l + t_p
//! p_cam = r_cam_rig_k X_rig + t_cam_rig_k     (r_cam_rig = r_rig_cam^T,
//!                                               t_cam_rig = -r_cam_rig t_rig_cam)
//! e_o   = pi_k(p_cam) - x_o                    (pixels, 2-vector)
//! C     = sum_o rho(|e_o|^2)
//! ```
//! through the camera's intrinsics and distortion (`pi_k` =
//! [`CameraModel::project_with_jacobian`], analytic). `rho` (the shared
//! `robust_loss`, scale `delta = loss_scale_px`) is Huber
//! (`e^2` below `delta`, `2 delta |e| - delta^2` above) or Cauchy
//! (`delta^2 ln(1 + e^2 / delta^2)`), minimised by iteratively reweighted
//! least squares (weight `rho' = 1` / `delta / |e|`, resp.
//! `1 / (1 + e^2 / delta^2)`).
//!
//! # Jacobians
//! A pose is perturbed on the left, `T_rig_world <- Exp(dw, dv) T_rig_world`,
//! i.e. `X_rig <- Exp(dw) X_rig + dv`; with `A = J_pi r_cam_rig` (2x3):
//! ```text
//! d e / d(dw, dv) = A [ -[X_rig]_x  I ]        (2x6)
//! d e / d X_l     = A R_p                      (2x3)
//! ```
//! (checked against central differences in the tests).
//!
//! # Levenberg-Marquardt with the Schur complement
//! The normal equations `[U W; W^T V] [dp; dl] = -[g_p; g_l]` have a
//! block-diagonal `V` (one 3x3 block per point). Each point is eliminated:
//! ```text
//! S   = U - sum_l W_l V_l^-1 W_l^T       (dense, 6 n_free square)
//! S dp = -g_p + sum_l W_l V_l^-1 g_l
//! dl  = V_l^-1 (-g_l - W_l^T dp)
//! ```
//! solved with nalgebra's Cholesky. Damping is Marquardt's
//! (`diag *= 1 + lambda`, plus a tiny absolute floor so a point at
//! infinity, whose depth the residuals do not see, keeps an invertible
//! block). The iterations are the shared Levenberg-Marquardt engine's
//! (`lm`): a step is kept only if it lowers the robust cost, else `lambda`
//! grows tenfold; non-finite steps are rejected the same way.
//!
//! # Gauge
//! Seven degrees of freedom (a similarity) are unobservable. The oldest pose
//! is held fixed (6), and so is the second-oldest (its distance from the
//! oldest fixes the scale, which ties the window's scale to the trajectory
//! already published); `fixed_poses` in [`BaOptions`], at least 2.
//!
//! # Offset scale
//! The poses and points are in the trajectory's length unit, which the
//! monocular start fixes arbitrarily (`estimator.initial_baseline_m`), while
//! the camera offsets `t_cam_rig` are known in metres. With
//! `estimate_offset_scale` the window also solves for one factor `s` on all
//! of them, `p_cam = r_cam_rig X_rig + s t_cam_rig`, with
//! `d e / d s = J_pi t_cam_rig` (2x1): one more unknown after the free poses
//! in the reduced camera system (`U_ss`, `U_ps` and `W_sl` blocks, eliminated
//! with the points like the poses). The non-central rig makes it observable
//! whenever the rig rotates; a central rig (all offsets zero) leaves it at 1.
//! It is a ratio of units, not a degree of freedom of the gauge: the gauge
//! still fixes the window's unit.
//!
//! # Outliers
//! After the solve every observation with a reprojection error above
//! `outlier_px` is dropped and a few more iterations run without it. Points
//! with fewer than two observations (after rejection) are left untouched.
//!
//! # Why hand-written
//! No Rust sparse-BA crate is both maintained and fast enough at this size
//! (tens of poses, hundreds of points, solved every keyframe on a small
//! onboard CPU): the general sparse solvers factor the full system, and the
//! rest are bindings to C++ libraries. The Schur structure above is a few
//! hundred lines and needs nothing but nalgebra. The solver keeps its buffers
//! between calls (no allocation once they have grown).

use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix2x3, Matrix3, Matrix6, Matrix6x3, Rotation3, Translation3,
    UnitQuaternion, Vector2, Vector3, Vector6,
};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::camera::CameraModel;
use crate::geometry::lm::{
    self, LmProblem, LmSettings, LmStop, NonFiniteStep, StepSolve, StepTrial,
};
use crate::geometry::rig::Rig;
pub use crate::geometry::robust_loss::LossKind;
use crate::geometry::robust_loss::RobustLoss;

/// One camera of the rig as the cost needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaCamera {
    pub model: CameraModel,
    /// `r_cam_rig = r_rig_cam^T`.
    pub r_cam_rig: Rotation3<f64>,
    /// `t_cam_rig = -r_cam_rig t_rig_cam`.
    pub t_cam_rig: Vector3<f64>,
}

impl BaCamera {
    /// The rig's cameras.
    pub fn from_rig(rig: &Rig) -> Vec<BaCamera> {
        rig.cameras
            .iter()
            .map(|c| {
                let r_cam_rig = c.r_rig_cam.inverse();
                BaCamera {
                    model: c.model,
                    r_cam_rig,
                    t_cam_rig: -(r_cam_rig * c.t_rig_cam),
                }
            })
            .collect()
    }

    /// Pixel of a rig-frame bearing (which starts at this camera's centre):
    /// the image measurement the bearing was made from.
    pub fn pixel_of_bearing(&self, bearing_rig: &Vector3<f64>) -> Option<Vector2<f64>> {
        self.model.project(&(self.r_cam_rig * bearing_rig))
    }

    /// Pixel and `d pixel / d X_rig` of a rig-frame point.
    fn project_rig(&self, x_rig: &Vector3<f64>) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
        self.project_scaled(x_rig, 1.0).map(|(px, a, _)| (px, a))
    }

    /// Pixel, `d pixel / d X_rig` and `d pixel / d s` of a rig-frame point
    /// with the camera offset scaled by `s`: `p_cam = r_cam_rig X_rig + s t_cam_rig`.
    fn project_scaled(
        &self,
        x_rig: &Vector3<f64>,
        s: f64,
    ) -> Option<(Vector2<f64>, Matrix2x3<f64>, Vector2<f64>)> {
        let p_cam = self.r_cam_rig * x_rig + self.t_cam_rig * s;
        let (px, j) = self.model.project_with_jacobian(&p_cam)?;
        Some((px, j * self.r_cam_rig.matrix(), j * self.t_cam_rig))
    }
}

/// Solver settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaOptions {
    /// LM iterations (accepted or not) of the main solve.
    pub iterations: u32,
    /// Robust loss and its scale, pixels.
    pub loss: LossKind,
    pub loss_scale_px: f64,
    /// Observations above this reprojection error are dropped after the
    /// solve, pixels.
    pub outlier_px: f64,
    /// Oldest poses held fixed (gauge and scale), at least 2.
    pub fixed_poses: usize,
    /// Hold only the distance of the last of the `fixed_poses` from the
    /// oldest one (the scale), not its rotation and direction.
    pub distance_gauge: bool,
    /// Also estimate one factor `s` on all camera offsets (`t_cam_rig`):
    /// the ratio between the window's length unit and the unit the offsets
    /// are given in (module doc, "Offset scale").
    pub estimate_offset_scale: bool,
}

impl Default for BaOptions {
    fn default() -> Self {
        Self {
            iterations: 10,
            loss: LossKind::Huber,
            loss_scale_px: 1.0,
            outlier_px: 3.0,
            fixed_poses: 2,
            distance_gauge: true,
            estimate_offset_scale: false,
        }
    }
}

/// One image observation of a window point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaObservation {
    /// Index into [`BaProblem::poses`].
    pub pose: u32,
    /// Index into [`BaProblem::points`].
    pub point: u32,
    /// Camera of the rig.
    pub camera: u8,
    /// Measured pixel.
    pub pixel: Vector2<f64>,
    /// Still used (false once rejected as an outlier).
    pub inlier: bool,
}

/// A window: poses oldest first, points, observations. The solve updates
/// `poses`, `points` and the `inlier` flags in place.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BaProblem {
    pub poses: Vec<Isometry3<f64>>,
    pub points: Vec<Vector3<f64>>,
    pub observations: Vec<BaObservation>,
}

impl BaProblem {
    pub fn clear(&mut self) {
        self.poses.clear();
        self.points.clear();
        self.observations.clear();
    }
}

/// What a solve did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BaReport {
    /// RMS reprojection error over the observations used, before and after,
    /// pixels (the same observation set: the final inliers).
    pub initial_rms_px: f64,
    pub final_rms_px: f64,
    /// Accepted LM steps.
    pub iterations: u32,
    /// Observations rejected as outliers.
    pub outliers: usize,
    /// Points that took part (at least two observations).
    pub points: usize,
    /// Observations that took part.
    pub observations: usize,
    /// False when nothing could be optimised (too few poses or points).
    pub solved: bool,
    /// The factor on the camera offsets that fits the window best (1 unless
    /// `estimate_offset_scale`): the offsets in window units are
    /// `offset_scale * t_cam_rig`.
    pub offset_scale: f64,
    /// Standard deviation of `offset_scale` (infinite when the window cannot
    /// tell; 0 without `estimate_offset_scale`). It shrinks with the window's
    /// rotation: the lever arms `(R - I) t_cam_rig` carry the metre.
    pub offset_scale_sigma: f64,
}

/// The bundle adjuster's reusable state (see module doc).
#[derive(Debug, Default)]
pub struct BundleAdjuster {
    opts: BaOptions,
    r: Vec<Rotation3<f64>>,
    t: Vec<Vector3<f64>>,
    x: Vec<Vector3<f64>>,
    r_try: Vec<Rotation3<f64>>,
    t_try: Vec<Vector3<f64>>,
    x_try: Vec<Vector3<f64>>,
    /// Per point: observations in use.
    n_obs: Vec<u32>,
    /// Observations grouped by point (CSR).
    start: Vec<u32>,
    order: Vec<u32>,
    fill: Vec<u32>,
    u: Vec<Matrix6<f64>>,
    g_p: Vec<Vector6<f64>>,
    v: Vec<Matrix3<f64>>,
    g_l: Vec<Vector3<f64>>,
    w: Vec<Matrix6x3<f64>>,
    used: Vec<bool>,
    v_inv: Vec<Matrix3<f64>>,
    y: Vec<Matrix6x3<f64>>,
    s: DMatrix<f64>,
    rhs: DVector<f64>,
    /// Offset scale (current, trial) and its normal-equation blocks:
    /// `U_ss`, `g_s`, `U_ps` per pose, `W_sl` per point.
    scale: f64,
    scale_try: f64,
    u_ss: f64,
    g_s: f64,
    u_ps: Vec<Vector6<f64>>,
    w_sl: Vec<Vector3<f64>>,
}

/// Absolute damping floor (relative to the block's trace).
const DAMPING_FLOOR: f64 = 1e-9;

impl BundleAdjuster {
    pub fn new(opts: BaOptions) -> Self {
        Self {
            opts,
            ..Self::default()
        }
    }

    pub fn options(&self) -> &BaOptions {
        &self.opts
    }

    /// Solves the window in place (module doc). Degenerate input (one pose,
    /// no point seen twice, non-finite values) leaves it unchanged and
    /// reports `solved: false`; it never panics.
    pub fn solve(&mut self, cams: &[BaCamera], problem: &mut BaProblem) -> BaReport {
        let n_poses = problem.poses.len();
        let fixed = self.opts.fixed_poses.max(2);
        let mut report = BaReport {
            offset_scale: 1.0,
            ..BaReport::default()
        };
        self.scale = 1.0;
        let finite_pose = |p: &Isometry3<f64>| {
            p.translation.vector.iter().all(|v| v.is_finite())
                && p.rotation.coords.iter().all(|v| v.is_finite())
        };
        if n_poses <= fixed || !problem.poses.iter().all(finite_pose) || problem.points.is_empty() {
            return report;
        }
        for o in problem.observations.iter_mut() {
            let bad = o.pose as usize >= n_poses
                || o.point as usize >= problem.points.len()
                || o.camera as usize >= cams.len()
                || !(o.pixel.x.is_finite() && o.pixel.y.is_finite())
                || !problem.points[o.point as usize]
                    .iter()
                    .all(|v| v.is_finite());
            if bad {
                o.inlier = false;
            }
        }
        self.r.clear();
        self.t.clear();
        for p in &problem.poses {
            let inv = p.inverse();
            self.r.push(inv.rotation.to_rotation_matrix());
            self.t.push(inv.translation.vector);
        }
        self.x.clear();
        self.x.extend_from_slice(&problem.points);
        self.group(problem);
        // Poses from `first_free` on move; `fixed - 1` keeps its distance
        // from pose 0 with the distance gauge.
        let first_free = if self.opts.distance_gauge {
            fixed - 1
        } else {
            fixed
        };
        if !self.enough(fixed, n_poses) {
            return report;
        }
        let iterations = self.opts.iterations;
        report.iterations = self.lm(cams, problem, first_free, iterations);
        // Outlier rejection, then a short re-solve without them.
        let limit2 = self.opts.outlier_px * self.opts.outlier_px;
        let mut rejected = 0usize;
        for o in problem.observations.iter_mut().filter(|o| o.inlier) {
            let e2 = self.error2(cams, o).unwrap_or(f64::INFINITY);
            if !(e2 <= limit2) {
                o.inlier = false;
                rejected += 1;
            }
        }
        if rejected > 0 {
            self.group(problem);
            if self.enough(fixed, n_poses) {
                report.iterations += self.lm(cams, problem, first_free, iterations.div_ceil(2));
            }
        }
        report.outliers = rejected;
        // Final statistics over the final inliers, before and after.
        let (mut e0, mut e1, mut n) = (0.0, 0.0, 0usize);
        for o in problem.observations.iter().filter(|o| o.inlier) {
            if self.n_obs[o.point as usize] < 2 {
                continue;
            }
            let Some(after) = self.error2(cams, o) else {
                continue;
            };
            let before = reprojection_error2(
                cams,
                &problem.poses[o.pose as usize],
                &problem.points[o.point as usize],
                o,
            )
            .unwrap_or(after);
            e0 += before;
            e1 += after;
            n += 1;
        }
        report.observations = n;
        report.points = self.n_obs.iter().filter(|&&c| c >= 2).count();
        if n > 0 {
            report.initial_rms_px = (e0 / n as f64).sqrt();
            report.final_rms_px = (e1 / n as f64).sqrt();
        }
        // Write back.
        for (p, (r, t)) in problem
            .poses
            .iter_mut()
            .zip(self.r.iter().zip(&self.t))
            .skip(first_free)
        {
            let inv = Isometry3::from_parts(
                Translation3::from(*t),
                UnitQuaternion::from_rotation_matrix(r),
            );
            *p = inv.inverse();
        }
        for (l, x) in problem.points.iter_mut().enumerate() {
            if self.n_obs[l] >= 2 {
                *x = self.x[l];
            }
        }
        report.offset_scale = self.scale;
        if self.opts.estimate_offset_scale {
            report.offset_scale_sigma = self.offset_scale_sigma(
                cams,
                problem,
                first_free,
                report.observations,
                report.points,
                report.final_rms_px,
            );
        }
        report.solved = true;
        report
    }

    /// Groups the inlier observations by point; counts them per point.
    fn group(&mut self, problem: &BaProblem) {
        let n_pts = problem.points.len();
        self.n_obs.clear();
        self.n_obs.resize(n_pts, 0);
        for o in problem.observations.iter().filter(|o| o.inlier) {
            self.n_obs[o.point as usize] += 1;
        }
        self.start.clear();
        self.start.resize(n_pts + 1, 0);
        for l in 0..n_pts {
            self.start[l + 1] = self.start[l] + self.n_obs[l];
        }
        self.order.clear();
        self.order.resize(self.start[n_pts] as usize, 0);
        self.fill.clear();
        self.fill.extend_from_slice(&self.start[..n_pts]);
        for (i, o) in problem.observations.iter().enumerate() {
            if o.inlier {
                let l = o.point as usize;
                self.order[self.fill[l] as usize] = i as u32;
                self.fill[l] += 1;
            }
        }
    }

    /// At least one free pose observes a point that has two observations.
    fn enough(&self, fixed: usize, n_poses: usize) -> bool {
        n_poses > fixed && self.n_obs.iter().filter(|&&c| c >= 2).count() >= 3
    }

    /// Squared reprojection error of `o` at the solver's current values.
    fn error2(&self, cams: &[BaCamera], o: &BaObservation) -> Option<f64> {
        let p = o.pose as usize;
        let x_rig = self.r[p] * self.x[o.point as usize] + self.t[p];
        let (px, _, _) = cams[o.camera as usize].project_scaled(&x_rig, self.scale)?;
        Some((px - o.pixel).norm_squared())
    }

    /// Robust cost at the trial values (`None`: some point left the images'
    /// valid range, a worse step).
    fn cost_try(&self, cams: &[BaCamera], problem: &BaProblem) -> f64 {
        let loss: RobustLoss = self.opts.loss.with_scale(self.opts.loss_scale_px);
        let mut c = 0.0;
        for o in problem.observations.iter().filter(|o| o.inlier) {
            if self.n_obs[o.point as usize] < 2 {
                continue;
            }
            let p = o.pose as usize;
            let x_rig = self.r_try[p] * self.x_try[o.point as usize] + self.t_try[p];
            let cam = &cams[o.camera as usize];
            let p_cam = cam.r_cam_rig * x_rig + cam.t_cam_rig * self.scale_try;
            match cam.model.project(&p_cam) {
                Some(px) => c += loss.evaluate((px - o.pixel).norm_squared()).0,
                None => c += loss.evaluate(1e6).0,
            }
        }
        c
    }

    /// Builds the normal equations at the current values; returns the cost.
    fn linearise(&mut self, cams: &[BaCamera], problem: &BaProblem) -> f64 {
        let n_poses = self.r.len();
        let n_pts = self.x.len();
        let loss: RobustLoss = self.opts.loss.with_scale(self.opts.loss_scale_px);
        self.u.clear();
        self.u.resize(n_poses, Matrix6::zeros());
        self.g_p.clear();
        self.g_p.resize(n_poses, Vector6::zeros());
        self.v.clear();
        self.v.resize(n_pts, Matrix3::zeros());
        self.g_l.clear();
        self.g_l.resize(n_pts, Vector3::zeros());
        self.w.clear();
        self.w
            .resize(problem.observations.len(), Matrix6x3::zeros());
        self.used.clear();
        self.used.resize(problem.observations.len(), false);
        self.u_ss = 0.0;
        self.g_s = 0.0;
        self.u_ps.clear();
        self.u_ps.resize(n_poses, Vector6::zeros());
        self.w_sl.clear();
        self.w_sl.resize(n_pts, Vector3::zeros());
        let mut cost = 0.0;
        for (i, o) in problem.observations.iter().enumerate() {
            let l = o.point as usize;
            if !o.inlier || self.n_obs[l] < 2 {
                continue;
            }
            let p = o.pose as usize;
            let x_rig = self.r[p] * self.x[l] + self.t[p];
            let Some((px, a, js)) = cams[o.camera as usize].project_scaled(&x_rig, self.scale)
            else {
                cost += loss.evaluate(1e6).0;
                continue;
            };
            let e = px - o.pixel;
            let (rho, wt) = loss.evaluate(e.norm_squared());
            cost += rho;
            let mut jp = nalgebra::Matrix2x6::zeros();
            let skew = -x_rig.cross_matrix();
            jp.fixed_view_mut::<2, 3>(0, 0).copy_from(&(a * skew));
            jp.fixed_view_mut::<2, 3>(0, 3).copy_from(&a);
            let jl = a * self.r[p].matrix();
            self.u[p] += jp.transpose() * jp * wt;
            self.g_p[p] += jp.transpose() * e * wt;
            self.v[l] += jl.transpose() * jl * wt;
            self.g_l[l] += jl.transpose() * e * wt;
            self.w[i] = jp.transpose() * jl * wt;
            self.used[i] = true;
            if self.opts.estimate_offset_scale {
                self.u_ss += js.dot(&js) * wt;
                self.g_s += js.dot(&e) * wt;
                self.u_ps[p] += jp.transpose() * js * wt;
                self.w_sl[l] += jl.transpose() * js * wt;
            }
        }
        cost
    }

    /// LM iterations (the `lm` engine, [`WindowLm`]); returns the accepted
    /// steps.
    fn lm(&mut self, cams: &[BaCamera], problem: &BaProblem, fixed: usize, iterations: u32) -> u32 {
        let cost = self.linearise(cams, problem);
        // Distance gauge: pose `fixed` keeps |c_fixed - c_0| (c = -R^T t;
        // the left rotation perturbation keeps c, so only dv moves it:
        // dc = -R^T dv). A stiff penalty on the radial part of dv keeps the
        // system regular, a projection after each step keeps it exact.
        let gauge = self.gauge(fixed);
        let mut window = WindowLm {
            ba: self,
            cams,
            problem,
            fixed,
            gauge,
            cost,
            dp: DVector::zeros(0),
        };
        let settings = LmSettings {
            max_tries: iterations,
            initial_lambda: 1e-4,
            min_lambda: 1e-9,
            max_lambda: 1e8,
            stop_on_singular: false,
            non_finite: NonFiniteStep::Reject,
        };
        lm::minimize(&mut window, &settings).accepted
    }

    /// The reduced camera system `S dp = rhs` (module doc) at the current
    /// linearisation, with Marquardt damping `lambda` and the distance
    /// gauge's penalty on pose `fixed`; poses before `fixed` are held.
    fn reduce(
        &mut self,
        problem: &BaProblem,
        fixed: usize,
        lambda: f64,
        gauge: Option<(Vector3<f64>, f64)>,
    ) {
        let n_poses = self.r.len();
        let ks = 6 * (n_poses - fixed);
        let est_s = self.opts.estimate_offset_scale;
        let dim = ks + usize::from(est_s);
        let centre = |r: &Rotation3<f64>, t: &Vector3<f64>| -(r.inverse() * t);
        if self.s.nrows() != dim {
            self.s = DMatrix::zeros(dim, dim);
            self.rhs = DVector::zeros(dim);
        }
        self.s.fill(0.0);
        self.rhs.fill(0.0);
        for p in fixed..n_poses {
            let b = 6 * (p - fixed);
            let mut u = self.u[p];
            let floor = DAMPING_FLOOR * u.trace().max(1.0);
            for d in 0..6 {
                u[(d, d)] += lambda * u[(d, d)] + floor;
            }
            if let (Some((c0, dist)), true) = (gauge, p == fixed) {
                if dist > 1e-9 {
                    let d = self.r[p] * (centre(&self.r[p], &self.t[p]) - c0) / dist;
                    let stiff = 1e8 * u.trace().max(1.0);
                    let mut vv = u.fixed_view_mut::<3, 3>(3, 3);
                    vv += d * d.transpose() * stiff;
                }
            }
            self.s.fixed_view_mut::<6, 6>(b, b).copy_from(&u);
            let g = -self.g_p[p];
            self.rhs.fixed_rows_mut::<6>(b).copy_from(&g);
            if est_s {
                self.s
                    .fixed_view_mut::<6, 1>(b, ks)
                    .copy_from(&self.u_ps[p]);
                self.s
                    .fixed_view_mut::<1, 6>(ks, b)
                    .copy_from(&self.u_ps[p].transpose());
            }
        }
        if est_s {
            let floor = DAMPING_FLOOR * self.u_ss.max(1.0);
            self.s[(ks, ks)] = self.u_ss * (1.0 + lambda) + floor;
            self.rhs[ks] = -self.g_s;
        }
        self.v_inv.clear();
        self.v_inv.resize(self.x.len(), Matrix3::zeros());
        self.y.clear();
        self.y
            .resize(problem.observations.len(), Matrix6x3::zeros());
        for l in 0..self.x.len() {
            if self.n_obs[l] < 2 {
                continue;
            }
            let mut v = self.v[l];
            let floor = DAMPING_FLOOR * v.trace().max(1e-12);
            for d in 0..3 {
                v[(d, d)] += lambda * v[(d, d)] + floor;
            }
            let Some(vi) = v.try_inverse() else {
                continue;
            };
            self.v_inv[l] = vi;
            let (a, b) = (self.start[l] as usize, self.start[l + 1] as usize);
            // The scale's row: S_ss -= W_sl V^-1 W_sl^T, rhs_s += W_sl V^-1 g_l.
            let y_s = (vi * self.w_sl[l]).transpose();
            if est_s {
                self.s[(ks, ks)] -= (y_s * self.w_sl[l])[0];
                self.rhs[ks] += (y_s * self.g_l[l])[0];
            }
            for ii in a..b {
                let i = self.order[ii] as usize;
                let pi = problem.observations[i].pose as usize;
                if !self.used[i] || pi < fixed {
                    continue;
                }
                let y = self.w[i] * vi;
                self.y[i] = y;
                let bi = 6 * (pi - fixed);
                let r = y * self.g_l[l];
                let mut rows = self.rhs.fixed_rows_mut::<6>(bi);
                rows += r;
                if est_s {
                    let c = y * self.w_sl[l];
                    let mut col = self.s.fixed_view_mut::<6, 1>(bi, ks);
                    col -= c;
                    let mut row = self.s.fixed_view_mut::<1, 6>(ks, bi);
                    row -= c.transpose();
                }
                for jj in a..b {
                    let j = self.order[jj] as usize;
                    let pj = problem.observations[j].pose as usize;
                    if !self.used[j] || pj < fixed {
                        continue;
                    }
                    let bj = 6 * (pj - fixed);
                    let m = y * self.w[j].transpose();
                    let mut blk = self.s.fixed_view_mut::<6, 6>(bi, bj);
                    blk -= m;
                }
            }
        }
    }

    /// Distance gauge of pose `fixed` (see [`lm`](Self::lm)): the oldest
    /// centre and the distance it keeps.
    fn gauge(&self, fixed: usize) -> Option<(Vector3<f64>, f64)> {
        let n_poses = self.r.len();
        let centre = |r: &Rotation3<f64>, t: &Vector3<f64>| -(r.inverse() * t);
        (self.opts.distance_gauge && fixed >= 1 && fixed < n_poses).then(|| {
            let c0 = centre(&self.r[0], &self.t[0]);
            let dist = (centre(&self.r[fixed], &self.t[fixed]) - c0).norm();
            (c0, dist)
        })
    }

    /// Standard deviation of the offset-scale factor at the solution
    /// (module doc, "Offset scale"): `sigma0^2 (S^-1)_ss` of the undamped
    /// reduced system, the points eliminated, the gauge kept (it fixes the
    /// window's unit), `sigma0^2 = sum e^2 / (2 n_obs - n_unknowns)`.
    /// Infinite when the window cannot tell (too few residuals, singular).
    fn offset_scale_sigma(
        &mut self,
        cams: &[BaCamera],
        problem: &BaProblem,
        fixed: usize,
        observations: usize,
        points: usize,
        rms_px: f64,
    ) -> f64 {
        self.linearise(cams, problem);
        let gauge = self.gauge(fixed);
        self.reduce(problem, fixed, 0.0, gauge);
        let dim = self.s.nrows();
        let dof = 2.0 * observations as f64 - dim as f64 - 3.0 * points as f64;
        if dim == 0 || !(dof >= 1.0) {
            return f64::INFINITY;
        }
        let sigma0_2 = rms_px * rms_px * 2.0 * observations as f64 / dof;
        let Some(ch) = self.s.clone().cholesky() else {
            return f64::INFINITY;
        };
        let mut e = DVector::zeros(dim);
        e[dim - 1] = 1.0;
        let var = sigma0_2 * ch.solve(&e)[dim - 1];
        if var.is_finite() && var > 0.0 {
            var.sqrt()
        } else {
            f64::INFINITY
        }
    }
}

/// Squared reprojection error of `o` for a pose `t_world_rig` and a world
/// point; `None` when the point cannot be imaged.
pub fn reprojection_error2(
    cams: &[BaCamera],
    t_world_rig: &Isometry3<f64>,
    x_world: &Vector3<f64>,
    o: &BaObservation,
) -> Option<f64> {
    let x_rig = t_world_rig
        .inverse_transform_point(&(*x_world).into())
        .coords;
    let (px, _) = cams.get(o.camera as usize)?.project_rig(&x_rig)?;
    Some((px - o.pixel).norm_squared())
}

/// Camera centre `c = -R^T t` of a pose `(R, t)` (`T_rig_ref`).
fn pose_centre(r: &Rotation3<f64>, t: &Vector3<f64>) -> Vector3<f64> {
    -(r.inverse() * t)
}

/// The window solve as an [`LmProblem`]: the adjuster holds the estimate,
/// its linearisation and the trial buffers; `dp` is the last solved
/// reduced-camera step.
struct WindowLm<'a> {
    ba: &'a mut BundleAdjuster,
    cams: &'a [BaCamera],
    problem: &'a BaProblem,
    fixed: usize,
    gauge: Option<(Vector3<f64>, f64)>,
    /// Robust cost at the current estimate.
    cost: f64,
    dp: DVector<f64>,
}

impl LmProblem for WindowLm<'_> {
    /// The damped reduced camera system (`BundleAdjuster::reduce`, module
    /// doc), by Cholesky.
    fn solve_damped(&mut self, lambda: f64) -> StepSolve {
        let ba = &mut *self.ba;
        ba.reduce(self.problem, self.fixed, lambda, self.gauge);
        let s = std::mem::replace(&mut ba.s, DMatrix::zeros(0, 0));
        let chol = s.clone().cholesky();
        ba.s = s;
        let Some(chol) = chol else {
            return StepSolve::Singular;
        };
        let dp = chol.solve(&ba.rhs);
        if !dp.iter().all(|v| v.is_finite()) {
            return StepSolve::NonFinite;
        }
        self.dp = dp;
        StepSolve::Solved
    }

    /// Back-substitutes the points, applies the step (with the distance
    /// gauge's projection), accepted when the robust cost falls; converged
    /// when the relative decrease is below 1e-8 or the step below 1e-12.
    fn try_step(&mut self) -> StepTrial {
        let ba = &mut *self.ba;
        let (problem, fixed, dp) = (self.problem, self.fixed, &self.dp);
        let n_poses = ba.r.len();
        let n_free = n_poses - fixed;
        // With the offset scale, its unknown is the last one, index `ks`.
        let ks = 6 * n_free;
        let est_s = ba.opts.estimate_offset_scale;
        // Trial values.
        ba.r_try.clone_from(&ba.r);
        ba.t_try.clone_from(&ba.t);
        ba.x_try.clone_from(&ba.x);
        let ds = if est_s { dp[ks] } else { 0.0 };
        ba.scale_try = ba.scale + ds;
        for p in fixed..n_poses {
            let d = dp.fixed_rows::<6>(6 * (p - fixed));
            let rot = Rotation3::new(Vector3::new(d[0], d[1], d[2]));
            ba.r_try[p] = rot * ba.r[p];
            ba.t_try[p] = rot * ba.t[p] + Vector3::new(d[3], d[4], d[5]);
        }
        if let Some((c0, dist)) = self.gauge {
            let p = fixed;
            let c = pose_centre(&ba.r_try[p], &ba.t_try[p]) - c0;
            let n = c.norm();
            if dist > 1e-9 && n > 1e-9 {
                let c = c0 + c * (dist / n);
                ba.t_try[p] = -(ba.r_try[p] * c);
            }
        }
        // A factor on lengths stays positive.
        let mut step_ok = ba.scale_try > 0.0;
        for l in 0..ba.x.len() {
            if ba.n_obs[l] < 2 {
                continue;
            }
            let mut rhs = -ba.g_l[l] - ba.w_sl[l] * ds;
            let (a, b) = (ba.start[l] as usize, ba.start[l + 1] as usize);
            for ii in a..b {
                let i = ba.order[ii] as usize;
                let pi = problem.observations[i].pose as usize;
                if !ba.used[i] || pi < fixed {
                    continue;
                }
                let d = dp.fixed_rows::<6>(6 * (pi - fixed));
                rhs -= ba.w[i].transpose() * d;
            }
            let dl = ba.v_inv[l] * rhs;
            if !dl.iter().all(|v| v.is_finite()) {
                step_ok = false;
                break;
            }
            ba.x_try[l] = ba.x[l] + dl;
        }
        let new_cost = if step_ok {
            ba.cost_try(self.cams, problem)
        } else {
            f64::INFINITY
        };
        if !(new_cost < self.cost) {
            return StepTrial::Rejected;
        }
        std::mem::swap(&mut ba.r, &mut ba.r_try);
        std::mem::swap(&mut ba.t, &mut ba.t_try);
        std::mem::swap(&mut ba.x, &mut ba.x_try);
        ba.scale = ba.scale_try;
        let rel = (self.cost - new_cost) / self.cost.max(1e-300);
        self.cost = ba.linearise(self.cams, problem);
        StepTrial::Accepted {
            converged: rel < 1e-8 || dp.norm() < 1e-12,
        }
    }
}

/// One observation for [`refine_pose`]: a known point (in the reference
/// frame the pose maps from) seen by `camera` at `pixel`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseObservation {
    pub camera: u8,
    pub point: Vector3<f64>,
    pub pixel: Vector2<f64>,
}

/// Result of [`refine_pose`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseRefinement {
    /// The refined `T_rig_ref` (maps reference-frame points into the rig).
    pub t_rig_ref: Isometry3<f64>,
    pub initial_rms_px: f64,
    pub final_rms_px: f64,
    /// Observations within `outlier_px` at the end.
    pub inliers: usize,
}

/// `(cost, n, sum e^2, H, g)` of [`refine_pose`]'s cost at a pose.
type PoseEval = (f64, usize, f64, Matrix6<f64>, Vector6<f64>);

/// The motion-only refinement as an [`LmProblem`]; `eval(r, t, gate, jac)`
/// is its cost (with `H` and `g` when `jac`).
struct PoseLm<'a, F> {
    eval: &'a F,
    r: Rotation3<f64>,
    t: Vector3<f64>,
    /// Errors above the outlier limit are dropped (from the third try on,
    /// once the pose has settled).
    gate: bool,
    cost: f64,
    h: Matrix6<f64>,
    g: Vector6<f64>,
    step: Vector6<f64>,
}

impl<F> LmProblem for PoseLm<'_, F>
where
    F: Fn(&Rotation3<f64>, &Vector3<f64>, bool, bool) -> PoseEval,
{
    fn begin_try(&mut self, index: u32) {
        if index == 2 && !self.gate {
            // Gate the outliers once the pose has settled.
            self.gate = true;
            (self.cost, _, _, self.h, self.g) = (self.eval)(&self.r, &self.t, true, true);
        }
    }

    /// Marquardt damping `lambda H_kk + 1e-12` on the diagonal.
    fn solve_damped(&mut self, lambda: f64) -> StepSolve {
        let mut hd = self.h;
        for d in 0..6 {
            hd[(d, d)] += lambda * hd[(d, d)] + 1e-12;
        }
        let Some(ch) = hd.cholesky() else {
            return StepSolve::Singular;
        };
        let d = ch.solve(&-self.g);
        if !d.iter().all(|v| v.is_finite()) {
            return StepSolve::NonFinite;
        }
        self.step = d;
        StepSolve::Solved
    }

    /// Accepted when the cost falls with at least
    /// [`MIN_POSE_OBSERVATIONS`] left; converged (once gated) when the
    /// relative decrease is below 1e-10.
    fn try_step(&mut self) -> StepTrial {
        let d = &self.step;
        let rot = Rotation3::new(Vector3::new(d[0], d[1], d[2]));
        let r_new = rot * self.r;
        let t_new = rot * self.t + Vector3::new(d[3], d[4], d[5]);
        let (c_new, n_new, _, h_new, g_new) = (self.eval)(&r_new, &t_new, self.gate, true);
        if !(c_new < self.cost && n_new >= MIN_POSE_OBSERVATIONS) {
            return StepTrial::Rejected;
        }
        let rel = (self.cost - c_new) / self.cost.max(1e-300);
        (self.r, self.t, self.cost, self.h, self.g) = (r_new, t_new, c_new, h_new, g_new);
        StepTrial::Accepted {
            converged: rel < 1e-10 && self.gate,
        }
    }
}

/// Fewest inliers [`refine_pose`] accepts.
pub const MIN_POSE_OBSERVATIONS: usize = 12;

/// Motion-only refinement: the 6-DoF pose `T_rig_ref` minimising the robust
/// reprojection cost of known points (same cost and left perturbation as the
/// window, only the 6x6 pose block), by LM from `t_rig_ref`. Observations
/// above `opts.outlier_px` after the first iterations are ignored. No
/// allocation. `None` with too few usable observations or a non-finite
/// result.
pub fn refine_pose(
    cams: &[BaCamera],
    t_rig_ref: &Isometry3<f64>,
    obs: &[PoseObservation],
    opts: &BaOptions,
) -> Option<PoseRefinement> {
    let loss: RobustLoss = opts.loss.with_scale(opts.loss_scale_px);
    let limit2 = opts.outlier_px * opts.outlier_px;
    let r = t_rig_ref.rotation.to_rotation_matrix();
    let t = t_rig_ref.translation.vector;
    // cost, H, g at (r, t); `gate`: drop errors above the outlier limit.
    let eval = |r: &Rotation3<f64>, t: &Vector3<f64>, gate: bool, jac: bool| {
        let (mut h, mut g) = (Matrix6::<f64>::zeros(), Vector6::<f64>::zeros());
        let (mut cost, mut n, mut sq) = (0.0, 0usize, 0.0);
        for o in obs {
            let Some(cam) = cams.get(o.camera as usize) else {
                continue;
            };
            let x_rig = r * o.point + t;
            let Some((px, a)) = cam.project_rig(&x_rig) else {
                continue;
            };
            let e = px - o.pixel;
            let e2 = e.norm_squared();
            if !e2.is_finite() || (gate && e2 > limit2) {
                continue;
            }
            let (rho, wt) = loss.evaluate(e2);
            cost += rho;
            sq += e2;
            n += 1;
            if jac {
                let mut jp = nalgebra::Matrix2x6::zeros();
                jp.fixed_view_mut::<2, 3>(0, 0)
                    .copy_from(&(a * -x_rig.cross_matrix()));
                jp.fixed_view_mut::<2, 3>(0, 3).copy_from(&a);
                h += jp.transpose() * jp * wt;
                g += jp.transpose() * e * wt;
            }
        }
        (cost, n, sq, h, g)
    };
    let (_, n0, sq0, _, _) = eval(&r, &t, false, false);
    if n0 < MIN_POSE_OBSERVATIONS {
        return None;
    }
    let initial_rms_px = (sq0 / n0 as f64).sqrt();
    let (cost, _, _, h, g) = eval(&r, &t, false, true);
    let mut pose_lm = PoseLm {
        eval: &eval,
        r,
        t,
        gate: false,
        cost,
        h,
        g,
        step: Vector6::zeros(),
    };
    let settings = LmSettings {
        max_tries: opts.iterations.max(1) * 2,
        initial_lambda: 1e-4,
        min_lambda: 1e-9,
        max_lambda: 1e8,
        stop_on_singular: false,
        non_finite: NonFiniteStep::Stop,
    };
    if lm::minimize(&mut pose_lm, &settings).stop == LmStop::NonFiniteStep {
        return None;
    }
    let (r, t) = (pose_lm.r, pose_lm.t);
    let (_, n, sq, _, _) = eval(&r, &t, true, false);
    if n < MIN_POSE_OBSERVATIONS {
        return None;
    }
    let t_rig_ref = Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&r),
    );
    let finite = t_rig_ref.translation.vector.iter().all(|v| v.is_finite())
        && t_rig_ref.rotation.coords.iter().all(|v| v.is_finite());
    finite.then_some(PoseRefinement {
        t_rig_ref,
        initial_rms_px,
        final_rms_px: (sq / n as f64).sqrt(),
        inliers: n,
    })
}

/// A synthetic window: `n_kf` rig poses along a gentle curve, `n_pts`
/// points around (walls of a hallway), each seen by every keyframe
/// camera that images it, with Gaussian pixel noise `noise_px`. For tests and
/// benches.
pub fn synthetic_window(
    cams: &[BaCamera],
    n_kf: usize,
    n_pts: usize,
    noise_px: f64,
    seed: u64,
) -> BaProblem {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0, noise_px.max(1e-300)).unwrap();
    let mut prob = BaProblem::default();
    for i in 0..n_kf {
        let s = i as f64 * 0.3;
        let rot = UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.02 * i as f64, 0.01));
        prob.poses.push(Isometry3::from_parts(
            Translation3::new(0.05 * s * s, 0.02 * s, s),
            rot,
        ));
    }
    while prob.points.len() < n_pts {
        let x: Vector3<f64> = Vector3::new(
            rng.gen_range(-6.0..6.0),
            rng.gen_range(-3.0..3.0),
            rng.gen_range(-4.0..10.0),
        );
        if (x.x.abs() < 1.5 && x.y.abs() < 1.0) || x.norm() < 1.0 {
            continue;
        }
        let l = prob.points.len() as u32;
        let mut obs = Vec::new();
        for (p, pose) in prob.poses.iter().enumerate() {
            let x_rig = pose.inverse_transform_point(&x.into()).coords;
            for (k, c) in cams.iter().enumerate() {
                let p_cam = c.r_cam_rig * x_rig + c.t_cam_rig;
                if let Some(px) = c.model.project(&p_cam) {
                    if c.model.in_image(&px) {
                        let n = Vector2::new(noise.sample(&mut rng), noise.sample(&mut rng));
                        obs.push(BaObservation {
                            pose: p as u32,
                            point: l,
                            camera: k as u8,
                            pixel: px + if noise_px > 0.0 { n } else { Vector2::zeros() },
                            inlier: true,
                        });
                    }
                }
            }
        }
        if obs.len() >= 2 {
            prob.points.push(x);
            prob.observations.extend(obs);
        }
    }
    prob
}

/// Moves every pose but the `fixed` oldest (up to `pose_m` metres, 2 % of
/// that in radians) and every point (up to `point_m`): a BA's start.
pub fn perturb_window(prob: &mut BaProblem, fixed: usize, pose_m: f64, point_m: f64, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut v = |s: f64| {
        Vector3::new(
            rng.gen_range(-s..s),
            rng.gen_range(-s..s),
            rng.gen_range(-s..s),
        )
    };
    for p in prob.poses.iter_mut().skip(fixed) {
        let d = Isometry3::from_parts(
            Translation3::from(v(pose_m)),
            UnitQuaternion::from_scaled_axis(v(pose_m * 0.02)),
        );
        *p = d * *p;
    }
    for x in prob.points.iter_mut() {
        *x += v(point_m);
    }
}

#[cfg(test)]
#[path = "ba_tests.rs"]
mod tests;
