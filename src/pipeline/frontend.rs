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

use nalgebra::{Rotation3, Vector2};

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
        out.clear();
        out.camera = self.camera;
        if image.width() != self.width || image.height() != self.height {
            return;
        }
        // Constant image velocity: under fast rotation every feature moves by
        // about the same 10-60 px per frame, and the pyramid then only has to
        // find the change of that motion, not all of it.
        let [fx, fy] = self.flow_px;
        let Ok(results) = self
            .tracker
            .process_with_prediction(image, |p| [p[0] + fx, p[1] + fy])
        else {
            return;
        };
        self.dx.clear();
        self.dy.clear();
        for r in results.iter().filter(|r| r.status == TrackStatus::Tracked) {
            self.dx.push(r.curr[0] - r.prev[0]);
            self.dy.push(r.curr[1] - r.prev[1]);
        }
        out.tracked = self.dx.len();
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
