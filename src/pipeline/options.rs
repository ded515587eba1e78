//! The pipeline's configuration tables: `[estimator]`, `[tracker]`,
//! `[odometry]` and `[threads]` (each rejects unknown keys; every key has a default), plus
//! [`PipelineOptions`], everything a [`Pipeline`](super::Pipeline) needs.
//!
//! `validate` methods check values and name the offending key
//! (`tracker.max_features`, ...), in the style of `config::Config::validate`.

use serde::{Deserialize, Serialize};

use crate::track::{AnchorOptions, CornerOptions, KltOptions, TrackerOptions};

/// Which epipolar error scores and refines hypotheses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ErrorKind {
    /// Angle to the epipolar plane on the sphere (default: valid for any bearing).
    #[default]
    Angular,
    /// The paper's image-plane geometric error.
    PaperGeometric,
}

/// How the central (spherical) RANSAC estimate is polished.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum RefineKind {
    /// LM on the spherical model only (the paper): the onboard default,
    /// within the frame budget (see `spherevo bench`).
    #[default]
    Sphere,
    /// Then LM with the true camera offsets (removes the sphere's bias; about
    /// twice the estimator's time).
    Generalized,
}

/// `[estimator]`: motion estimation between frame sets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorConfig {
    /// Inlier threshold in pixels (converted to an angle per camera focal).
    pub ransac_threshold_px: f64,
    pub ransac_confidence: f64,
    pub ransac_max_iterations: u32,
    pub ransac_min_iterations: u32,
    pub error: ErrorKind,
    pub refine: RefineKind,
    /// Minimum inliers for a motion to be accepted.
    pub min_inliers: u32,
    /// Length given to the first motion: the trajectory's scale until a
    /// metric source fixes it (Sec. IV-B: monocular-style scale ambiguity).
    pub initial_baseline_m: f64,
    /// Seed of the RANSAC sampler (deterministic runs).
    pub seed: u64,
    /// `[estimator.ba]`: sliding-window bundle adjustment.
    pub ba: super::bundle::BaConfig,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        Self {
            ransac_threshold_px: crate::geometry::ransac::DEFAULT_THRESHOLD_PX,
            ransac_confidence: 0.999,
            ransac_max_iterations: 1000,
            ransac_min_iterations: 10,
            error: ErrorKind::Angular,
            refine: RefineKind::Sphere,
            min_inliers: 30,
            initial_baseline_m: 1.0,
            seed: 42,
            ba: Default::default(),
        }
    }
}

/// `[tracker]`: the per-camera front end (Shi-Tomasi + pyramidal KLT).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackerConfig {
    /// Most features alive per camera.
    pub max_features: u32,
    /// New corners are detected when fewer features than this survive.
    pub min_features: u32,
    /// KLT window side, pixels (odd, 3..=63).
    pub klt_window: u32,
    /// Pyramid levels including full resolution.
    pub pyramid_levels: u32,
    /// KLT iteration cap per level.
    pub klt_max_iterations: u32,
    /// Largest forward-backward round-trip error, pixels; 0 disables the check.
    pub fb_threshold_px: f64,
    /// Largest mean absolute grey-level residual of a tracked window.
    pub max_residual: f64,
    /// Minimum distance between corners, pixels.
    pub min_distance_px: f64,
    /// Shi-Tomasi relative quality level (OpenCV's 0.01).
    pub quality_level: f64,
    /// Re-align every tracked position against the feature's first appearance (affine,
    /// `track::anchor`): tracks that do not drift along their life.
    pub anchored: bool,
    /// Side of the anchored template, pixels (odd, 5..=31).
    pub anchor_window: u32,
    /// Re-align each feature every this many frames (1: every frame).
    pub anchor_every: u32,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        let t = TrackerOptions::default();
        Self {
            max_features: t.max_features as u32,
            min_features: t.min_features as u32,
            klt_window: t.klt.window as u32,
            // 5 (scales 1 to 1/16), not the KLT's 3: with 3 levels tracks that
            // moved 10-30 px per frame (fast yaw on repetitive photographs)
            // converge to the wrong place and corrupt the propagated scale
            // (docs/metric-scale-study.md: a recorded flight's ATE 4.36 % with 3
            // levels, 1.12 % with 4, 0.024 % with 5; the built-in flight unchanged).
            pyramid_levels: 5,
            klt_max_iterations: t.klt.max_iterations,
            // Off: RANSAC and the structure's consistency gate reject slipping
            // tracks; on the built-in flight the check costs ~35 % of the
            // tracking time for no accuracy (measured, see pipeline docs).
            fb_threshold_px: 0.0,
            max_residual: f64::from(t.klt.max_residual),
            min_distance_px: f64::from(t.corners.min_distance),
            // The f32 default as written (0.01, not 0.009999999776): the
            // shortest decimal that round-trips the f32, read as f64.
            quality_level: t.corners.quality_level.to_string().parse().unwrap_or(0.01),
            anchored: t.anchor.enabled,
            anchor_window: t.anchor.window as u32,
            anchor_every: t.anchor.every,
        }
    }
}

impl TrackerConfig {
    /// The tracker options these settings describe.
    pub fn tracker_options(&self) -> TrackerOptions {
        let d = TrackerOptions::default();
        TrackerOptions {
            klt: KltOptions {
                window: self.klt_window as usize,
                levels: self.pyramid_levels as usize,
                max_iterations: self.klt_max_iterations,
                max_residual: self.max_residual as f32,
                fb_threshold_px: (self.fb_threshold_px > 0.0)
                    .then_some(self.fb_threshold_px as f32),
                ..d.klt
            },
            corners: CornerOptions {
                max_corners: self.max_features as usize,
                min_distance: self.min_distance_px as f32,
                quality_level: self.quality_level as f32,
                ..d.corners
            },
            max_features: self.max_features as usize,
            min_features: self.min_features as usize,
            anchor: AnchorOptions {
                enabled: self.anchored,
                window: self.anchor_window as usize,
                every: self.anchor_every,
                ..d.anchor
            },
        }
    }

    /// Checks values; `Err((key, expected))`.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let err = |k: &str, m: &str| Err((format!("tracker.{k}"), m.to_string()));
        if self.max_features == 0 || self.max_features > 4096 {
            return err("max_features", "expected 1..=4096 features per camera");
        }
        if self.min_features > self.max_features {
            return err("min_features", "expected at most max_features");
        }
        if self.klt_window < 3 || self.klt_window > 63 || self.klt_window.is_multiple_of(2) {
            return err("klt_window", "expected an odd window side in 3..=63");
        }
        if self.pyramid_levels == 0 || self.pyramid_levels > 12 {
            return err("pyramid_levels", "expected 1..=12 levels");
        }
        if !(5..=31).contains(&self.anchor_window) || self.anchor_window.is_multiple_of(2) {
            return err("anchor_window", "expected an odd window side in 5..=31");
        }
        if self.anchor_every == 0 || self.anchor_every > 100 {
            return err("anchor_every", "expected 1..=100 frames");
        }
        if self.klt_max_iterations == 0 {
            return err("klt_max_iterations", "expected at least 1");
        }
        if !(self.fb_threshold_px.is_finite() && self.fb_threshold_px >= 0.0) {
            return err("fb_threshold_px", "expected pixels >= 0 (0 disables)");
        }
        if !(self.max_residual.is_finite() && self.max_residual > 0.0) {
            return err("max_residual", "expected a positive grey-level residual");
        }
        if !(self.min_distance_px.is_finite() && self.min_distance_px >= 1.0) {
            return err("min_distance_px", "expected at least 1 pixel");
        }
        if !(self.quality_level > 0.0 && self.quality_level < 1.0) {
            return err("quality_level", "expected a fraction in (0, 1)");
        }
        Ok(())
    }
}

/// How the scale of a new keyframe pair is measured against the previous
/// keyframe's structure (see `odometry` module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ScaleMethod {
    /// The paper's: ratio of the points triangulated from (K_prev -> K) and
    /// from (K -> c), `geometry::scale::scale_ratio`.
    #[default]
    Ratio,
    /// Resection: the known points re-projected into c, linear in the scale
    /// (what every non-keyframe frame set uses).
    Resection,
}

/// `[odometry]`: keyframes, scale propagation and re-initialisation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OdometryConfig {
    /// A frame set becomes a keyframe when the median rotation-compensated
    /// parallax to the current keyframe exceeds this, degrees.
    pub keyframe_parallax_deg: f64,
    /// The same for the first keyframe pair after a (re)start, whose frame
    /// sets have no structure for their scale yet (kept short).
    pub first_keyframe_parallax_deg: f64,
    /// ... or when the inliers tracked since the keyframe fall below this
    /// fraction of the keyframe's features.
    pub keyframe_min_tracked_ratio: f64,
    /// Points are triangulated only with rays at least this far apart, degrees.
    pub min_triangulation_deg: f64,
    /// Bearing noise assumed for triangulation and scale weights, pixels.
    pub bearing_sigma_px: f64,
    /// Keyframe scale measurement.
    pub scale_method: ScaleMethod,
    /// Consecutive failed motion estimates before the trajectory is
    /// re-initialised (`reset_counter` += 1).
    pub max_failures: u32,
    /// Features (all cameras) needed to start or restart a trajectory.
    pub min_init_features: u32,
}

impl Default for OdometryConfig {
    fn default() -> Self {
        Self {
            keyframe_parallax_deg: 3.0,
            first_keyframe_parallax_deg: 1.5,
            keyframe_min_tracked_ratio: 0.6,
            min_triangulation_deg: 1.0,
            bearing_sigma_px: 0.5,
            scale_method: ScaleMethod::Ratio,
            max_failures: 5,
            min_init_features: 60,
        }
    }
}

impl OdometryConfig {
    pub fn validate(&self) -> Result<(), (String, String)> {
        let err = |k: &str, m: &str| Err((format!("odometry.{k}"), m.to_string()));
        if !(self.keyframe_parallax_deg > 0.0 && self.keyframe_parallax_deg <= 45.0) {
            return err("keyframe_parallax_deg", "expected degrees in (0, 45]");
        }
        if !(self.first_keyframe_parallax_deg > 0.0 && self.first_keyframe_parallax_deg <= 45.0) {
            return err("first_keyframe_parallax_deg", "expected degrees in (0, 45]");
        }
        if !(self.keyframe_min_tracked_ratio >= 0.0 && self.keyframe_min_tracked_ratio < 1.0) {
            return err(
                "keyframe_min_tracked_ratio",
                "expected a fraction in [0, 1)",
            );
        }
        if !(self.min_triangulation_deg > 0.0 && self.min_triangulation_deg < 45.0) {
            return err("min_triangulation_deg", "expected degrees in (0, 45)");
        }
        if !(self.bearing_sigma_px > 0.0 && self.bearing_sigma_px.is_finite()) {
            return err("bearing_sigma_px", "expected a positive number of pixels");
        }
        if self.max_failures == 0 {
            return err("max_failures", "expected at least 1");
        }
        if self.min_init_features < 5 {
            return err("min_init_features", "expected at least 5");
        }
        Ok(())
    }
}

/// `[threads]`: queues, per-stage budgets, CPU pinning and real-time
/// priorities (applied by `crate::service::threads`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ThreadsConfig {
    /// Offline queue depth between stages (frame sets in flight per stage).
    pub queue_depth: u32,
    /// Per-frame-set budget of a tracking worker, milliseconds: a frame set
    /// over it is counted in `over_budget` (realtime mode drops the oldest
    /// waiting work instead of queueing it).
    pub tracking_budget_ms: f64,
    /// Same for the estimation stage.
    pub estimation_budget_ms: f64,
    /// Same for publishing (all sinks together).
    pub publish_budget_ms: f64,
    /// CPU of tracking worker `k`: `cpus_tracking[k % len]`; empty: any CPU.
    pub cpus_tracking: Vec<u32>,
    /// CPU of the capture/source (driver) thread; unset: any CPU.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cpu_source: Option<u32>,
    /// CPU of the estimation thread; unset: any CPU.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cpu_estimation: Option<u32>,
    /// CPU of the publish thread; unset: any CPU.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cpu_publish: Option<u32>,
    /// CPU of the bundle-adjustment thread; unset: any CPU.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cpu_bundle_adjustment: Option<u32>,
    /// SCHED_FIFO priority (1..=99) of the source thread; 0: normal scheduling.
    pub rt_priority_source: u32,
    /// Same for every tracking worker.
    pub rt_priority_tracking: u32,
    /// Same for the estimation thread.
    pub rt_priority_estimation: u32,
    /// Same for the publish thread.
    pub rt_priority_publish: u32,
    /// Same for the bundle-adjustment thread (keep it below the estimation
    /// thread's: it must never delay a pose).
    pub rt_priority_bundle_adjustment: u32,
    /// Lock the process's memory (`mlockall`): no page faults on the
    /// real-time path. Needs `LimitMEMLOCK` (the systemd unit sets it).
    pub lock_memory: bool,
}

/// Highest CPU number accepted in `[threads]` (the kernel's `CPU_SETSIZE`).
pub const MAX_CPU: u32 = 1023;

impl Default for ThreadsConfig {
    fn default() -> Self {
        Self {
            queue_depth: 4,
            tracking_budget_ms: 20.0,
            estimation_budget_ms: 20.0,
            publish_budget_ms: 5.0,
            cpus_tracking: Vec::new(),
            cpu_source: None,
            cpu_estimation: None,
            cpu_publish: None,
            cpu_bundle_adjustment: None,
            rt_priority_source: 0,
            rt_priority_tracking: 0,
            rt_priority_estimation: 0,
            rt_priority_publish: 0,
            rt_priority_bundle_adjustment: 0,
            lock_memory: false,
        }
    }
}

impl ThreadsConfig {
    pub fn validate(&self) -> Result<(), (String, String)> {
        let err = |k: &str, m: &str| Err((format!("threads.{k}"), m.to_string()));
        if self.queue_depth == 0 || self.queue_depth > 64 {
            return err("queue_depth", "expected 1..=64");
        }
        for (k, v) in [
            ("tracking_budget_ms", self.tracking_budget_ms),
            ("estimation_budget_ms", self.estimation_budget_ms),
            ("publish_budget_ms", self.publish_budget_ms),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return err(k, "expected a positive number of milliseconds");
            }
        }
        if self.cpus_tracking.len() > crate::pipeline::MAX_CAMERAS {
            return err("cpus_tracking", "expected at most one CPU per camera (8)");
        }
        if self.cpus_tracking.iter().any(|&c| c > MAX_CPU) {
            return err("cpus_tracking", "expected CPU numbers in 0..=1023");
        }
        for (k, v) in [
            ("cpu_source", self.cpu_source),
            ("cpu_estimation", self.cpu_estimation),
            ("cpu_publish", self.cpu_publish),
            ("cpu_bundle_adjustment", self.cpu_bundle_adjustment),
        ] {
            if v.is_some_and(|c| c > MAX_CPU) {
                return err(k, "expected a CPU number in 0..=1023");
            }
        }
        for (k, v) in [
            ("rt_priority_source", self.rt_priority_source),
            ("rt_priority_tracking", self.rt_priority_tracking),
            ("rt_priority_estimation", self.rt_priority_estimation),
            ("rt_priority_publish", self.rt_priority_publish),
            (
                "rt_priority_bundle_adjustment",
                self.rt_priority_bundle_adjustment,
            ),
        ] {
            if v > 99 {
                return err(
                    k,
                    "expected a SCHED_FIFO priority in 1..=99, or 0 for normal",
                );
            }
        }
        Ok(())
    }
}

/// Everything the pipeline needs besides the rig.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PipelineOptions {
    pub estimator: EstimatorConfig,
    pub tracker: TrackerConfig,
    pub odometry: OdometryConfig,
    pub threads: ThreadsConfig,
}

impl PipelineOptions {
    /// Checks every table; `Err((key, expected))`.
    pub fn validate(&self) -> Result<(), (String, String)> {
        self.estimator.ba.validate()?;
        self.tracker.validate()?;
        self.odometry.validate()?;
        self.threads.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Tables {
        #[serde(default)]
        tracker: TrackerConfig,
        #[serde(default)]
        odometry: OdometryConfig,
        #[serde(default)]
        threads: ThreadsConfig,
    }

    #[test]
    fn defaults_are_valid_and_match_the_tracker() {
        let o = PipelineOptions::default();
        assert_eq!(o.validate(), Ok(()));
        // The service's only departures from the tracker's own defaults: no
        // forward-backward check, and 5 pyramid levels (TrackerConfig::default).
        let mut t = TrackerOptions::default();
        t.klt.fb_threshold_px = None;
        t.klt.levels = 5;
        assert_eq!(o.tracker.tracker_options(), t);
        let mut c = o.tracker.clone();
        c.fb_threshold_px = 0.5;
        c.pyramid_levels = 3;
        assert_eq!(c.tracker_options(), TrackerOptions::default());
    }

    #[test]
    fn tables_parse_and_reject_unknown_keys() {
        let t: Tables = toml::from_str(
            "[tracker]\nmax_features = 200\n[odometry]\nscale_method = \"ratio\"\n\
             [threads]\nqueue_depth = 2\ncpus_tracking = [0, 1]\ncpu_publish = 1\n\
             rt_priority_estimation = 20\n",
        )
        .unwrap();
        assert_eq!(t.tracker.max_features, 200);
        assert_eq!(
            t.tracker.min_features,
            TrackerConfig::default().min_features
        );
        assert_eq!(t.odometry.scale_method, ScaleMethod::Ratio);
        assert_eq!(t.threads.queue_depth, 2);
        assert_eq!(t.threads.cpus_tracking, [0, 1]);
        assert_eq!(t.threads.cpu_publish, Some(1));
        assert_eq!(t.threads.cpu_estimation, None);
        assert_eq!(t.threads.rt_priority_estimation, 20);
        assert!(toml::from_str::<Tables>("[threads]\ncpu_publish = -1\n").is_err());
        assert!(toml::from_str::<Tables>("[tracker]\nmax_featurez = 1\n").is_err());
        assert!(toml::from_str::<Tables>("[odometry]\nscale_method = \"magic\"\n").is_err());
    }

    #[test]
    fn bad_values_name_their_key() {
        let mut o = PipelineOptions::default();
        o.tracker.klt_window = 20;
        assert_eq!(o.validate().unwrap_err().0, "tracker.klt_window");
        let mut o = PipelineOptions::default();
        o.odometry.keyframe_parallax_deg = f64::NAN;
        assert_eq!(
            o.validate().unwrap_err().0,
            "odometry.keyframe_parallax_deg"
        );
        let mut o = PipelineOptions::default();
        o.threads.queue_depth = 0;
        assert_eq!(o.validate().unwrap_err().0, "threads.queue_depth");
        let mut o = PipelineOptions::default();
        o.threads.rt_priority_publish = 100;
        assert_eq!(o.validate().unwrap_err().0, "threads.rt_priority_publish");
        let mut o = PipelineOptions::default();
        o.threads.cpus_tracking = vec![0, 5000];
        assert_eq!(o.validate().unwrap_err().0, "threads.cpus_tracking");
        let mut o = PipelineOptions::default();
        o.threads.cpu_estimation = Some(1024);
        assert_eq!(o.validate().unwrap_err().0, "threads.cpu_estimation");
    }
}
