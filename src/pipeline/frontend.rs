//! One camera's front end: track the features ([`Tracker`]: Shi-Tomasi +
//! pyramidal KLT, replenished when they run low) and map every live feature
//! to a rig-frame bearing (paper Sec. IV-A.1):
//! ```text
//! bearing_rig = R_rig_cam * camera.unproject(pixel)
//! ```
//! (unit vector; distortion removed by the camera model). Features keep the
//! tracker's ids, so the estimation stage can follow a feature from a
//! keyframe over many frame sets. The tracker's live list is kept in
//! increasing id order (tracked features keep their order, new corners get
//! larger ids and are appended); the output is sorted by id so that the
//! estimation stage matches it against a keyframe by a merge, without maps.
//!
//! The KLT starts every feature at its last position plus the last frame's
//! median image motion of this camera (constant image velocity): under fast
//! yaw the whole image sweeps by 10-60 px per frame, further than a 3-level
//! pyramid reaches, and the prediction leaves the pyramid only the change of
//! that motion. Measured on the built-in aggressive flight (seed 3, 900
//! frame sets, photographs): ATE 6.35 % -> 4.42 %, RPE 2.34 -> 0.75 deg/m;
//! the built-in and the recorded flights unchanged within their noise.
//!
//! With the gyro ([`CameraFrontend::process_with_gyro`]: the rig's gyro
//! orientation `R_0_rig` at this frame set, `crate::pipeline::gyro`), every
//! feature is predicted from the rotation since the last frame this camera
//! tracked instead:
//! ```text
//! R_cam(k)_cam(k-1) = R_rig_cam^T R_0_rig(k)^T R_0_rig(k-1) R_rig_cam
//! pixel_k ~ project(R_cam(k)_cam(k-1) unproject(pixel_k-1))
//! ```
//! exact for the rotational flow at any rate (what is left is the
//! translation's parallax, a few pixels per frame); a feature whose
//! prediction cannot be projected falls back to the median motion.
//! `survival()` is the mean over frames of the fraction of live features
//! kept (`replay --json`'s `track_survival`).

use nalgebra::{Rotation3, Vector2, Vector3};

pub use crate::stream::{CameraFeatures, TrackedBearing};

use crate::geometry::camera::CameraModel;
use crate::geometry::rig::RigCamera;
use crate::track::{ImageView, TrackError, TrackStatus, Tracker, TrackerOptions};

/// Tracker plus bearing mapping of one camera.
#[derive(Debug, Clone)]
pub struct CameraFrontend {
    camera: usize,
    tracker: Tracker,
    model: CameraModel,
    r_rig_cam: Rotation3<f64>,
    width: usize,
    height: usize,
    /// The last frame's median image motion of the tracked features, pixels
    /// (the KLT starts every feature there: see [`CameraFrontend::process`]).
    flow_px: [f32; 2],
    /// Scratch for the medians (no allocation per frame once grown).
    dx: Vec<f32>,
    dy: Vec<f32>,
    /// `R_0_rig` of the last frame tracked (gyro prediction).
    last_gyro: Option<Rotation3<f64>>,
    /// Sum over frames of the fraction of features kept, and the frames.
    survival_sum: f64,
    survival_frames: u64,
}

/// Tracked features needed to trust the last frame's median motion.
const MIN_FLOW_FEATURES: usize = 10;

impl CameraFrontend {
    pub fn new(
        camera: usize,
        rig_camera: &RigCamera,
        opts: TrackerOptions,
    ) -> Result<Self, TrackError> {
        let (width, height) = (
            rig_camera.model.width as usize,
            rig_camera.model.height as usize,
        );
        Ok(Self {
            camera,
            tracker: Tracker::new(width, height, opts)?,
            model: rig_camera.model,
            r_rig_cam: rig_camera.r_rig_cam,
            width,
            height,
            flow_px: [0.0; 2],
            dx: Vec::with_capacity(opts.max_features),
            dy: Vec::with_capacity(opts.max_features),
            last_gyro: None,
            survival_sum: 0.0,
            survival_frames: 0,
        })
    }

    pub fn camera(&self) -> usize {
        self.camera
    }

    /// Most features this camera reports.
    pub fn max_features(&self) -> usize {
        self.tracker.options().max_features
    }

    /// Tracks `image` and writes the live features' bearings into `out`
    /// (cleared first). An image of the wrong size, or a tracker error,
    /// leaves `out.ok == false` and the tracker's state untouched.
    pub fn process(&mut self, image: ImageView<'_>, out: &mut CameraFeatures) {
        self.process_with_gyro(image, None, out);
    }

    /// Mean over the frames tracked of the fraction of live features kept
    /// (None before two frames).
    pub fn survival(&self) -> Option<(f64, u64)> {
        (self.survival_frames > 0).then_some((self.survival_sum, self.survival_frames))
    }

    /// [`CameraFrontend::process`] with the gyro orientation `R_0_rig` of
    /// this frame set (module doc); `None` predicts from the last motion.
    pub fn process_with_gyro(
        &mut self,
        image: ImageView<'_>,
        r_0_rig: Option<Rotation3<f64>>,
        out: &mut CameraFeatures,
    ) {
        out.clear();
        out.camera = self.camera;
        if image.width() != self.width || image.height() != self.height {
            return;
        }
        // Constant image velocity: under fast rotation every feature moves by
        // about the same 10-60 px per frame, and the pyramid then only has to
        // find the change of that motion, not all of it.
        let [fx, fy] = self.flow_px;
        // The gyro's rotation of this camera since its last frame.
        let r_cc = match (r_0_rig, self.last_gyro) {
            (Some(now), Some(before)) => {
                Some(self.r_rig_cam.inverse() * now.inverse() * before * self.r_rig_cam)
            }
            _ => None,
        };
        self.last_gyro = r_0_rig;
        let model = self.model;
        let predict = |p: [f32; 2]| {
            let flow = [p[0] + fx, p[1] + fy];
            let Some(r) = &r_cc else {
                return flow;
            };
            let px = Vector2::new(f64::from(p[0]), f64::from(p[1]));
            model
                .unproject(&px)
                .and_then(|b: Vector3<f64>| model.project(&(r * b)))
                .filter(|q| q.x.is_finite() && q.y.is_finite())
                .map_or(flow, |q| [q.x as f32, q.y as f32])
        };
        let Ok(results) = self.tracker.process_with_prediction(image, predict) else {
            return;
        };
        let alive_before = results.len();
        self.dx.clear();
        self.dy.clear();
        for r in results.iter().filter(|r| r.status == TrackStatus::Tracked) {
            self.dx.push(r.curr[0] - r.prev[0]);
            self.dy.push(r.curr[1] - r.prev[1]);
        }
        out.tracked = self.dx.len();
        if alive_before > 0 {
            self.survival_sum += out.tracked as f64 / alive_before as f64;
            self.survival_frames += 1;
        }
        self.flow_px = if out.tracked >= MIN_FLOW_FEATURES {
            [median(&mut self.dx), median(&mut self.dy)]
        } else {
            [0.0; 2]
        };
        out.ok = true;
        for f in self.tracker.features() {
            let px = Vector2::new(f64::from(f.pos[0]), f64::from(f.pos[1]));
            if let Some(b_cam) = self.model.unproject(&px) {
                out.features.push(TrackedBearing {
                    id: f.id,
                    bearing_rig: self.r_rig_cam * b_cam,
                });
            }
        }
        if !out.features.windows(2).all(|w| w[0].id < w[1].id) {
            out.features.sort_unstable_by_key(|f| f.id);
        }
    }

    /// Forgets all features (a new trajectory starts from scratch).
    pub fn reset(&mut self) {
        self.tracker.reset();
        self.flow_px = [0.0; 2];
        self.last_gyro = None;
        self.survival_sum = 0.0;
        self.survival_frames = 0;
    }
}

/// Median of a non-empty slice (reordered).
fn median(v: &mut [f32]) -> f32 {
    let mid = v.len() / 2;
    *v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Rig;
    use crate::track::synth::{BlobTexture, RigidMotion};
    use crate::track::GrayImage;
    use nalgebra::Vector3;

    #[test]
    fn bearings_are_unit_rig_vectors_sorted_by_id() {
        let rig = Rig::builtin_uav();
        let cam = &rig.cameras[1];
        let (w, h) = (cam.model.width as usize, cam.model.height as usize);
        let mut fe = CameraFrontend::new(1, cam, TrackerOptions::default()).unwrap();
        let tex = BlobTexture::new(3, w, h, 40.0);
        let mut out = CameraFeatures::default();
        fe.process(tex.render(w, h, |p| p).view(), &mut out);
        assert!(out.ok && out.features.len() > 100, "{}", out.features.len());
        assert_eq!(out.tracked, 0);
        let m = RigidMotion::translation(2.0, 1.0);
        fe.process(tex.render(w, h, |q| m.inverse(q)).view(), &mut out);
        assert!(out.tracked > 100, "{}", out.tracked);
        assert!(out.features.windows(2).all(|p| p[0].id < p[1].id));
        for f in &out.features {
            assert!((f.bearing_rig.norm() - 1.0).abs() < 1e-12);
            // The side camera looks along rig +x: bearings point that way.
            let b_cam = cam.r_rig_cam.inverse() * f.bearing_rig;
            assert!(b_cam.z > 0.5, "{b_cam}");
        }
        // A wrong-size image is reported, not a panic, and keeps the state.
        let n = out.features.len();
        fe.process(GrayImage::new(0, 0).view(), &mut out);
        assert!(!out.ok && out.features.is_empty());
        fe.process(tex.render(w, h, |q| m.inverse(q)).view(), &mut out);
        assert!(
            out.tracked as f64 > 0.8 * n as f64,
            "{} of {n}",
            out.tracked
        );
    }

    /// The rig yaws back and forth at 200 deg/s (6.7 deg, about 45 px, per
    /// frame, reversing every frame: the last motion predicts the wrong
    /// way). The gyro's rotation starts the KLT within a pixel or two of
    /// where it converges; the last motion is tens of pixels off and loses
    /// most features.
    #[test]
    fn the_gyro_predicts_200_deg_per_s_to_a_pixel() {
        use crate::pipeline::FrameSource;
        use crate::sim::sources::{RotatingSky, SCENE_FRAME_NS};
        let rig = Rig::builtin_uav();
        let cam = &rig.cameras[0];
        let step = 200f64.to_radians() / 30.0;
        let angles = [0.0, step, 0.0, -step, 0.0, step];
        let run = |gyro: bool| {
            let mut sky = RotatingSky::new(&rig, Vector3::zeros(), angles.len() as u64, 4);
            let mut fe = CameraFrontend::new(0, cam, TrackerOptions::default()).unwrap();
            let mut out = CameraFeatures::default();
            let (mut start_err, mut n, mut kept, mut alive) = (Vec::new(), 0, 0usize, 0usize);
            for (i, a) in angles.iter().enumerate() {
                let t = i as f64 * SCENE_FRAME_NS as f64 * 1e-9;
                sky.rate_rad_s = if i == 0 {
                    Vector3::zeros()
                } else {
                    Vector3::new(0.0, a / t, 0.0)
                };
                let r_0_rig = sky.pose(i as u64).rotation.to_rotation_matrix();
                let before: Vec<_> = fe.tracker.features().to_vec();
                let fs = sky.next_frame_set().unwrap().unwrap();
                let flow = fe.flow_px;
                let last = fe.last_gyro;
                fe.process_with_gyro(fs.images[0].view(), gyro.then_some(r_0_rig), &mut out);
                if i == 0 {
                    continue;
                }
                alive += before.len();
                kept += out.tracked;
                // Start error: the prediction against the converged track.
                let r_cc =
                    last.map(|b| cam.r_rig_cam.inverse() * r_0_rig.inverse() * b * cam.r_rig_cam);
                for r in fe
                    .tracker
                    .results()
                    .iter()
                    .filter(|r| r.status == TrackStatus::Tracked)
                {
                    let guess = match r_cc {
                        Some(rc) if gyro => {
                            let p = Vector2::new(f64::from(r.prev[0]), f64::from(r.prev[1]));
                            let q = cam
                                .model
                                .project(&(rc * cam.model.unproject(&p).unwrap()))
                                .unwrap();
                            [q.x as f32, q.y as f32]
                        }
                        _ => [r.prev[0] + flow[0], r.prev[1] + flow[1]],
                    };
                    start_err.push(
                        ((guess[0] - r.curr[0]).powi(2) + (guess[1] - r.curr[1]).powi(2)).sqrt(),
                    );
                    n += 1;
                }
            }
            let med = if start_err.is_empty() {
                f32::INFINITY
            } else {
                median(&mut start_err)
            };
            (med, kept as f64 / alive.max(1) as f64, n)
        };
        let (err_gyro, kept_gyro, n_gyro) = run(true);
        let (err_flow, kept_flow, _) = run(false);
        eprintln!(
            "start error median: gyro {err_gyro:.2} px, last motion {err_flow:.2} px; \
             kept: gyro {kept_gyro:.3}, last motion {kept_flow:.3}"
        );
        assert!(n_gyro > 200, "{n_gyro}");
        assert!(err_gyro < 1.5, "gyro start error {err_gyro} px");
        assert!(kept_gyro > 0.8, "gyro kept {kept_gyro}");
        assert!(
            kept_flow < kept_gyro - 0.2,
            "last motion kept {kept_flow} vs {kept_gyro}"
        );
        assert!(
            err_flow.is_infinite() || err_flow > 10.0 * err_gyro,
            "{err_flow} vs {err_gyro}"
        );
    }

    #[test]
    fn the_last_motion_predicts_a_fast_sweep_beyond_the_pyramids_reach() {
        // 3 pyramid levels reach about 40 px; the image sweeps ever faster up
        // to 70 px per frame (fast yaw), which only the prediction from the
        // last frame's median motion keeps tracked.
        let rig = Rig::builtin_uav();
        let cam = &rig.cameras[0];
        let (w, h) = (cam.model.width as usize, cam.model.height as usize);
        let opts = TrackerOptions::default();
        assert_eq!(opts.klt.levels, 3);
        let mut fe = CameraFrontend::new(0, cam, opts).unwrap();
        let tex = BlobTexture::new(5, w, h, 500.0);
        let mut out = CameraFeatures::default();
        let mut x = 0.0;
        fe.process(tex.render(w, h, |p| p).view(), &mut out);
        for step in [10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0] {
            let before = out.features.len();
            x += step;
            let m = RigidMotion::translation(x, 0.0);
            fe.process(tex.render(w, h, |q| m.inverse(q)).view(), &mut out);
            assert!(
                out.tracked as f64 > 0.6 * before as f64,
                "{} of {before} tracked at {step} px/frame",
                out.tracked
            );
            assert!(
                (fe.flow_px[0] - step as f32).abs() < 0.5,
                "{:?}",
                fe.flow_px
            );
            assert!(fe.flow_px[1].abs() < 0.5, "{:?}", fe.flow_px);
        }
    }
}
