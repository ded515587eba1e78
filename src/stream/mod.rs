//! What flows between the modules: frame sets in ([`FrameSet`],
//! [`FrameSource`], with the IMU samples between them, [`ImuSample`]), tracked features between the stages
//! ([`CameraFeatures`]), poses out ([`PoseEstimate`], [`PoseSink`]), and
//! their time base ([`monotonic_ns`]).
//!
//! These types sit below every module that produces or consumes them: the
//! renderer (`sim`), the bag reader (`bag`) and the cameras (`camera`)
//! implement [`FrameSource`]; the publishers (`publish`) implement
//! [`PoseSink`]; the pipeline connects the two without knowing either.

pub mod clock;
pub mod features;
pub mod frames;
pub mod imu;
pub mod poses;

pub use clock::monotonic_ns;
pub use features::{CameraFeatures, TrackedBearing};
pub use frames::{FrameSet, FrameSource, SourceError, MAX_CAMERAS};
pub use imu::ImuSample;
pub use poses::{PoseEstimate, PoseSink, PoseStatus, SinkError, VecSink};
