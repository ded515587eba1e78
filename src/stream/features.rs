//! Tracked features between the stages: what one camera's front end hands
//! the estimation stage for one frame set ([`CameraFeatures`]: tracker ids
//! and rig-frame bearings). The synthetic feature generator of `sim` produces
//! the same records, so the estimation stage runs without images.

use nalgebra::Vector3;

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
