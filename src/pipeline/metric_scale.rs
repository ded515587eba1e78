//! The metre: fusing the bundle adjustment's offset-scale estimates into the
//! trajectory's units per metre, and publishing positions in metres.
//!
//! # Where the metre comes from
//! The odometry runs in *trajectory units*: the first motion is given the
//! length `estimator.initial_baseline_m`, a guess. The rig is not central:
//! each camera sits at its offset `c_k` (metres, `translation_rig_cam_m`), and
//! a rig motion `(R, t)` moves camera `k` by `t + (R - I) c_k`. The lever arm
//! `(R - I) c_k` is a translation of known metric size, so a window that
//! rotates observes the units per metre `u` (Clipp et al., WACV 2008; Kim, Li
//! and Hartley, PAMI 2010). Every bundle-adjustment window estimates it with
//! its standard deviation from the window's own information
//! ([`crate::geometry::ba`], "Offset scale"); a window without rotation says
//! nothing (`sigma` large) and a central rig never does.
//!
//! # Fusion: a 1-D filter on `x = ln u`
//! ```text
//! gate:     sigma_i / u_i < gate_sigma   and   rotation spread >= min_rotation_deg
//! predict:  P += q * L                  (L: metres flown since the last step,
//!                                        q = drift_per_m^2: the odometry's
//!                                        units drift as it propagates scale)
//! update:   nu = ln u_i - x,  R = c (sigma_i / u_i)^2,  S = P + R
//!           accepted if nu^2 <= g^2 S:  K = P / S,  x += K nu,  P *= 1 - K
//! ```
//! `c` (`window_correlation`) accounts for consecutive windows sharing most
//! of their keyframes. A window outside the innovation gate is rejected and
//! flags the poses DEGRADED; [`REINIT_AFTER`] rejections in a row mean the
//! units changed under the filter (a scale jump in the front end): the
//! filter restarts from the latest window and the scale is unknown again.
//!
//! # States and what is published
//! - **unknown** (start, after a restart, or when `sqrt(P)` grew past
//!   `lose_sigma` without gated windows): every pose carries
//!   `SCALE_UNOBSERVED`, its covariance includes the scale's uncertainty
//!   (`prior_sigma` before any window), and the MAVLink publisher sends no
//!   position to the autopilot (`publish::mavlink` module doc).
//! - **metric**: at least `min_windows` gated windows fused and `sqrt(P) <
//!   metric_sigma`. The first time, positions are rescaled about the world
//!   origin (`p = p_units / u`: a jump, so `reset_counter` goes up by one).
//!   Afterwards the published scale is **held** while the filter agrees with
//!   it (within `max(3 sigma, drift_tolerance)`): the windows scatter by a
//!   percent or two about a unit the odometry keeps far better (on the
//!   built-in flight the window estimates range 4.17-4.35 while the
//!   trajectory's shape is right to 0.02 %), and every change bends the
//!   published path. A larger disagreement is a drift of the odometry's
//!   units (a scale step in the front end): the published scale is changed
//!   about the current position (`a += p_units (1/u_old - 1/u_new)`,
//!   `p = a + p_units / u`, continuous), and the poses are flagged DEGRADED
//!   until the next consistent window.
//!
//! # Covariance in metres
//! The odometry's position block is in units^2: `P_pp / u^2`, `P_p theta / u`;
//! the scale adds `sigma_ln^2 d d^T` with `d` the displacement (metres)
//! flown since the published map last changed (the current scale error
//! stretches it), plus the frozen part of the displacements flown before.
//!
//! A position is the sum of the displacements flown under each published
//! scale (*epochs*: a new one starts when the published scale is changed
//! about the current position, or when the scale is lost with the units:
//! `forget`, `bridge`). Changing the scale later does not correct what was
//! flown under the old one: at an epoch's end its `sigma^2 D D^T` (the
//! sigma then, which includes the gap between the old published scale and
//! the filter's estimate) is frozen into the covariance for good. Without
//! this the covariance shrank at every re-known scale while the error
//! stayed: measured on the aggressive flight (a lost, then re-known scale)
//! the unflagged frame sets' position NEES was 316 (1 is consistent).

use nalgebra::{Matrix3, Vector3};
use serde::Serialize;

use super::covariance::{from_upper_triangle, upper_triangle};
use super::{PoseEstimate, PoseStatus};

/// Rejected windows in a row after which the filter restarts.
pub const REINIT_AFTER: u32 = 3;

/// Settings of the fusion (module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MetricScaleOptions {
    /// Largest relative sigma of a window that is fused.
    pub gate_sigma: f64,
    /// Smallest rotation spread of a fused window, degrees.
    pub min_rotation_deg: f64,
    /// Windows fused before the scale may be called known.
    pub min_windows: u32,
    /// Relative sigma below which the scale is known.
    pub metric_sigma: f64,
    /// Relative sigma above which a known scale is lost again.
    pub lose_sigma: f64,
    /// Relative scale drift per metre flown (random walk).
    pub drift_per_m: f64,
    /// Factor on a window's variance (consecutive windows share keyframes).
    pub window_correlation: f64,
    /// Innovation gate, in standard deviations.
    pub innovation_sigmas: f64,
    /// Smallest difference between the fused and the published scale that
    /// changes the published one (relative; also at least 3 sigma).
    pub drift_tolerance: f64,
    /// Relative sigma of the starting guess (`initial_baseline_m`).
    pub prior_sigma: f64,
}

impl Default for MetricScaleOptions {
    fn default() -> Self {
        Self {
            gate_sigma: 0.05,
            min_rotation_deg: 3.0,
            min_windows: 3,
            metric_sigma: 0.02,
            lose_sigma: 0.05,
            drift_per_m: 0.002,
            window_correlation: 4.0,
            innovation_sigmas: 3.0,
            drift_tolerance: 0.03,
            // The guess right to a factor of 3 at 2 sigma.
            prior_sigma: 0.55,
        }
    }
}

/// One window's estimate, as the bundle adjustment reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowScale {
    /// Trajectory units per metre.
    pub units_per_m: f64,
    /// Its relative standard deviation (`sigma / u`).
    pub sigma_rel: f64,
    /// Largest rotation between the window's first keyframe and any other, degrees.
    pub rotation_deg: f64,
}

/// What [`MetricScale::observe`] did with a window.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Observed {
    /// Too little rotation or too uncertain: not fused.
    Ungated,
    Fused,
    /// Outside the innovation gate.
    Rejected,
    /// [`REINIT_AFTER`] rejections in a row: the filter restarted from it.
    Restarted,
}

/// Counters (replay summary, JSON, health line).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct MetricStats {
    pub windows: u64,
    pub fused: u64,
    pub ungated: u64,
    pub rejected: u64,
    pub restarts: u64,
    /// Times the scale became known (the first time and after every loss).
    pub became_metric: u64,
    /// Changes of a known published scale (drift beyond the tolerance).
    pub corrections: u64,
    pub lost: u64,
}

/// The fused scale and the map from trajectory units to published metres
/// (module doc).
#[derive(Debug, Clone)]
pub struct MetricScale {
    opts: MetricScaleOptions,
    /// `ln u` and its variance; `None` before the first fused window.
    filter: Option<(f64, f64)>,
    fused_since_start: u32,
    rejected_in_row: u32,
    metric: bool,
    /// Units per metre the published positions use, and the offset `a`.
    u_pub: f64,
    anchor_m: Vector3<f64>,
    /// Whether positions were ever rescaled (the first rescale is a jump).
    rescaled: bool,
    /// Jumps of the published trajectory (added to `reset_counter`).
    jumps: u32,
    /// Position of the last step, units (for the path flown).
    last_p_units: Option<Vector3<f64>>,
    /// A window was rejected since the last fused one.
    inconsistent: bool,
    /// Where the current epoch (module doc, "Covariance in metres") began,
    /// units; `None`: at the next step.
    epoch_start_units: Option<Vector3<f64>>,
    /// Position covariance frozen from the ended epochs, m^2.
    frozen_cov_m2: Matrix3<f64>,
    stats: MetricStats,
}

impl MetricScale {
    pub fn new(opts: MetricScaleOptions) -> Self {
        Self {
            opts,
            filter: None,
            fused_since_start: 0,
            rejected_in_row: 0,
            metric: false,
            u_pub: 1.0,
            anchor_m: Vector3::zeros(),
            rescaled: false,
            jumps: 0,
            last_p_units: None,
            inconsistent: false,
            epoch_start_units: Some(Vector3::zeros()),
            frozen_cov_m2: Matrix3::zeros(),
            stats: MetricStats::default(),
        }
    }

    pub fn options(&self) -> &MetricScaleOptions {
        &self.opts
    }

    pub fn stats(&self) -> MetricStats {
        self.stats
    }

    /// Whether the published positions are in metres.
    pub fn is_metric(&self) -> bool {
        self.metric
    }

    /// Units per metre in use for publishing.
    pub fn units_per_m(&self) -> f64 {
        self.u_pub
    }

    /// Relative standard deviation of the scale the published positions
    /// use: the filter's, plus how far that scale is from the filter's
    /// estimate (before the first rescale, and after a restart, it is the
    /// old scale); the prior before any window.
    pub fn sigma_rel(&self) -> f64 {
        match self.filter {
            Some((x, p)) => (p + (x - self.u_pub.ln()).powi(2)).sqrt(),
            None => self.opts.prior_sigma,
        }
    }

    /// Jumps of the published trajectory so far (the first rescale).
    pub fn jumps(&self) -> u32 {
        self.jumps
    }

    /// The trajectory restarted in new units (the odometry began again at
    /// the initial baseline): everything known about the scale is void.
    pub fn forget(&mut self) {
        if let Some(p) = self.last_p_units {
            self.end_epoch(&p);
        }
        self.epoch_start_units = None;
        self.filter = None;
        self.fused_since_start = 0;
        self.rejected_in_row = 0;
        if self.metric {
            self.stats.lost += 1;
            tracing::warn!("metric scale lost: the trajectory restarted in new units");
        }
        self.metric = false;
        self.last_p_units = None;
        self.inconsistent = false;
    }

    /// The trajectory re-initialised with its units carried across the gap
    /// by the last speed (`speed * dt`, a guess good to `sigma_rel`): the
    /// estimate stays as the prior of the new units, its variance grows by
    /// `sigma_rel^2`, and the scale is unknown again until [`min_windows`]
    /// windows agree on it. Publishing stays continuous: when it is known
    /// again the new scale is anchored at the current position.
    ///
    /// [`min_windows`]: MetricScaleOptions::min_windows
    pub fn bridge(&mut self, sigma_rel: f64) {
        if let Some(p) = self.last_p_units {
            self.end_epoch(&p);
            self.epoch_start_units = Some(p);
        }
        if let Some((_, p)) = self.filter.as_mut() {
            *p += sigma_rel * sigma_rel;
        }
        self.fused_since_start = 0;
        self.rejected_in_row = 0;
        if self.metric {
            self.stats.lost += 1;
            tracing::warn!(
                sigma_pct = 100.0 * sigma_rel,
                "metric scale lost: the trajectory re-initialised, its units carried by the last speed"
            );
        }
        self.metric = false;
        self.inconsistent = false;
    }

    /// Per frame set: the random walk of the scale over the path flown,
    /// and the loss of a known scale that was not re-observed in time.
    pub fn step(&mut self, p_units: &Vector3<f64>) {
        let flown_m = self
            .last_p_units
            .map_or(0.0, |q| (p_units - q).norm() / self.u_pub);
        self.last_p_units = Some(*p_units);
        if self.epoch_start_units.is_none() {
            self.epoch_start_units = Some(*p_units);
        }
        if let Some((_, p)) = self.filter.as_mut() {
            if flown_m.is_finite() {
                *p += self.opts.drift_per_m * self.opts.drift_per_m * flown_m;
            }
            if self.metric && p.sqrt() > self.opts.lose_sigma {
                self.metric = false;
                self.stats.lost += 1;
                tracing::warn!(
                    sigma_pct = 100.0 * p.sqrt(),
                    "metric scale lost: not re-observed (no rotation in the windows)"
                );
            }
        }
    }

    /// Fuses one window (module doc); `p_units` is the current position.
    pub fn observe(&mut self, w: &WindowScale, p_units: &Vector3<f64>) -> Observed {
        self.stats.windows += 1;
        let o = self.opts;
        let usable = w.units_per_m.is_finite()
            && w.units_per_m > 0.0
            && w.sigma_rel.is_finite()
            && w.sigma_rel > 0.0
            && w.sigma_rel < o.gate_sigma
            && w.rotation_deg >= o.min_rotation_deg;
        if !usable {
            self.stats.ungated += 1;
            return Observed::Ungated;
        }
        let z = w.units_per_m.ln();
        let r = o.window_correlation * w.sigma_rel * w.sigma_rel;
        let outcome = match self.filter {
            None => {
                self.filter = Some((z, r));
                self.fused_since_start = 1;
                Observed::Fused
            }
            Some((x, p)) => {
                let nu = z - x;
                let s = p + r;
                if nu * nu <= o.innovation_sigmas * o.innovation_sigmas * s {
                    let k = p / s;
                    self.filter = Some((x + k * nu, (1.0 - k) * p));
                    self.fused_since_start += 1;
                    Observed::Fused
                } else {
                    self.rejected_in_row += 1;
                    if self.rejected_in_row >= REINIT_AFTER {
                        tracing::warn!(
                            from = x.exp(),
                            to = w.units_per_m,
                            "metric scale jumped: restarting its estimate"
                        );
                        self.filter = Some((z, r));
                        self.fused_since_start = 1;
                        if self.metric {
                            self.stats.lost += 1;
                        }
                        self.metric = false;
                        self.stats.restarts += 1;
                        Observed::Restarted
                    } else {
                        Observed::Rejected
                    }
                }
            }
        };
        match outcome {
            Observed::Fused | Observed::Restarted => {
                self.stats.fused += 1;
                self.rejected_in_row = 0;
                self.inconsistent = outcome == Observed::Restarted;
            }
            Observed::Rejected => {
                self.stats.rejected += 1;
                self.inconsistent = true;
            }
            Observed::Ungated => {}
        }
        self.settle(p_units);
        outcome
    }

    /// Moves the published map to the filter's scale (module doc).
    fn settle(&mut self, p_units: &Vector3<f64>) {
        let Some((x, p)) = self.filter else {
            return;
        };
        let known =
            self.fused_since_start >= self.opts.min_windows && p.sqrt() < self.opts.metric_sigma;
        let u_new = x.exp();
        if known && !self.metric {
            self.metric = true;
            self.stats.became_metric += 1;
            tracing::info!(
                units_per_m = u_new,
                sigma_pct = 100.0 * p.sqrt(),
                "metric scale known"
            );
            if self.rescaled {
                self.reanchor(p_units, u_new);
            } else {
                // About the origin: the guess's positions were never metres.
                self.anchor_m = Vector3::zeros();
                self.u_pub = u_new;
                self.rescaled = true;
                self.jumps += 1;
            }
            return;
        }
        if !self.metric {
            return;
        }
        // Held while the filter agrees with it: every change of the published
        // scale bends the trajectory, and the windows' estimates scatter by a
        // percent or two about a scale the odometry keeps far better.
        let dev = x - self.u_pub.ln();
        if dev.abs() > (3.0 * p.sqrt()).max(self.opts.drift_tolerance) {
            tracing::warn!(
                from = self.u_pub,
                to = u_new,
                drift_pct = 100.0 * dev,
                "metric scale drifted: published scale corrected"
            );
            self.stats.corrections += 1;
            self.inconsistent = true;
            self.reanchor(p_units, u_new);
        }
    }

    /// Changes the published scale to `u_new` about the current position.
    fn reanchor(&mut self, p_units: &Vector3<f64>, u_new: f64) {
        self.end_epoch(p_units);
        self.epoch_start_units = Some(*p_units);
        self.anchor_m += p_units * (1.0 / self.u_pub - 1.0 / u_new);
        self.u_pub = u_new;
    }

    /// Freezes the scale's share of the current epoch's displacement (module
    /// doc, "Covariance in metres"), which ends at `p_units`.
    fn end_epoch(&mut self, p_units: &Vector3<f64>) {
        let Some(start) = self.epoch_start_units else {
            return;
        };
        let d = (p_units - start) / self.u_pub;
        let add = d * d.transpose() * self.sigma_rel().powi(2);
        if add.iter().all(|v| v.is_finite()) {
            self.frozen_cov_m2 += add;
        }
    }

    /// Writes `pose` (in trajectory units, covariance in units^2) in metres,
    /// with the scale's bits and its uncertainty (module doc).
    pub fn publish(&self, pose: &mut PoseEstimate) {
        let p_units = pose.t_world_rig.translation.vector;
        let d = p_units / self.u_pub;
        pose.t_world_rig.translation.vector = self.anchor_m + d;
        let mut cov = from_upper_triangle(&pose.covariance);
        let inv_u = 1.0 / self.u_pub;
        for i in 0..6 {
            for j in 0..6 {
                let f = match (i < 3, j < 3) {
                    (true, true) => inv_u * inv_u,
                    (true, false) | (false, true) => inv_u,
                    (false, false) => 1.0,
                };
                cov[(i, j)] *= f;
            }
        }
        let s2 = self.sigma_rel().powi(2);
        let d_epoch = self
            .epoch_start_units
            .map_or(Vector3::zeros(), |start| (p_units - start) / self.u_pub);
        let mut block = cov.fixed_view_mut::<3, 3>(0, 0);
        block += d_epoch * d_epoch.transpose() * s2 + self.frozen_cov_m2;
        pose.covariance = upper_triangle(&cov);
        pose.reset_counter = pose.reset_counter.wrapping_add(self.jumps);
        if !self.metric {
            pose.status.insert(PoseStatus::SCALE_UNOBSERVED);
        }
        if self.inconsistent && !pose.status.contains(PoseStatus::LOST) {
            pose.status.insert(PoseStatus::DEGRADED);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Matrix6};

    fn window(u: f64, sigma_rel: f64) -> WindowScale {
        WindowScale {
            units_per_m: u,
            sigma_rel,
            rotation_deg: 10.0,
        }
    }

    fn pose_at(p: Vector3<f64>) -> PoseEstimate {
        let mut cov = Matrix6::identity() * 1e-4;
        cov[(0, 3)] = 1e-5;
        cov[(3, 0)] = 1e-5;
        PoseEstimate {
            sequence: 0,
            timestamp_ns: 0,
            t_world_rig: Isometry3::translation(p.x, p.y, p.z),
            status: PoseStatus::OK,
            inliers: 100,
            cameras_used: 3,
            reset_counter: 0,
            covariance: upper_triangle(&cov),
        }
    }

    #[test]
    fn consistent_windows_make_the_scale_known_and_positions_metres() {
        let mut m = MetricScale::new(MetricScaleOptions::default());
        let p = Vector3::new(4.2, 0.0, 0.0);
        let mut before = pose_at(p);
        m.publish(&mut before);
        assert!(before.status.contains(PoseStatus::SCALE_UNOBSERVED));
        assert_eq!(before.t_world_rig.translation.vector, p);
        for u in [4.25, 4.18, 4.22, 4.21, 4.20] {
            assert_eq!(m.observe(&window(u, 0.01), &p), Observed::Fused);
        }
        assert!(m.is_metric());
        assert!(
            (m.units_per_m() / 4.2 - 1.0).abs() < 0.01,
            "{}",
            m.units_per_m()
        );
        let mut after = pose_at(p);
        m.publish(&mut after);
        assert!(!after.status.contains(PoseStatus::SCALE_UNOBSERVED));
        assert!((after.t_world_rig.translation.x - 1.0).abs() < 0.01);
        // One jump (the rescale about the origin), told by the reset counter.
        assert_eq!(after.reset_counter, 1);
        // Covariance in m^2: the odometry's 1e-4 units^2 over u^2, plus the scale term.
        let c = from_upper_triangle(&after.covariance);
        let sigma = m.sigma_rel();
        let want = 1e-4 / (4.2f64 * 4.2) + sigma * sigma * 1.0;
        assert!(
            (c[(0, 0)] / want - 1.0).abs() < 0.02,
            "{} {want}",
            c[(0, 0)]
        );
        assert!((c[(3, 3)] - 1e-4).abs() < 1e-12);
    }

    #[test]
    fn windows_without_rotation_or_too_uncertain_are_not_fused() {
        let mut m = MetricScale::new(MetricScaleOptions::default());
        let p = Vector3::zeros();
        let flat = WindowScale {
            rotation_deg: 0.5,
            ..window(4.2, 0.01)
        };
        assert_eq!(m.observe(&flat, &p), Observed::Ungated);
        assert_eq!(m.observe(&window(4.2, 0.2), &p), Observed::Ungated);
        assert_eq!(m.observe(&window(f64::NAN, 0.01), &p), Observed::Ungated);
        assert_eq!(
            m.observe(&window(4.2, f64::INFINITY), &p),
            Observed::Ungated
        );
        assert!(!m.is_metric());
        assert_eq!(m.stats().ungated, 4);
    }

    #[test]
    fn a_jump_is_rejected_flagged_then_restarts_the_estimate() {
        let mut m = MetricScale::new(MetricScaleOptions::default());
        let mut p = Vector3::new(1.0, 0.0, 0.0);
        for _ in 0..5 {
            m.observe(&window(4.2, 0.01), &p);
        }
        assert!(m.is_metric());
        // The front end's units jump by x1.7.
        assert_eq!(m.observe(&window(7.1, 0.01), &p), Observed::Rejected);
        let mut q = pose_at(p);
        m.publish(&mut q);
        assert!(q.status.contains(PoseStatus::DEGRADED));
        assert_eq!(m.observe(&window(7.2, 0.01), &p), Observed::Rejected);
        assert_eq!(m.observe(&window(7.1, 0.01), &p), Observed::Restarted);
        assert!(!m.is_metric());
        let mut q = pose_at(p);
        m.publish(&mut q);
        assert!(q
            .status
            .contains(PoseStatus::SCALE_UNOBSERVED | PoseStatus::DEGRADED));
        // The new units become metric again, continuous at the current position.
        let before = {
            let mut q = pose_at(p);
            m.publish(&mut q);
            q.t_world_rig.translation.vector
        };
        for u in [7.15, 7.1, 7.12] {
            m.observe(&window(u, 0.01), &p);
        }
        assert!(m.is_metric());
        let mut q = pose_at(p);
        m.publish(&mut q);
        assert!((q.t_world_rig.translation.vector - before).norm() < 1e-9);
        assert_eq!(q.reset_counter, 1, "no second jump");
        // Moving on: 0.1 m per 0.71 units.
        p.x += 0.71;
        let mut q2 = pose_at(p);
        m.publish(&mut q2);
        let step = (q2.t_world_rig.translation.vector - q.t_world_rig.translation.vector).norm();
        assert!((step - 0.1).abs() < 0.002, "{step}");
        assert_eq!(m.stats().restarts, 1);
    }

    #[test]
    fn a_known_scale_is_lost_after_flying_far_without_windows() {
        let mut m = MetricScale::new(MetricScaleOptions::default());
        let mut p = Vector3::zeros();
        for _ in 0..5 {
            m.observe(&window(2.0, 0.005), &p);
        }
        assert!(m.is_metric());
        // 0.2 %/sqrt(m): from ~0.45 % to 5 % takes (0.05^2 - 0.0045^2) / 0.002^2 = 620 m.
        let mut flown = 0.0;
        while m.is_metric() && flown < 1000.0 {
            p.x += 2.0; // one metre
            flown += 1.0;
            m.step(&p);
        }
        assert!(!m.is_metric());
        assert!((580.0..=660.0).contains(&flown), "{flown}");
        assert_eq!(m.stats().lost, 1);
    }

    #[test]
    fn forget_voids_the_scale() {
        let mut m = MetricScale::new(MetricScaleOptions::default());
        let p = Vector3::zeros();
        for _ in 0..4 {
            m.observe(&window(3.0, 0.01), &p);
        }
        assert!(m.is_metric());
        m.forget();
        assert!(!m.is_metric());
        let mut q = pose_at(p);
        m.publish(&mut q);
        assert!(q.status.contains(PoseStatus::SCALE_UNOBSERVED));
    }

    #[test]
    fn a_re_known_scale_keeps_the_uncertainty_of_the_path_flown_before() {
        let mut m = MetricScale::new(MetricScaleOptions::default());
        let origin = Vector3::zeros();
        m.step(&origin);
        for _ in 0..4 {
            m.observe(&window(4.0, 0.01), &origin);
        }
        assert!(m.is_metric());
        // 2 m flown (8 units) under the known scale, then the units are lost.
        let at = Vector3::new(8.0, 0.0, 0.0);
        m.step(&at);
        let sigma_before = m.sigma_rel();
        assert!(
            sigma_before > 0.005 && sigma_before < 0.05,
            "{sigma_before}"
        );
        let mut before = pose_at(at);
        m.publish(&mut before);
        let var_before = from_upper_triangle(&before.covariance)[(0, 0)];
        m.forget();
        // New units, known again from windows at 4.4, with no motion since.
        m.step(&at);
        for _ in 0..4 {
            m.observe(&window(4.4, 0.01), &at);
        }
        assert!(m.is_metric());
        m.step(&at);
        let mut after = pose_at(at);
        m.publish(&mut after);
        let var_after = from_upper_triangle(&after.covariance)[(0, 0)];
        // The 2 m flown before keep their sigma: the variance does not shrink.
        let frozen = (sigma_before * 2.0).powi(2);
        assert!(var_after >= 0.99 * frozen, "{var_after} < {frozen}");
        assert!(var_after >= 0.9 * var_before, "{var_after} vs {var_before}");
        // Motion under the new scale adds its own share on top: 1 m (4.4
        // units) more along y.
        let further = Vector3::new(8.0, 4.4, 0.0);
        m.step(&further);
        let mut next = pose_at(further);
        m.publish(&mut next);
        let c = from_upper_triangle(&next.covariance);
        let s2 = m.sigma_rel().powi(2);
        assert!(
            (c[(1, 1)] - (1e-4 / 4.4f64.powi(2) + s2)).abs() < 1e-9,
            "{}",
            c[(1, 1)]
        );
        assert!(c[(0, 0)] >= 0.99 * frozen);
    }

    #[test]
    fn a_bridge_makes_the_scale_unknown_until_windows_agree_and_stays_continuous() {
        let mut m = MetricScale::new(MetricScaleOptions::default());
        let p = Vector3::new(4.0, 0.0, 0.0);
        for _ in 0..4 {
            m.observe(&window(4.0, 0.01), &p);
        }
        assert!(m.is_metric());
        // Re-initialised at p_units = 8 (2 m); the carried units are 10 % off.
        let at = Vector3::new(8.0, 0.0, 0.0);
        let mut before = pose_at(at);
        m.publish(&mut before);
        m.bridge(0.3);
        assert!(!m.is_metric());
        assert_eq!(m.stats().lost, 1);
        assert!(m.sigma_rel() > 0.29, "sigma {}", m.sigma_rel());
        let mut q = pose_at(at);
        m.publish(&mut q);
        assert!(q.status.contains(PoseStatus::SCALE_UNOBSERVED));
        // The covariance says the scale is a guess: 30 % of the 2 m.
        assert!(from_upper_triangle(&q.covariance)[(0, 0)] > 0.25 * 0.36);
        // Windows of the new units (4.4 per metre): unknown until
        // min_windows agree, then known again at the new scale, anchored
        // at the current position (no jump there).
        for i in 0..2 {
            assert_eq!(
                m.observe(&window(4.4, 0.01), &at),
                Observed::Fused,
                "window {i}"
            );
            assert!(!m.is_metric());
        }
        m.observe(&window(4.4, 0.01), &at);
        assert!(m.is_metric());
        assert!(
            (m.units_per_m() / 4.4 - 1.0).abs() < 0.01,
            "u {}",
            m.units_per_m()
        );
        let mut after = pose_at(at);
        m.publish(&mut after);
        let jump =
            (after.t_world_rig.translation.vector - before.t_world_rig.translation.vector).norm();
        assert!(jump < 1e-9, "jump {jump}");
        assert_eq!(after.reset_counter, before.reset_counter);
        // 0.44 units further is 0.1 m further in metres.
        let mut next = pose_at(Vector3::new(8.44, 0.0, 0.0));
        m.publish(&mut next);
        let moved = next.t_world_rig.translation.x - after.t_world_rig.translation.x;
        assert!((moved - 0.1).abs() < 1e-3, "moved {moved}");
    }
}
