//! Calibration of `R_rig_cam` of every camera from motion alone (paper
//! Sec. III-B), on a stream of frame sets (a bag, the renderer).
//!
//! # Method
//! 1. **Tracking.** Every camera runs its own [`Tracker`] (Shi-Tomasi +
//!    pyramidal KLT); every live feature is unprojected by that camera's
//!    intrinsics into a bearing **in its own camera frame**
//!    (`bearing_cam = model.unproject(pixel)`). The rig's rotations are not
//!    used anywhere in the estimate.
//! 2. **Frame pairs.** A frame set becomes an open *start* every `stride`
//!    frame sets. For every new frame set `c` and every open start `s`, the
//!    reference camera's rotation `A = R_c_s` (camera 0's own frame, which is
//!    the rig frame) is estimated from the features tracked from `s` to `c`
//!    (five-point RANSAC + refinement, [`CentralRelposeEstimator`]). As soon
//!    as its angle reaches `min_rotation_deg` the pair `(s, c)` is a
//!    *motion*: each other camera `k` estimates its own `B_k = R_c_s` from
//!    its own bearings in its own frame, and `(A, B_k)` is one measurement of
//!    camera `k`. A start is dropped without a motion when fewer than
//!    `min_tracks` features of camera 0 survive or after `max_gap` frame sets.
//!    Motions with a small rotation carry no information on `X` in
//!    `A X = X B` (their rotation vectors are mostly noise; the translation-
//!    rotation ambiguity of a narrow camera dominates), hence the threshold
//!    (default 3 deg, about 4-5 frame sets of the built-in flight at 30 fps).
//!    Longer pairs are worse here, not better: their larger translation biases
//!    every monocular rotation estimate (translation-rotation ambiguity, the
//!    paper's Fig. 4d), and the bias is amplified by the weakly observed
//!    rotation about the mostly vertical rotation axis.
//! 3. **Conjugacy check.** `B_k = X^T A X` has the same angle as `A`
//!    whatever `X` is, so a measurement whose angles differ by more than
//!    `max_angle_mismatch_deg` is a failed estimate and is discarded before
//!    the solver (it needs no `X`).
//! 4. **Solve.** Per camera, `X_k = R_c0_ck` from Park-Martin's closed form
//!    and the robust (Huber, then truncated) refinement on SO(3)
//!    ([`calibrate_rotation`]); `R_rig_ck = R_rig_c0 X_k` with camera 0's
//!    rotation taken from the rig (the rig frame is camera 0's frame, so it
//!    is the identity for a rig that follows the convention).
//!
//! The residual of a measurement is the angle of `A^T X B X^T`; the report
//! gives its RMS per camera and pooled over all cameras.
//!
//! 5. **IMU.** When the frame sets carry IMU samples, every motion's rig
//!    rotation `A` is estimated again from all cameras' bearings in the rig
//!    frame (by the rotations just calibrated: a spherical camera, free of a
//!    narrow camera's translation-rotation ambiguity), and the motions
//!    (their frame times and `A`) and the samples are handed to
//!    [`calibrate_imu`](super::calibrate_imu), which finds `R_rig_imu`, the
//!    camera-IMU time offset and the gyro bias from the same `AX = XB`
//!    ([`CalibrationReport::imu`]; a failure there is reported in
//!    `imu_error` and does not fail the cameras' calibration).
//!
//! Offline code: snapshots of the open starts are copied (a few kB per
//! camera); nothing here runs in the flight loop.

use nalgebra::{Rotation3, Vector2, Vector3};

use crate::geometry::calib_rotation::{calibrate_rotation, refine_hand_eye_rotation};
use crate::geometry::camera::CameraModel;
use crate::geometry::ransac::{CentralRelposeEstimator, RansacOptions};
use crate::geometry::rig::Rig;
use crate::geometry::{rotation_angle_between_deg, EstimateError};
use crate::rig_file::{rows_of, RigConfig};
use crate::track::{TrackError, Tracker, TrackerOptions};

use super::calibrate_imu::{calibrate_imu, ImuCalibrateOptions, ImuCalibration, VisionMotion};
use super::{FrameSource, SourceError};
use crate::rig_file::ImuMount;
use crate::stream::ImuSample;

/// Parameters of the calibration (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrateOptions {
    /// Smallest rotation of the reference camera for a motion, degrees.
    pub min_rotation_deg: f64,
    /// Frame sets between two starts.
    pub stride: usize,
    /// Longest pair, frame sets.
    pub max_gap: usize,
    /// Fewest features tracked over a pair, per camera.
    pub min_tracks: usize,
    /// Largest `|angle(A) - angle(B)|` of a kept measurement, degrees.
    pub max_angle_mismatch_deg: f64,
    /// RANSAC inlier threshold in pixels (converted per camera by its focal
    /// length).
    pub ransac_threshold_px: f64,
    pub tracker: TrackerOptions,
    pub seed: u64,
    /// The camera-IMU calibration's parameters.
    pub imu: ImuCalibrateOptions,
}

impl Default for CalibrateOptions {
    fn default() -> Self {
        Self {
            min_rotation_deg: 3.0,
            stride: 2,
            max_gap: 45,
            min_tracks: 30,
            max_angle_mismatch_deg: 1.0,
            ransac_threshold_px: 1.5,
            tracker: TrackerOptions::default(),
            seed: 0x5eed,
            imu: ImuCalibrateOptions::default(),
        }
    }
}

/// Why the calibration failed.
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    #[error("the rig has {0} camera(s): calibration needs at least 2")]
    TooFewCameras(usize),
    #[error("camera {camera} ({name}): cannot track {width}x{height} images: {source}")]
    Tracker {
        camera: usize,
        name: String,
        width: u32,
        height: u32,
        source: TrackError,
    },
    #[error("frame set {frame}: {source}")]
    Source { frame: u64, source: SourceError },
    #[error(
        "camera {camera} ({name}): {measurements} usable motion(s) of at least {min_rotation_deg} \
         deg in {frame_sets} frame sets; cannot solve: {source}"
    )]
    Solve {
        camera: usize,
        name: String,
        measurements: usize,
        frame_sets: u64,
        min_rotation_deg: f64,
        source: EstimateError,
    },
}

/// The result for one camera.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraCalibration {
    pub name: String,
    /// Estimated `R_rig_cam` (camera 0: the rig's, it defines the rig frame).
    pub r_rig_cam: Rotation3<f64>,
    /// Motions used (camera 0: all motions).
    pub measurements: usize,
    /// Measurements discarded by the conjugacy check.
    pub rejected: usize,
    /// RMS `AX = XB` residual angle, degrees (`None` for camera 0).
    pub residual_deg: Option<f64>,
    /// Angle between the estimate and a reference rotation (ground truth),
    /// degrees; set by [`CalibrationReport::compare_with`].
    pub rotation_error_deg: Option<f64>,
}

/// The result of [`calibrate`].
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationReport {
    pub cameras: Vec<CameraCalibration>,
    /// RMS of the residual angles over every measurement of every camera.
    pub residual_deg: f64,
    pub frame_sets: u64,
    /// Mean rotation angle of the motions, degrees.
    pub mean_motion_deg: f64,
    pub options: CalibrateOptions,
    /// The camera-IMU calibration, when the frame sets carried IMU samples
    /// and it succeeded.
    pub imu: Option<ImuCalibration>,
    /// Why the camera-IMU calibration failed (IMU samples present).
    pub imu_error: Option<String>,
    /// IMU samples seen.
    pub imu_samples: usize,
}

impl CalibrationReport {
    /// Sets `rotation_error_deg` of every camera against `truth`'s rotations.
    pub fn compare_with(&mut self, truth: &Rig) {
        for (c, t) in self.cameras.iter_mut().zip(&truth.cameras) {
            c.rotation_error_deg = Some(rotation_angle_between_deg(&c.r_rig_cam, &t.r_rig_cam));
        }
    }

    /// Sets the IMU's `rotation_error_deg` against a reference `R_rig_imu`
    /// (a simulated bag's `[imu]` block).
    pub fn compare_imu_with(&mut self, r_rig_imu: &Rotation3<f64>) {
        if let Some(imu) = self.imu.as_mut() {
            imu.rotation_error_deg = Some(rotation_angle_between_deg(&imu.r_rig_imu, r_rig_imu));
        }
    }

    /// `rig` with the estimated rotations (everything else unchanged).
    pub fn calibrated_rig(&self, rig: &RigConfig) -> RigConfig {
        let mut out = rig.clone();
        for (c, est) in out.cameras.iter_mut().zip(&self.cameras) {
            c.rotation_rig_cam = rows_of(&est.r_rig_cam);
        }
        if let Some(imu) = &self.imu {
            out.imu = Some(ImuMount {
                rotation_rig_imu: rows_of(&imu.r_rig_imu),
                time_offset_ms: imu.time_offset_ms,
            });
        }
        out
    }

    /// The calibrate JSON object of `docs/contracts.md`:
    /// `{"cameras": [{"name", "rotation_error_deg", "measurements"}], "residual_deg",
    /// "imu"}`, `imu` being `null` without IMU samples, else `{"rotation_rig_imu"
    /// (rows), "time_offset_ms", "gyro_bias_rad_s", "measurements",
    /// "residual_deg", "rotation_error_deg", "samples"}` or `{"error",
    /// "samples"}`.
    pub fn to_json(&self) -> serde_json::Value {
        let cameras: Vec<_> = self
            .cameras
            .iter()
            .map(|c| {
                serde_json::json!({
                    "name": c.name,
                    "rotation_error_deg": c.rotation_error_deg,
                    "measurements": c.measurements,
                })
            })
            .collect();
        let imu = match (&self.imu, &self.imu_error) {
            (Some(c), _) => serde_json::json!({
                "rotation_rig_imu": rows_of(&c.r_rig_imu),
                "time_offset_ms": c.time_offset_ms,
                "gyro_bias_rad_s": c.gyro_bias_rad_s.as_slice(),
                "measurements": c.measurements,
                "residual_deg": c.residual_deg,
                "rotation_error_deg": c.rotation_error_deg,
                "samples": self.imu_samples,
            }),
            (None, Some(e)) => serde_json::json!({ "error": e, "samples": self.imu_samples }),
            (None, None) => serde_json::Value::Null,
        };
        serde_json::json!({
            "cameras": cameras,
            "residual_deg": self.residual_deg,
            "imu": imu,
        })
    }

    /// Human-readable summary.
    pub fn to_table(&self) -> String {
        let mut s = format!(
            "calibration from {} frame sets: motions of >= {} deg (mean {:.1} deg), \
             pooled residual {:.3} deg RMS\n",
            self.frame_sets, self.options.min_rotation_deg, self.mean_motion_deg, self.residual_deg
        );
        s.push_str("camera        motions  rejected  residual_deg  error_deg  R_rig_cam (rows)\n");
        for c in &self.cameras {
            let r = rows_of(&c.r_rig_cam);
            let fmt = |v: Option<f64>, d: usize| match v {
                Some(x) => format!("{x:.d$}"),
                None => "-".to_string(),
            };
            s.push_str(&format!(
                "{:<12}  {:>7}  {:>8}  {:>12}  {:>9}  [{}]\n",
                c.name,
                c.measurements,
                c.rejected,
                fmt(c.residual_deg, 3),
                fmt(c.rotation_error_deg, 3),
                r.iter()
                    .map(|row| format!("{:+.5} {:+.5} {:+.5}", row[0], row[1], row[2]))
                    .collect::<Vec<_>>()
                    .join("; ")
            ));
        }
        match (&self.imu, &self.imu_error) {
            (Some(c), _) => {
                let r = rows_of(&c.r_rig_imu);
                let err = c
                    .rotation_error_deg
                    .map_or("-".to_string(), |e| format!("{e:.3}"));
                s.push_str(&format!(
                    "imu: {} motions, {} samples, time offset {:+.3} ms, residual {:.3} deg RMS, \
                     error {err} deg, gyro bias [{:+.5} {:+.5} {:+.5}] rad/s, R_rig_imu [{}]\n",
                    c.measurements,
                    self.imu_samples,
                    c.time_offset_ms,
                    c.residual_deg,
                    c.gyro_bias_rad_s.x,
                    c.gyro_bias_rad_s.y,
                    c.gyro_bias_rad_s.z,
                    r.iter()
                        .map(|row| format!("{:+.5} {:+.5} {:+.5}", row[0], row[1], row[2]))
                        .collect::<Vec<_>>()
                        .join("; ")
                ));
            }
            (None, Some(e)) => s.push_str(&format!(
                "imu: {} samples, not calibrated: {e}\n",
                self.imu_samples
            )),
            (None, None) => {}
        }
        s
    }
}

/// One camera's live features in one frame set: `(id, bearing_cam)` sorted
/// by id; `None` when the camera delivered no usable image.
type Snapshot = Option<Vec<(u64, Vector3<f64>)>>;

/// An open start of a frame pair.
struct Start {
    frame: u64,
    timestamp_ns: u64,
    cameras: Vec<Snapshot>,
}

/// Per-camera tracking and relative rotation.
struct CameraState {
    tracker: Tracker,
    model: CameraModel,
    estimator: CentralRelposeEstimator,
    b_1: Vec<Vector3<f64>>,
    b_2: Vec<Vector3<f64>>,
}

impl CameraState {
    /// Features tracked from `start` to `now`: their bearings into `b_1`, `b_2`.
    fn matches(&mut self, start: &Snapshot, now: &Snapshot) -> usize {
        self.b_1.clear();
        self.b_2.clear();
        let (Some(s), Some(n)) = (start, now) else {
            return 0;
        };
        let (mut i, mut j) = (0, 0);
        while i < s.len() && j < n.len() {
            match s[i].0.cmp(&n[j].0) {
                std::cmp::Ordering::Less => i += 1,
                std::cmp::Ordering::Greater => j += 1,
                std::cmp::Ordering::Equal => {
                    self.b_1.push(s[i].1);
                    self.b_2.push(n[j].1);
                    i += 1;
                    j += 1;
                }
            }
        }
        self.b_1.len()
    }

    /// `R_now_start` in this camera's frame, if tracked and estimated.
    fn rotation(
        &mut self,
        start: &Snapshot,
        now: &Snapshot,
        min_tracks: usize,
    ) -> Option<Rotation3<f64>> {
        if self.matches(start, now) < min_tracks {
            return None;
        }
        match self.estimator.estimate(&self.b_1, &self.b_2) {
            Ok(e) if !e.pure_rotation => Some(e.pose.rotation),
            _ => None,
        }
    }
}

/// One camera's bearings matched over a motion: `(start, end)`, camera frame.
type CameraMatches = (Vec<Vector3<f64>>, Vec<Vector3<f64>>);

/// Step 5's vision rotations: each motion's rig rotation `R_c_s` estimated
/// from every camera's bearings at once, rotated into the rig frame by the
/// calibrated `R_rig_cam` (the spherical camera of the paper), which a
/// single narrow camera cannot match: its rotation estimate is biased by
/// the translation-rotation ambiguity, and the gyro has no such bias. A
/// motion whose rig estimate fails keeps camera 0's rotation.
fn rig_rotations(
    motions: &[VisionMotion],
    bearings: &[Vec<CameraMatches>],
    r_rig_cams: &[Rotation3<f64>],
    focal_px: f64,
    opts: &CalibrateOptions,
) -> Vec<VisionMotion> {
    let ransac = RansacOptions {
        max_iterations: 2000,
        final_iterations: 20,
        ..RansacOptions::default()
    }
    .with_threshold_px(opts.ransac_threshold_px, focal_px)
    .with_seed(opts.seed ^ 0x1bad);
    let mut estimator = CentralRelposeEstimator::new(ransac);
    let (mut b_1, mut b_2) = (Vec::new(), Vec::new());
    motions
        .iter()
        .zip(bearings)
        .map(|(m, per_camera)| {
            b_1.clear();
            b_2.clear();
            for ((s, c), r) in per_camera.iter().zip(r_rig_cams) {
                b_1.extend(s.iter().map(|b| r * b));
                b_2.extend(c.iter().map(|b| r * b));
            }
            let r_rig_c0 = r_rig_cams[0];
            let a_rig = match estimator.estimate(&b_1, &b_2) {
                Ok(e) => e.pose.rotation,
                Err(_) => r_rig_c0 * m.r_c0 * r_rig_c0.transpose(),
            };
            VisionMotion { r_c0: a_rig, ..*m }
        })
        .collect()
}

/// Calibrates the rotations of `rig`'s cameras from the frame sets of
/// `source` (module doc). `rig` supplies the intrinsics, and camera 0's
/// rotation (the reference); the other rotations are not used.
pub fn calibrate(
    mut source: impl FrameSource,
    rig: &Rig,
    opts: &CalibrateOptions,
) -> Result<CalibrationReport, CalibrateError> {
    let ncam = rig.cameras.len();
    if ncam < 2 {
        return Err(CalibrateError::TooFewCameras(ncam));
    }
    let stride = opts.stride.max(1);
    let mut cams = Vec::with_capacity(ncam);
    for (k, c) in rig.cameras.iter().enumerate() {
        let (w, h) = (c.model.width, c.model.height);
        let tracker = Tracker::new(w as usize, h as usize, opts.tracker).map_err(|source| {
            CalibrateError::Tracker {
                camera: k,
                name: c.name.clone(),
                width: w,
                height: h,
                source,
            }
        })?;
        let focal = 0.5 * (c.model.fx + c.model.fy);
        let ransac = RansacOptions {
            max_iterations: 2000,
            final_iterations: 20,
            ..RansacOptions::default()
        }
        .with_threshold_px(opts.ransac_threshold_px, focal)
        .with_seed(opts.seed.wrapping_add(k as u64));
        cams.push(CameraState {
            tracker,
            model: c.model,
            estimator: CentralRelposeEstimator::new(ransac),
            b_1: Vec::with_capacity(opts.tracker.max_features),
            b_2: Vec::with_capacity(opts.tracker.max_features),
        });
    }

    // meas[k]: (A, B_k) for camera k >= 1.
    let mut meas: Vec<Vec<(Rotation3<f64>, Rotation3<f64>)>> = vec![Vec::new(); ncam];
    let mut rejected = vec![0usize; ncam];
    let mut motions = 0usize;
    let mut motion_angle_sum = 0.0;
    let mut starts: Vec<Start> = Vec::new();
    let mut vision_motions: Vec<VisionMotion> = Vec::new();
    // Per motion with IMU samples: every camera's matched bearings, for the
    // rig rotation of step 5.
    let mut motion_bearings: Vec<Vec<CameraMatches>> = Vec::new();
    let mut imu: Vec<ImuSample> = Vec::new();

    let mut frame = 0u64;
    while let Some(next) = source.next_frame_set() {
        let mut set = next.map_err(|source| CalibrateError::Source { frame, source })?;
        imu.append(&mut set.imu);
        let now: Vec<Snapshot> = cams
            .iter_mut()
            .enumerate()
            .map(|(k, cam)| {
                let img = set.images.get(k)?;
                let view = img.view();
                if view.width() != cam.model.width as usize
                    || view.height() != cam.model.height as usize
                {
                    return None;
                }
                cam.tracker.process(view).ok()?;
                let mut snap: Vec<(u64, Vector3<f64>)> = cam
                    .tracker
                    .features()
                    .iter()
                    .filter_map(|f| {
                        let px = Vector2::new(f64::from(f.pos[0]), f64::from(f.pos[1]));
                        cam.model.unproject(&px).map(|b| (f.id, b))
                    })
                    .collect();
                snap.sort_unstable_by_key(|p| p.0);
                Some(snap)
            })
            .collect();
        for (k, img) in set.images.into_iter().enumerate() {
            source.recycle(k, img);
        }

        // Close the starts that reached the rotation threshold or died.
        let mut keep = Vec::with_capacity(starts.len());
        for start in starts.drain(..) {
            let gap = frame - start.frame;
            let ref_cam = &mut cams[0];
            let tracked = ref_cam.matches(&start.cameras[0], &now[0]);
            if tracked < opts.min_tracks || gap as usize > opts.max_gap {
                continue;
            }
            let Some(a) = ref_cam.rotation(&start.cameras[0], &now[0], opts.min_tracks) else {
                keep.push(start);
                continue;
            };
            let angle_a = a.angle().to_degrees();
            if angle_a < opts.min_rotation_deg {
                keep.push(start);
                continue;
            }
            motions += 1;
            motion_angle_sum += angle_a;
            vision_motions.push(VisionMotion {
                t_start_ns: start.timestamp_ns,
                t_end_ns: set.timestamp_ns,
                r_c0: a,
            });
            if !imu.is_empty() {
                let per_camera = cams
                    .iter_mut()
                    .enumerate()
                    .map(|(k, cam)| {
                        cam.matches(&start.cameras[k], &now[k]);
                        (cam.b_1.clone(), cam.b_2.clone())
                    })
                    .collect();
                motion_bearings.push(per_camera);
            }
            for k in 1..ncam {
                let Some(b) = cams[k].rotation(&start.cameras[k], &now[k], opts.min_tracks) else {
                    continue;
                };
                if (b.angle().to_degrees() - angle_a).abs() > opts.max_angle_mismatch_deg {
                    rejected[k] += 1;
                    continue;
                }
                meas[k].push((a, b));
            }
        }
        starts = keep;
        if frame.is_multiple_of(stride as u64) && now[0].is_some() {
            starts.push(Start {
                frame,
                timestamp_ns: set.timestamp_ns,
                cameras: now,
            });
        }
        frame += 1;
    }

    let r_rig_c0 = rig.cameras[0].r_rig_cam;
    let mut cameras = Vec::with_capacity(ncam);
    cameras.push(CameraCalibration {
        name: rig.cameras[0].name.clone(),
        r_rig_cam: r_rig_c0,
        measurements: motions,
        rejected: 0,
        residual_deg: None,
        rotation_error_deg: None,
    });
    let (mut sum_sq, mut count) = (0.0, 0usize);
    for k in 1..ncam {
        let (a, b): (Vec<_>, Vec<_>) = meas[k].iter().copied().unzip();
        let solve_err = |source| CalibrateError::Solve {
            camera: k,
            name: rig.cameras[k].name.clone(),
            measurements: a.len(),
            frame_sets: frame,
            min_rotation_deg: opts.min_rotation_deg,
            source,
        };
        let (x, mut rms) = calibrate_rotation(&a, &b).map_err(solve_err)?;
        // A second start from the rig's rotation: keep the better optimum.
        let x_rig = r_rig_c0.inverse() * rig.cameras[k].r_rig_cam;
        let x = match refine_hand_eye_rotation(&a, &b, &x_rig) {
            Ok((x2, rms2)) if rms2 < rms - 1e-9 => {
                rms = rms2;
                x2
            }
            _ => x,
        };
        sum_sq += rms * rms * a.len() as f64;
        count += a.len();
        cameras.push(CameraCalibration {
            name: rig.cameras[k].name.clone(),
            r_rig_cam: r_rig_c0 * x,
            measurements: a.len(),
            rejected: rejected[k],
            residual_deg: Some(rms),
            rotation_error_deg: None,
        });
    }
    let (imu_cal, imu_error) = if imu.is_empty() {
        (None, None)
    } else {
        let r_rig_cams: Vec<Rotation3<f64>> = cameras.iter().map(|c| c.r_rig_cam).collect();
        let focal = 0.5 * (rig.cameras[0].model.fx + rig.cameras[0].model.fy);
        let rig_motions =
            rig_rotations(&vision_motions, &motion_bearings, &r_rig_cams, focal, opts);
        match calibrate_imu(&rig_motions, &imu, &Rotation3::identity(), &opts.imu) {
            Ok(c) => (Some(c), None),
            Err(e) => (None, Some(e.to_string())),
        }
    };
    Ok(CalibrationReport {
        imu: imu_cal,
        imu_error,
        imu_samples: imu.len(),
        cameras,
        residual_deg: if count > 0 {
            (sum_sq / count as f64).sqrt()
        } else {
            0.0
        },
        frame_sets: frame,
        mean_motion_deg: if motions > 0 {
            motion_angle_sum / motions as f64
        } else {
            0.0
        },
        options: *opts,
    })
}
