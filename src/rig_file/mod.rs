//! The rig file (`config/rig-*.toml`, and the `[[cameras]]` blocks of the
//! service configuration): each camera's device, image size, intrinsics,
//! distortion and mount, parsed with serde + toml and checked, and turned
//! into the geometric [`Rig`].
//!
//! Every table rejects unknown keys, and every error ([`ConfigError`]) names
//! the file, the key (as a path such as `cameras[1].distortion.k1`) and what
//! was expected. Parsing is two steps: serde checks shape and types, then
//! [`validate_cameras`] checks values (positive focal lengths, orthonormal
//! rotations, camera 0's rotation the identity, unique names, ...). The
//! service configuration (`crate::config`) reuses the parser and the checks.

use std::fmt;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use crate::geometry::camera::{CameraModel, Distortion};
use crate::geometry::rig::{Rig, RigCamera};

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

/// Where the IMU sits in the rig: the optional `[imu]` block of a rig file
/// (frames and clock: `crate::stream::imu`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImuMount {
    /// `R_rig_imu`, row-major: maps IMU-frame vectors into the rig frame.
    pub rotation_rig_imu: [[f64; 3]; 3],
    /// Camera-IMU time offset `d`, milliseconds: a sample stamped `t` was
    /// taken at camera time `t + d`.
    #[serde(default)]
    pub time_offset_ms: f64,
}

impl ImuMount {
    /// `R_rig_imu` as a rotation (validated by [`RigConfig::from_toml_str`]).
    pub fn r_rig_imu(&self) -> Rotation3<f64> {
        Rotation3::from_matrix_unchecked(matrix_from_rows(&self.rotation_rig_imu))
    }
}

/// A rig file: its cameras, and where the IMU sits if there is one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigConfig {
    #[serde(rename = "cameras")]
    pub cameras: Vec<CameraConfig>,
    /// The `[imu]` block; `None` when the rig file has none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imu: Option<ImuMount>,
}

/// Parses TOML text into `T`, reporting the key path of any error.
pub fn parse_toml<T: for<'de> Deserialize<'de>>(text: &str, file: &Path) -> Result<T, ConfigError> {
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

pub fn read_file(file: &Path) -> Result<String, ConfigError> {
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
        if let Some(imu) = &rig.imu {
            validate_imu(imu, file)?;
        }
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

/// Largest entry of `R_rig_cam - I` accepted for camera 0.
pub const CAMERA0_ROTATION_TOLERANCE: f64 = 1e-6;

/// Checks the values of a rig's cameras; the error names the file and the
/// key (`cameras[i].fx`, ...).
pub fn validate_cameras(cameras: &[CameraConfig], file: &Path) -> Result<(), ConfigError> {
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
        // The rig frame is camera 0's frame: the MAVLink mount default, the
        // calibration of the other cameras' rotations and the simulator's
        // world all rely on it.
        let r_first = (m - Matrix3::identity()).abs().max();
        if i == 0 && !(r_first <= CAMERA0_ROTATION_TOLERANCE) {
            return Err(err(
                key("rotation_rig_cam"),
                format!(
                    "expected the identity for camera 0 (the rig frame is camera 0's frame), \
                     within {CAMERA0_ROTATION_TOLERANCE:e}; found an entry {r_first:.3e} off"
                ),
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

/// Checks the `[imu]` block: a proper rotation and a finite offset under 1 s.
pub fn validate_imu(imu: &ImuMount, file: &Path) -> Result<(), ConfigError> {
    let err = |key: &str, message: &str| ConfigError {
        file: file.to_path_buf(),
        key: key.to_string(),
        message: message.to_string(),
    };
    let m = matrix_from_rows(&imu.rotation_rig_imu);
    let orth = (m.transpose() * m - Matrix3::identity()).abs().max();
    if !m.iter().all(|v| v.is_finite()) || orth > 1e-6 || (m.determinant() - 1.0).abs() > 1e-6 {
        return Err(err(
            "imu.rotation_rig_imu",
            "expected a proper rotation matrix (3 rows, orthonormal within 1e-6, determinant +1)",
        ));
    }
    if !(imu.time_offset_ms.is_finite() && imu.time_offset_ms.abs() < 1000.0) {
        return Err(err(
            "imu.time_offset_ms",
            "expected a finite offset under 1000 ms",
        ));
    }
    Ok(())
}

fn matrix_from_rows(rows: &[[f64; 3]; 3]) -> Matrix3<f64> {
    Matrix3::from_fn(|r, c| rows[r][c])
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
}

/// Writes rig cameras, and the `[imu]` block if given, back as rig TOML
/// (for `calibrate --out`).
pub fn rig_to_toml(cameras: &[CameraConfig], imu: Option<&ImuMount>) -> String {
    RigConfig {
        cameras: cameras.to_vec(),
        imu: imu.copied(),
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

    #[test]
    fn rig_to_toml_keeps_the_imu_block() {
        let rig = RigConfig::builtin_uav();
        let imu = ImuMount {
            rotation_rig_imu: rows_of(&Rotation3::from_euler_angles(0.1, 0.2, -0.3)),
            time_offset_ms: 4.75,
        };
        let text = rig_to_toml(&rig.cameras, Some(&imu));
        let back = RigConfig::from_toml_str(&text, Path::new("x.toml")).unwrap();
        assert_eq!(back.imu, Some(imu));
        let none = RigConfig::from_toml_str(&rig_to_toml(&rig.cameras, None), Path::new("x"));
        assert_eq!(none.unwrap().imu, None);
    }

    fn p() -> &'static Path {
        Path::new("rig-test.toml")
    }

    const IDENTITY_ROWS: &str =
        "rotation_rig_cam = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]";

    #[test]
    fn camera_0_must_be_the_rig_frame() {
        assert!(BUILTIN_UAV_RIG.contains(IDENTITY_ROWS));
        // Camera 0 turned by 90 degrees about y: a proper rotation, but not the rig frame.
        let text = BUILTIN_UAV_RIG.replacen(
            IDENTITY_ROWS,
            "rotation_rig_cam = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]",
            1,
        );
        let e = RigConfig::from_toml_str(&text, p()).unwrap_err();
        assert_eq!(e.key, "cameras[0].rotation_rig_cam", "{e}");
        assert!(e.to_string().contains("rig-test.toml"), "{e}");
        assert!(e.message.contains("camera 0"), "{e}");
        // Within the tolerance (rounding of a written rig) it is accepted.
        let mut rig = RigConfig::builtin_uav();
        let t = 1e-8_f64;
        let r = Rotation3::from_axis_angle(&Vector3::z_axis(), t);
        rig.cameras[0].rotation_rig_cam = rows_of(&r);
        assert_eq!(validate_cameras(&rig.cameras, p()), Ok(()));
        // The other cameras may be turned any way.
        assert_ne!(
            rig.cameras[1].rotation_rig_cam,
            rig.cameras[0].rotation_rig_cam
        );
        let r = Rotation3::from_axis_angle(&Vector3::z_axis(), 1e-3);
        rig.cameras[0].rotation_rig_cam = rows_of(&r);
        let e = validate_cameras(&rig.cameras, p()).unwrap_err();
        assert_eq!(e.key, "cameras[0].rotation_rig_cam", "{e}");
    }
}
