//! Image front end: mono8 images, pyramids, Shi-Tomasi corners and pyramidal KLT tracking.
//!
//! Each camera (640x480 mono8 in the onboard setup) gets a [`Tracker`]: per frame it builds the
//! image pyramid ([`Pyramid`], double-buffered), tracks the live features from the previous
//! frame with an inverse-compositional pyramidal Lucas-Kanade ([`Klt`]; 21x21 window, 3 levels,
//! bilinear sampling, optional forward-backward check and per-feature predictions) and tops the
//! feature set up with Shi-Tomasi corners ([`CornerDetector`], spread by grid buckets, away from
//! existing features) when it runs low. Every tracked position is then re-aligned against the
//! feature's first appearance ([`anchor`]: an affine warp, Shi & Tomasi's monitoring step), so
//! that a track stays on its wall point over its whole life instead of sliding by the sum of
//! its frame-to-frame errors. The maths sits next to the code in [`klt`], [`anchor`],
//! [`corners`] and [`pyramid`].
//!
//! Why hand-written: no maintained Rust crate has a fast, allocation-free pyramidal KLT;
//! `image`/`imageproc` allocate per call and are several times slower than needed for three
//! cameras at frame rate. This module is pure safe Rust over `std` only. Every buffer is sized at
//! construction (`Tracker::new`, `Klt::new`, `CornerDetector::new`, `Pyramid::new`), so steady
//! state frames allocate nothing (the `frontend` bench counts allocations to check it); the hot
//! loops are element-wise maps over contiguous f32 rows (fixed-size `&[f32; W]` rows in the KLT)
//! that the compiler vectorises without bounds checks.
//!
//! Conventions: pixel `(x, y)` is column `x`, row `y`; the centre of a pixel is at its integer
//! coordinates (as OpenCV), so a valid feature position lies in `[0, w-1] x [0, h-1]`.

pub mod anchor;
pub mod corners;
pub mod image;
pub mod klt;
pub mod pyramid;
pub mod synth;
pub mod tracker;

pub use anchor::{AnchorMiss, AnchorOptions, Anchors};
pub use corners::{Corner, CornerDetector, CornerOptions};
pub use image::{GrayImage, ImageView};
pub use klt::{Klt, KltOptions, KltResult};
pub use pyramid::{Downsample, Level, Pyramid};
pub use tracker::{Feature, TrackResult, Tracker, TrackerOptions};

use std::fmt;

/// Outcome of tracking one feature.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TrackStatus {
    /// Converged inside the image with an acceptable residual (and round trip, if checked).
    Tracked,
    /// The feature (or its window) left the image, or the start point was outside it.
    OutOfImage,
    /// `max_iterations` reached on level 0 without a small update.
    NotConverged,
    /// Converged, but the mean absolute residual exceeds `max_residual`.
    LargeResidual,
    /// Tracking back did not return within `fb_threshold_px` of the start.
    ForwardBackwardFailure,
    /// The window lacks texture in some direction (`H` near singular): nothing to track.
    LowTexture,
}

/// Errors of the front end: bad options or images, never per-feature outcomes (see
/// [`TrackStatus`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrackError {
    /// An option is out of range.
    InvalidOptions(&'static str),
    /// An image buffer or size is unusable.
    InvalidImage(&'static str),
    /// The image does not have the size the object was built for.
    SizeMismatch {
        /// Size the object was built for.
        expected: (usize, usize),
        /// Size received.
        got: (usize, usize),
    },
    /// Point, guess and output slices differ in length.
    LengthMismatch,
}

impl fmt::Display for TrackError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::InvalidOptions(m) => write!(f, "invalid tracker options: {m}"),
            Self::InvalidImage(m) => write!(f, "invalid image: {m}"),
            Self::SizeMismatch { expected, got } => write!(
                f,
                "image is {}x{}, expected {}x{}",
                got.0, got.1, expected.0, expected.1
            ),
            Self::LengthMismatch => write!(f, "points, guesses and outputs differ in length"),
        }
    }
}

impl std::error::Error for TrackError {}
