//! The V4L2 output side: writes mono8 frames into an output device, such as
//! a v4l2loopback device whose capture side a [`V4l2Camera`](super::V4l2Camera)
//! reads (`spherevo feed`).
//!
//! # Protocol
//! `open` -> `VIDIOC_QUERYCAP` (video output required) -> `VIDIOC_S_FMT` on
//! the output queue (`GREY`, the bag's size, packed rows; checked) -> one
//! `write()` of `width * height` bytes per frame. The driver stamps and
//! numbers each written frame (v4l2loopback: `ktime_get_ts64`, i.e.
//! `CLOCK_MONOTONIC`, and its write position). `write()` is used rather than
//! mmap because v4l2loopback completes it at once, so no wait can hang.

use std::io::{self, Write};
use std::path::{Path, PathBuf};

use v4l::video::Output;
use v4l::{Device, Format, FourCC};

use crate::track::ImageView;

pub use super::device_error::DeviceError as OutputError;

/// An output device configured for `width x height` GREY frames.
pub struct V4l2Output {
    device: PathBuf,
    dev: Device,
    width: usize,
    height: usize,
    /// Packed frame, reused.
    packed: Vec<u8>,
    written: u64,
}

impl V4l2Output {
    pub fn open(device: &Path, width: u32, height: u32) -> Result<Self, OutputError> {
        let dp = || device.to_path_buf();
        let dev = Device::with_path(device).map_err(|source| OutputError::Open {
            device: dp(),
            source,
        })?;
        let caps = dev.query_caps().map_err(|source| OutputError::Io {
            device: dp(),
            what: "VIDIOC_QUERYCAP",
            source,
        })?;
        if !caps
            .capabilities
            .contains(v4l::capability::Flags::VIDEO_OUTPUT)
        {
            return Err(OutputError::Unsupported {
                device: dp(),
                message: format!(
                    "`{}` ({}) is not a video output device (capabilities {})",
                    caps.card, caps.driver, caps.capabilities
                ),
            });
        }
        let grey = FourCC::new(b"GREY");
        let mut fmt = Format::new(width, height, grey);
        fmt.stride = width;
        fmt.size = width * height;
        let got = Output::set_format(&dev, &fmt).map_err(|source| OutputError::Io {
            device: dp(),
            what: "VIDIOC_S_FMT (output)",
            source,
        })?;
        if got.width != width || got.height != height || got.fourcc != grey {
            return Err(OutputError::Unsupported {
                device: dp(),
                message: format!(
                    "the driver accepts {}x{} {}, not {width}x{height} GREY",
                    got.width, got.height, got.fourcc
                ),
            });
        }
        Ok(Self {
            device: dp(),
            dev,
            width: width as usize,
            height: height as usize,
            packed: Vec::with_capacity(width as usize * height as usize),
            written: 0,
        })
    }

    pub fn device(&self) -> &Path {
        &self.device
    }

    /// Frames written so far.
    pub fn written(&self) -> u64 {
        self.written
    }

    /// Writes one frame (its size must be the device's).
    pub fn write_frame(&mut self, image: ImageView<'_>) -> Result<(), OutputError> {
        if image.width() != self.width || image.height() != self.height {
            return Err(OutputError::Unsupported {
                device: self.device.clone(),
                message: format!(
                    "frame is {}x{}, the device was set up for {}x{}",
                    image.width(),
                    image.height(),
                    self.width,
                    self.height
                ),
            });
        }
        self.packed.clear();
        for y in 0..self.height {
            self.packed.extend_from_slice(image.row(y));
        }
        let n = self
            .dev
            .write(&self.packed)
            .map_err(|source| OutputError::Io {
                device: self.device.clone(),
                what: "write",
                source,
            })?;
        if n != self.packed.len() {
            return Err(OutputError::Io {
                device: self.device.clone(),
                what: "write",
                source: io::Error::new(
                    io::ErrorKind::WriteZero,
                    format!("wrote {n} of {} bytes", self.packed.len()),
                ),
            });
        }
        self.written += 1;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_device_is_an_error_naming_it() {
        let e = V4l2Output::open(Path::new("/nonexistent/video7"), 64, 48)
            .err()
            .unwrap();
        assert!(e.to_string().contains("/nonexistent/video7"), "{e}");
    }

    #[test]
    fn a_regular_file_is_not_an_output_device() {
        let e = V4l2Output::open(Path::new("/dev/null"), 64, 48)
            .err()
            .unwrap();
        assert!(e.to_string().contains("/dev/null"), "{e}");
    }
}
