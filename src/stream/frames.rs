//! Frame sets into the pipeline: [`FrameSet`] (one image per camera, taken
//! together) and the [`FrameSource`] trait that the renderer (`sim`), the bag
//! reader (`bag`) and the cameras (`camera`) implement.

use nalgebra::Isometry3;

use crate::stream::imu::ImuSample;
use crate::track::GrayImage;

/// Largest number of cameras in a rig (as `config` validates).
pub const MAX_CAMERAS: usize = 8;

/// One image per camera, taken together, with optional ground truth.
///
/// `images[k]` belongs to camera `k` of the rig. A camera that delivered no
/// image this time is given an image of another size (conventionally 0x0,
/// `GrayImage::new(0, 0)`): the pipeline then runs without it for this frame
/// set and flags the pose degraded.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSet {
    /// Increasing number of the frame set (the source's numbering).
    pub sequence: u64,
    /// Mid-exposure time, nanoseconds (CLOCK_MONOTONIC for live cameras).
    pub timestamp_ns: u64,
    pub images: Vec<GrayImage>,
    /// `T_world_rig` in the source's world (simulation, motion capture).
    pub ground_truth: Option<Isometry3<f64>>,
    /// IMU samples taken since the previous frame set, oldest first:
    /// timestamps in `(previous timestamp_ns, timestamp_ns]`. Empty when
    /// the source has no IMU (the pipeline then runs on vision alone).
    pub imu: Vec<ImuSample>,
}

/// Why a source could not deliver a frame set.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("camera {camera}: {message}")]
    Camera { camera: usize, message: String },
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    /// A bag record could not be read (the error names the bag and the
    /// record: `crate::bag::BagError`).
    #[error("{0}")]
    Bag(Box<dyn std::error::Error + Send + Sync>),
    #[error("{0}")]
    Other(String),
}

/// A producer of frame sets: a bag reader, the renderer, the cameras.
pub trait FrameSource {
    /// The next frame set; `None` at the end of the stream.
    fn next_frame_set(&mut self) -> Option<Result<FrameSet, SourceError>>;

    /// Hands an image buffer back after the pipeline is done with it, so a
    /// source that fills buffers can reuse them (no allocation per frame).
    /// The default drops it.
    fn recycle(&mut self, _camera: usize, _image: GrayImage) {}
}

impl<S: FrameSource + ?Sized> FrameSource for &mut S {
    fn next_frame_set(&mut self) -> Option<Result<FrameSet, SourceError>> {
        (**self).next_frame_set()
    }
    fn recycle(&mut self, camera: usize, image: GrayImage) {
        (**self).recycle(camera, image)
    }
}
