//! The service configuration (`config/spherevo.toml`): the rig's cameras
//! (see `crate::rig_file`) plus one table per module, each table's type
//! defined by the module it configures (`[estimator]`, `[tracker]`,
//! `[odometry]`, `[threads]`: `crate::pipeline`; `[publish]`:
//! `crate::publish`; `[trigger]`: `crate::camera`). This module only
//! assembles them, so it sits above them all and nothing below imports it.
//!
//! Every table rejects unknown keys, and every error names the file, the key
//! (as a path such as `cameras[1].distortion.k1`) and what was expected, so a
//! typo in a config on the flight computer is caught before take-off rather
//! than silently ignored. Parsing is two steps: serde checks shape and types,
//! then [`validate`](Config::validate) checks values (positive focal lengths,
//! orthonormal rotations, unique camera names, ...).

use std::path::Path;

use serde::{Deserialize, Serialize};

pub use crate::geometry::rig::{Rig, RigCamera};
pub use crate::pipeline::options::{ErrorKind, EstimatorConfig, RefineKind};
use crate::pipeline::PipelineOptions;
use crate::rig_file::{parse_toml, read_file, validate_cameras};
pub use crate::rig_file::{
    rig_to_toml, rows_of, CameraConfig, ConfigError, DistortionConfig, PixelFormat, RigConfig,
    BUILTIN_UAV_RIG,
};

/// The service configuration: the rig's cameras and the stage tables.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub cameras: Vec<CameraConfig>,
    /// Where the autopilot's IMU sits in the rig (`[imu]`, as in a rig file;
    /// `spherevo calibrate --out` writes it). Without it the IMU is not used
    /// by the estimation (the health line still reports it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imu: Option<crate::rig_file::ImuMount>,
    #[serde(default)]
    pub estimator: EstimatorConfig,
    #[serde(default)]
    pub tracker: crate::pipeline::TrackerConfig,
    #[serde(default)]
    pub odometry: crate::pipeline::OdometryConfig,
    #[serde(default)]
    pub threads: crate::pipeline::ThreadsConfig,
    #[serde(default)]
    pub publish: crate::publish::PublishConfig,
    #[serde(default)]
    pub trigger: crate::camera::TriggerConfig,
}

impl Config {
    pub fn from_toml_str(text: &str, file: &Path) -> Result<Self, ConfigError> {
        let cfg: Config = parse_toml(text, file)?;
        cfg.validate(file)?;
        Ok(cfg)
    }

    pub fn load(file: &Path) -> Result<Self, ConfigError> {
        Self::from_toml_str(&read_file(file)?, file)
    }

    /// A configuration around a rig with every other table at its default.
    pub fn with_rig(rig: RigConfig) -> Self {
        Self {
            cameras: rig.cameras,
            imu: rig.imu,
            estimator: EstimatorConfig::default(),
            tracker: Default::default(),
            odometry: Default::default(),
            threads: Default::default(),
            publish: Default::default(),
            trigger: Default::default(),
        }
    }

    pub fn validate(&self, file: &Path) -> Result<(), ConfigError> {
        validate_cameras(&self.cameras, file)?;
        if let Some(imu) = &self.imu {
            crate::rig_file::validate_imu(imu, file)?;
        }
        let e = &self.estimator;
        let err = |key: &str, message: &str| ConfigError {
            file: file.to_path_buf(),
            key: format!("estimator.{key}"),
            message: message.to_string(),
        };
        if !(e.ransac_threshold_px.is_finite() && e.ransac_threshold_px > 0.0) {
            return Err(err(
                "ransac_threshold_px",
                "expected a positive number of pixels",
            ));
        }
        if !(e.ransac_confidence > 0.0 && e.ransac_confidence < 1.0) {
            return Err(err("ransac_confidence", "expected a probability in (0, 1)"));
        }
        if e.ransac_max_iterations == 0 || e.ransac_min_iterations > e.ransac_max_iterations {
            return Err(err(
                "ransac_max_iterations",
                "expected max >= min iterations and max >= 1",
            ));
        }
        if e.min_inliers < 5 {
            return Err(err(
                "min_inliers",
                "expected at least 5 (the minimal sample)",
            ));
        }
        if !(e.initial_baseline_m.is_finite() && e.initial_baseline_m > 0.0) {
            return Err(err(
                "initial_baseline_m",
                "expected a positive length in metres",
            ));
        }
        // The estimator's own check of the options it is built with, its
        // fields reported under their keys.
        let rig = Rig::from_cameras(&self.cameras);
        if let Err(bad) = crate::pipeline::rig_motion::ransac_options(e, &rig).validate() {
            let (key, message) = match bad {
                crate::geometry::EstimateError::InvalidOption { field, reason } => {
                    (ransac_option_key(field), reason.to_string())
                }
                other => ("ransac_threshold_px", other.to_string()),
            };
            return Err(err(key, &message));
        }
        self.publish
            .validate()
            .map_err(|(key, message)| ConfigError {
                file: file.to_path_buf(),
                key,
                message,
            })?;
        self.trigger
            .validate()
            .map_err(|(key, message)| ConfigError {
                file: file.to_path_buf(),
                key,
                message,
            })?;
        PipelineOptions::from(self)
            .validate()
            .map_err(|(key, message)| ConfigError {
                file: file.to_path_buf(),
                key,
                message,
            })
    }
}

impl From<&Config> for PipelineOptions {
    /// The options of a service configuration (its `[estimator]`,
    /// `[tracker]`, `[odometry]` and `[threads]` tables).
    fn from(cfg: &Config) -> Self {
        Self {
            estimator: cfg.estimator.clone(),
            tracker: cfg.tracker.clone(),
            odometry: cfg.odometry.clone(),
            threads: cfg.threads.clone(),
        }
    }
}

impl PipelineOptions {
    /// The options of a service configuration (see the `From<&Config>`
    /// impl).
    pub fn from_config(cfg: &Config) -> Self {
        Self::from(cfg)
    }
}

/// The `[estimator]` key of a `RansacOptions` field (the fields the
/// config does not expose keep their names).
fn ransac_option_key(field: &'static str) -> &'static str {
    match field {
        "threshold_rad" => "ransac_threshold_px",
        "confidence" => "ransac_confidence",
        "min_iterations" => "ransac_min_iterations",
        "max_iterations" => "ransac_max_iterations",
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Rotation3;

    use super::*;

    fn p() -> &'static Path {
        Path::new("test.toml")
    }

    #[test]
    fn shipped_rigs_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("config");
        for name in ["rig-uav.toml", "rig-van.toml"] {
            let rig = RigConfig::load(&dir.join(name)).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(rig.cameras.len(), 3, "{name}");
        }
        let cfg = Config::load(&dir.join("spherevo.toml")).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(cfg.cameras.len(), 3);
        // The commented example states the defaults: keep them in step.
        assert_eq!(cfg.estimator, EstimatorConfig::default());
        assert_eq!(cfg.tracker, crate::pipeline::TrackerConfig::default());
        assert_eq!(cfg.odometry, crate::pipeline::OdometryConfig::default());
        assert_eq!(cfg.threads, crate::pipeline::ThreadsConfig::default());
        assert_eq!(cfg.publish, crate::publish::PublishConfig::default());
        let rig = Rig::builtin_uav();
        assert_eq!(rig.cameras[0].r_rig_cam, Rotation3::identity());
    }

    #[test]
    fn unknown_key_is_named() {
        let text = BUILTIN_UAV_RIG.replacen("fx =", "fxx = 1.0\nfx =", 1);
        let e = RigConfig::from_toml_str(&text, p()).unwrap_err();
        assert!(e.key.starts_with("cameras[0]"), "{e}");
        assert!(e.message.contains("fxx"), "{e}");
        assert!(e.to_string().contains("test.toml"), "{e}");
    }

    #[test]
    fn wrong_type_is_named() {
        let text = BUILTIN_UAV_RIG.replacen("width = 640", "width = \"wide\"", 1);
        let e = RigConfig::from_toml_str(&text, p()).unwrap_err();
        assert_eq!(e.key, "cameras[0].width", "{e}");
        assert!(e.message.contains("u32"), "{e}");
    }

    #[test]
    fn bad_rotation_is_rejected() {
        let text = BUILTIN_UAV_RIG.replacen(
            "rotation_rig_cam = [[1.0, 0.0, 0.0]",
            "rotation_rig_cam = [[2.0, 0.0, 0.0]",
            1,
        );
        let e = RigConfig::from_toml_str(&text, p()).unwrap_err();
        assert_eq!(e.key, "cameras[0].rotation_rig_cam", "{e}");
    }

    #[test]
    fn unknown_distortion_model_is_named() {
        let text = BUILTIN_UAV_RIG.replacen("model = \"radtan\"", "model = \"fancy\"", 1);
        let e = RigConfig::from_toml_str(&text, p()).unwrap_err();
        assert!(e.key.contains("distortion"), "{e}");
        assert!(e.message.contains("fancy"), "{e}");
    }

    /// A threshold that passes the pixel check but gives no usable angle
    /// (1e-323 px / 380 px underflows to 0) is caught by the estimator's
    /// own option check and reported under its key; the default passes.
    #[test]
    fn estimator_option_check_is_reported_under_its_key() {
        let text = format!("{BUILTIN_UAV_RIG}\n[estimator]\nransac_threshold_px = 1e-323\n");
        let e = Config::from_toml_str(&text, p()).unwrap_err();
        assert_eq!(e.key, "estimator.ransac_threshold_px", "{e}");
        assert!(e.message.contains("positive"), "{e}");
        assert!(Config::from_toml_str(BUILTIN_UAV_RIG, p()).is_ok());
        assert_eq!(
            EstimatorConfig::default().ransac_threshold_px,
            crate::geometry::ransac::DEFAULT_THRESHOLD_PX
        );
    }

    #[test]
    fn bad_estimator_value_is_named() {
        let text = format!("{BUILTIN_UAV_RIG}\n[estimator]\nransac_confidence = 1.5\n");
        let e = Config::from_toml_str(&text, p()).unwrap_err();
        assert_eq!(e.key, "estimator.ransac_confidence", "{e}");
        let text = format!("{BUILTIN_UAV_RIG}\n[estimator]\nerror = \"sampson\"\n");
        let e = Config::from_toml_str(&text, p()).unwrap_err();
        assert_eq!(e.key, "estimator.error", "{e}");
    }

    #[test]
    fn bundle_adjustment_keys_are_checked_and_named() {
        let text = format!("{BUILTIN_UAV_RIG}\n[estimator.ba]\nwindow = 6\nloss = \"cauchy\"\n");
        let cfg = Config::from_toml_str(&text, p()).unwrap();
        assert_eq!(cfg.estimator.ba.window, 6);
        assert_eq!(cfg.estimator.ba.loss, crate::geometry::ba::LossKind::Cauchy);
        assert!(cfg.estimator.ba.enabled);
        let text = format!("{BUILTIN_UAV_RIG}\n[estimator.ba]\nwindoww = 6\n");
        let e = Config::from_toml_str(&text, p()).unwrap_err();
        assert_eq!(e.key, "estimator.ba.windoww", "{e}");
        assert!(e.message.contains("unknown field"), "{e}");
        let text = format!("{BUILTIN_UAV_RIG}\n[estimator.ba]\nloss = \"l2\"\n");
        let e = Config::from_toml_str(&text, p()).unwrap_err();
        assert_eq!(e.key, "estimator.ba.loss", "{e}");
        for (k, v) in [
            ("window", "2"),
            ("fixed_keyframes", "1"),
            ("iterations", "0"),
            ("loss_scale_px", "-1.0"),
            ("outlier_px", "nan"),
        ] {
            let text = format!("{BUILTIN_UAV_RIG}\n[estimator.ba]\n{k} = {v}\n");
            let e = Config::from_toml_str(&text, p()).unwrap_err();
            assert_eq!(e.key, format!("estimator.ba.{k}"), "{e}");
        }
    }

    #[test]
    fn missing_file_is_named() {
        let e = Config::load(Path::new("/nonexistent/spherevo.toml")).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/spherevo.toml"), "{e}");
    }

    #[test]
    fn malformed_toml_is_an_error() {
        let e = RigConfig::from_toml_str("[[cameras]\nname=", p()).unwrap_err();
        assert!(!e.message.is_empty());
    }

    #[test]
    fn a_control_character_is_an_error_with_its_line() {
        // Found by tests/fuzz_config.rs: a NUL byte gave an error with no message at all.
        let text = "[[cameras]]\nname = \"a\"\n\0\n";
        let e = RigConfig::from_toml_str(text, p()).unwrap_err();
        assert!(e.message.starts_with("line 3, column 1: "), "{e}");
        assert!(e.message.len() > "line 3, column 1: ".len(), "{e}");
    }

    #[test]
    fn round_trip_toml() {
        let rig = RigConfig::builtin_uav();
        let text = rig.to_toml_string();
        let back = RigConfig::from_toml_str(&text, p()).unwrap();
        assert_eq!(rig, back);
    }
}
