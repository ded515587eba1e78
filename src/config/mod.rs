//! Configuration files: the rig (`config/rig-*.toml`) and the service
//! (`config/spherevo.toml`), parsed with serde + toml.
//!
//! Every table rejects unknown keys, and every error names the file, the key
//! (as a path such as `cameras[1].distortion.k1`) and what was expected, so a
//! typo in a config on the flight computer is caught before take-off rather
//! than silently ignored. Parsing is two steps: serde checks shape and types,
//! then [`validate`](Config::validate) checks values (positive focal lengths,
//! orthonormal rotations, unique camera names, ...).

use std::fmt;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use crate::geometry::camera::{CameraModel, Distortion};

/// A configuration error: which file, which key, what was wrong.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    pub file: PathBuf,
    /// Dotted key path, e.g. `cameras[1].fx`; empty for whole-file errors.
    pub key: String,
    pub message: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.key.is_empty() {
            write!(f, "{}: {}", self.file.display(), self.message)
        } else {
            write!(
                f,
                "{}: key `{}`: {}",
                self.file.display(),
                self.key,
                self.message
            )
        }
    }
}

impl std::error::Error for ConfigError {}

/// Lens distortion as written in TOML: `model = "radtan" | "equidistant" | "none"`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "lowercase", deny_unknown_fields)]
pub enum DistortionConfig {
    None,
    Radtan {
        k1: f64,
        k2: f64,
        p1: f64,
        p2: f64,
        #[serde(default)]
        k3: f64,
    },
    Equidistant {
        k1: f64,
        k2: f64,
        k3: f64,
        k4: f64,
    },
}

/// Pixel formats the capture side accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "UPPERCASE")]
pub enum PixelFormat {
    /// 8-bit mono (V4L2 `GREY`).
    #[default]
    Grey,
    /// YUYV 4:2:2; the luma plane is used.
    Yuyv,
}

/// One camera of the rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    pub name: String,
    /// V4L2 device path (`/dev/video0`, `/dev/v4l/by-id/...`); unused offline.
    #[serde(default)]
    pub device: Option<String>,
    pub width: u32,
    pub height: u32,
    #[serde(default = "default_fps")]
    pub fps: f64,
    #[serde(default)]
    pub pixel_format: PixelFormat,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: DistortionConfig,
    /// `R_rig_cam`, row-major: maps camera-frame vectors into the rig frame.
    pub rotation_rig_cam: [[f64; 3]; 3],
    /// Camera centre in the rig frame, metres. Used by the simulator and the
    /// generalized refinement; the spherical model ignores it.
    pub translation_rig_cam_m: [f64; 3],
}

fn default_fps() -> f64 {
    30.0
}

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
    pub ba: crate::pipeline::bundle::BaConfig,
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

/// A rig file: its cameras only.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigConfig {
    #[serde(rename = "cameras")]
    pub cameras: Vec<CameraConfig>,
}

/// The service configuration: the rig's cameras and the stage tables.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub cameras: Vec<CameraConfig>,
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

/// Parses TOML text into `T`, reporting the key path of any error.
fn parse_toml<T: for<'de> Deserialize<'de>>(text: &str, file: &Path) -> Result<T, ConfigError> {
    let de = toml::Deserializer::new(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let key = e.path().to_string();
        let inner = e.into_inner();
        let mut message = inner.message().trim().to_string();
        if message.is_empty() {
            // Some syntax errors (a control character, say) carry no message of their own.
            message = "invalid TOML".to_string();
        }
        if let Some(span) = inner.span() {
            let (line, column) = line_column(text, span.start);
            message = format!("line {line}, column {column}: {message}");
        }
        ConfigError {
            file: file.to_path_buf(),
            key: if key == "." { String::new() } else { key },
            message,
        }
    })
}

/// 1-based line and column (in characters) of byte offset `at` of `text`.
fn line_column(text: &str, at: usize) -> (usize, usize) {
    let mut at = at.min(text.len());
    while !text.is_char_boundary(at) {
        at -= 1;
    }
    let before = &text[..at];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, column)
}

fn read_file(file: &Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(file).map_err(|e| ConfigError {
        file: file.to_path_buf(),
        key: String::new(),
        message: format!("cannot read: {e}"),
    })
}

impl RigConfig {
    pub fn from_toml_str(text: &str, file: &Path) -> Result<Self, ConfigError> {
        let rig: RigConfig = parse_toml(text, file)?;
        validate_cameras(&rig.cameras, file)?;
        Ok(rig)
    }

    pub fn load(file: &Path) -> Result<Self, ConfigError> {
        Self::from_toml_str(&read_file(file)?, file)
    }

    /// The built-in rig of the paper (front, side, rear), as shipped in
    /// `config/rig-uav.toml`.
    pub fn builtin_uav() -> Self {
        Self::from_toml_str(BUILTIN_UAV_RIG, Path::new("<built-in rig-uav.toml>"))
            .expect("the built-in rig parses: covered by a unit test")
    }

    pub fn to_toml_string(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }
}

/// `config/rig-uav.toml`, embedded so the built-in flight needs no files.
pub const BUILTIN_UAV_RIG: &str = include_str!("../../config/rig-uav.toml");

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
        if let Err(bad) = crate::geometry::rig_motion::ransac_options(e, &rig).validate() {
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
        crate::pipeline::PipelineOptions::from_config(self)
            .validate()
            .map_err(|(key, message)| ConfigError {
                file: file.to_path_buf(),
                key,
                message,
            })
    }
}

fn validate_cameras(cameras: &[CameraConfig], file: &Path) -> Result<(), ConfigError> {
    let err = |key: String, message: String| ConfigError {
        file: file.to_path_buf(),
        key,
        message,
    };
    if cameras.is_empty() {
        return Err(err(
            "cameras".into(),
            "expected at least one [[cameras]] block".into(),
        ));
    }
    if cameras.len() > 8 {
        return Err(err("cameras".into(), "expected at most 8 cameras".into()));
    }
    for (i, c) in cameras.iter().enumerate() {
        let key = |k: &str| format!("cameras[{i}].{k}");
        if c.name.trim().is_empty() {
            return Err(err(key("name"), "expected a non-empty name".into()));
        }
        if cameras[..i].iter().any(|o| o.name == c.name) {
            return Err(err(
                key("name"),
                format!("duplicate camera name `{}`", c.name),
            ));
        }
        if c.width < 16 || c.height < 16 || c.width > 8192 || c.height > 8192 {
            return Err(err(
                key("width"),
                "expected width and height between 16 and 8192 pixels".into(),
            ));
        }
        if !(c.fps.is_finite() && c.fps > 0.0 && c.fps <= 1000.0) {
            return Err(err(key("fps"), "expected a frame rate in (0, 1000]".into()));
        }
        for (k, v) in [("fx", c.fx), ("fy", c.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(err(
                    key(k),
                    "expected a positive focal length in pixels".into(),
                ));
            }
        }
        for (k, v, lim) in [("cx", c.cx, c.width), ("cy", c.cy, c.height)] {
            if !(v.is_finite() && v >= 0.0 && v <= lim as f64) {
                return Err(err(
                    key(k),
                    format!("expected a principal point inside the image (0..{lim})"),
                ));
            }
        }
        let coeffs: Vec<f64> = match c.distortion {
            DistortionConfig::None => vec![],
            DistortionConfig::Radtan { k1, k2, p1, p2, k3 } => vec![k1, k2, p1, p2, k3],
            DistortionConfig::Equidistant { k1, k2, k3, k4 } => vec![k1, k2, k3, k4],
        };
        if coeffs.iter().any(|v| !v.is_finite() || v.abs() > 10.0) {
            return Err(err(
                key("distortion"),
                "expected finite distortion coefficients of magnitude < 10".into(),
            ));
        }
        let m = matrix_from_rows(&c.rotation_rig_cam);
        let orth = (m.transpose() * m - Matrix3::identity()).abs().max();
        if !m.iter().all(|v| v.is_finite()) || orth > 1e-6 || (m.determinant() - 1.0).abs() > 1e-6 {
            return Err(err(
                key("rotation_rig_cam"),
                "expected a proper rotation matrix (3 rows, orthonormal within 1e-6, determinant +1)"
                    .into(),
            ));
        }
        if c.translation_rig_cam_m
            .iter()
            .any(|v| !v.is_finite() || v.abs() > 100.0)
        {
            return Err(err(
                key("translation_rig_cam_m"),
                "expected a finite offset in metres".into(),
            ));
        }
    }
    Ok(())
}

fn matrix_from_rows(rows: &[[f64; 3]; 3]) -> Matrix3<f64> {
    Matrix3::from_fn(|r, c| rows[r][c])
}

/// One camera of the rig, ready for geometry: its model and its pose in the rig.
#[derive(Debug, Clone, PartialEq)]
pub struct RigCamera {
    pub name: String,
    pub model: CameraModel,
    /// `R_rig_cam`: camera-frame vectors into the rig frame.
    pub r_rig_cam: Rotation3<f64>,
    /// Camera centre in the rig frame, metres.
    pub t_rig_cam: Vector3<f64>,
}

/// The rig in geometric form (validated config).
#[derive(Debug, Clone, PartialEq)]
pub struct Rig {
    pub cameras: Vec<RigCamera>,
}

impl Rig {
    pub fn from_cameras(cameras: &[CameraConfig]) -> Self {
        let cameras = cameras
            .iter()
            .map(|c| RigCamera {
                name: c.name.clone(),
                model: CameraModel {
                    width: c.width,
                    height: c.height,
                    fx: c.fx,
                    fy: c.fy,
                    cx: c.cx,
                    cy: c.cy,
                    distortion: match c.distortion {
                        DistortionConfig::None => Distortion::None,
                        DistortionConfig::Radtan { k1, k2, p1, p2, k3 } => {
                            Distortion::RadTan { k1, k2, p1, p2, k3 }
                        }
                        DistortionConfig::Equidistant { k1, k2, k3, k4 } => {
                            Distortion::Equidistant { k1, k2, k3, k4 }
                        }
                    },
                },
                r_rig_cam: Rotation3::from_matrix_unchecked(matrix_from_rows(&c.rotation_rig_cam)),
                t_rig_cam: Vector3::from(c.translation_rig_cam_m),
            })
            .collect();
        Self { cameras }
    }

    pub fn builtin_uav() -> Self {
        Self::from_cameras(&RigConfig::builtin_uav().cameras)
    }

    /// Camera centres in the rig frame (for generalized estimators).
    pub fn centres_rig(&self) -> Vec<Vector3<f64>> {
        self.cameras.iter().map(|c| c.t_rig_cam).collect()
    }

    /// Mean focal length over the cameras, pixels.
    pub fn mean_focal_px(&self) -> f64 {
        let n = self.cameras.len().max(1) as f64;
        self.cameras
            .iter()
            .map(|c| 0.5 * (c.model.fx + c.model.fy))
            .sum::<f64>()
            / n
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

/// Writes rig cameras back as rig TOML (for `calibrate --out`).
pub fn rig_to_toml(cameras: &[CameraConfig]) -> String {
    RigConfig {
        cameras: cameras.to_vec(),
    }
    .to_toml_string()
}

/// Row-major array of a rotation matrix, for writing configs.
pub fn rows_of(r: &Rotation3<f64>) -> [[f64; 3]; 3] {
    let m = r.matrix();
    [
        [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
        [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
        [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
    ]
}

#[cfg(test)]
mod tests {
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
