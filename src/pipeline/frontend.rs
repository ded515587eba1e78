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

use nalgebra::{Rotation3, Vector2, Vector3};

use crate::config::RigCamera;
use crate::geometry::camera::CameraModel;
use crate::track::{ImageView, TrackError, TrackStatus, Tracker, TrackerOptions};

/// A live feature of one camera: tracker id and rig-frame bearing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackedBearing {
    pub id: u64,
    pub bearing_rig: Vector3<f64>,
}

/// What one camera contributes to a frame set.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CameraFeatures {
    pub camera: usize,
    /// The image was processed (false: missing, wrong size, tracker error).
    pub ok: bool,
    /// Live features after this image, sorted by id (tracked ones and new
    /// corners).
    pub features: Vec<TrackedBearing>,
    /// Features tracked from the previous image.
    pub tracked: usize,
}

impl CameraFeatures {
    /// An empty record for `camera` with room for `capacity` features.
    pub fn with_capacity(camera: usize, capacity: usize) -> Self {
        Self {
            camera,
            ok: false,
            features: Vec::with_capacity(capacity),
            tracked: 0,
        }
    }

    pub fn clear(&mut self) {
        self.ok = false;
        self.features.clear();
        self.tracked = 0;
    }
}

/// Tracker plus bearing mapping of one camera.
#[derive(Debug, Clone)]
pub struct CameraFrontend {
    camera: usize,
    tracker: Tracker,
    model: CameraModel,
    r_rig_cam: Rotation3<f64>,
    width: usize,
    height: usize,
}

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
        let Ok(results) = self.tracker.process(image) else {
            return;
        };
        out.tracked = results
            .iter()
            .filter(|r| r.status == TrackStatus::Tracked)
            .count();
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
    }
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
}
