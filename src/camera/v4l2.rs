//! V4L2 capture of one camera with the `v4l` crate: open by path (including
//! `/dev/v4l/by-id/...` links), set the pixel format, mmap streaming, and
//! hand each frame out as mono8.
//!
//! # Protocol
//! `open` -> `VIDIOC_QUERYCAP` (capture + streaming required) ->
//! `VIDIOC_G_FMT`, and `VIDIOC_S_FMT` unless the device is already in the
//! wanted format (`GREY` or `YUYV` at the configured size; the driver's
//! answer is checked, not trusted) -> `VIDIOC_S_PARM` (frame rate; drivers
//! may ignore it) -> `VIDIOC_REQBUFS` (>= [`MIN_BUFFERS`] mmap buffers) ->
//! `VIDIOC_QBUF` x 4, `VIDIOC_STREAMON` -> per frame: `poll` in 100 ms
//! slices (bounded by the frame timeout, interrupted by the stop flag) ->
//! `VIDIOC_DQBUF` -> copy out -> `VIDIOC_QBUF` (on the next call).
//!
//! # Frames
//! - The crate hands back the whole mapped buffer: a frame is sliced to the
//!   buffer's `bytesused` and its rows are read with the driver's
//!   `bytesperline` stride. A frame too short for its format is an error
//!   (counted by the caller), never a panic.
//! - `GREY` rows are copied; `YUYV` (`Y0 U Y1 V` per pixel pair) is reduced to
//!   its luma bytes, every second byte ([`yuyv_to_mono`]): one pass, the only
//!   copy (the mapped buffer must go back to the driver).
//! - Timestamps: [`frame_time_ns`] (see there). Sequence numbers: the
//!   driver's; a gap of `n` is `n` frames the driver dropped
//!   ([`SequenceTracker`]).

use std::io;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use v4l::buffer::{Flags, Type};
use v4l::io::mmap::Stream;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture;
use v4l::{Device, Format, FourCC};

use super::device_error::DeviceError;
use crate::rig_file::{CameraConfig, PixelFormat};
use crate::track::GrayImage;

/// Mmap buffers requested and queued (a driver granting more leaves the
/// extra ones idle).
pub const MIN_BUFFERS: u32 = 4;

/// Longest single poll: the stop flag is checked between polls.
pub const POLL_SLICE: Duration = Duration::from_millis(100);

/// Why capture failed. Every variant names the device.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    /// Opening, configuring or polling the device failed.
    #[error(transparent)]
    Device(#[from] DeviceError),
    #[error("{device}: no frame within {timeout_ms} ms")]
    Timeout { device: PathBuf, timeout_ms: u64 },
    #[error("{device}: capture stopped")]
    Stopped { device: PathBuf },
    #[error("{device}: short frame: {got} bytes, expected {expected}")]
    ShortFrame {
        device: PathBuf,
        got: usize,
        expected: usize,
    },
}

impl CaptureError {
    /// Errors after which the device must be closed and reopened (it
    /// vanished, failed, or stopped delivering); a short frame is not one.
    pub fn needs_reopen(&self) -> bool {
        !matches!(self, CaptureError::ShortFrame { .. })
    }
}

/// What the driver said about one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameMeta {
    pub sequence: u32,
    /// `CLOCK_MONOTONIC` ns.
    pub timestamp_ns: u64,
    /// Whether `timestamp_ns` is the driver's (true) or the dequeue time.
    pub driver_timestamp: bool,
    /// Frames the driver dropped before this one (sequence gap).
    pub dropped_before: u64,
}

/// Luma of a YUYV frame: `dst` row `y` = bytes `0, 2, 4, ...` of source row `y`.
/// `src` holds `height` rows of `stride` bytes (the last row may be
/// `2 * width` long); fails with the needed length if `src` is too short.
pub fn yuyv_to_mono(
    src: &[u8],
    width: usize,
    height: usize,
    stride: usize,
    dst: &mut GrayImage,
) -> Result<(), usize> {
    convert(src, width, height, stride, 2, dst)
}

/// A GREY frame with row stride `stride` into `dst`.
pub fn grey_to_mono(
    src: &[u8],
    width: usize,
    height: usize,
    stride: usize,
    dst: &mut GrayImage,
) -> Result<(), usize> {
    convert(src, width, height, stride, 1, dst)
}

fn convert(
    src: &[u8],
    width: usize,
    height: usize,
    stride: usize,
    bytes_per_pixel: usize,
    dst: &mut GrayImage,
) -> Result<(), usize> {
    let row_bytes = width * bytes_per_pixel;
    let need = if height == 0 {
        0
    } else {
        stride * (height - 1) + row_bytes
    };
    if stride < row_bytes || src.len() < need {
        return Err(need.max(row_bytes * height));
    }
    if dst.width() != width || dst.height() != height {
        *dst = GrayImage::new(width, height);
    }
    for y in 0..height {
        let row = &src[y * stride..y * stride + row_bytes];
        let out = dst.row_mut(y);
        if bytes_per_pixel == 1 {
            out.copy_from_slice(row);
        } else {
            for (o, px) in out.iter_mut().zip(row.chunks_exact(bytes_per_pixel)) {
                *o = px[0];
            }
        }
    }
    Ok(())
}

/// Largest age of a driver timestamp with unknown flags still taken as
/// `CLOCK_MONOTONIC` (frames are dequeued within a few periods).
const PLAUSIBLE_AGE_NS: u64 = 2_000_000_000;

/// The frame's `CLOCK_MONOTONIC` time: the driver's timestamp if its flags
/// say monotonic, or if they say nothing (`TIMESTAMP_UNKNOWN`, as
/// v4l2loopback, or `COPY`) and it lies within [`PLAUSIBLE_AGE_NS`] before
/// `now_ns`; otherwise `now_ns` (the dequeue time). Returns `(time, is_driver's)`.
pub fn frame_time_ns(flags: u32, driver_ns: u64, now_ns: u64) -> (u64, bool) {
    let kind = flags & Flags::TIMESTAMP_MASK.bits();
    let plausible = driver_ns > 0 && driver_ns <= now_ns && now_ns - driver_ns <= PLAUSIBLE_AGE_NS;
    if (kind == Flags::TIMESTAMP_MONOTONIC.bits() && driver_ns > 0 && driver_ns <= now_ns)
        || plausible
    {
        (driver_ns, true)
    } else {
        (now_ns, false)
    }
}

/// Counts frames lost between driver sequence numbers (`u32`, wrapping).
#[derive(Debug, Clone, Copy, Default)]
pub struct SequenceTracker {
    last: Option<u32>,
    /// Total frames lost.
    pub dropped: u64,
}

impl SequenceTracker {
    /// Frames lost before `sequence`. A repeated or backwards number (the
    /// driver restarted its count, e.g. a new writer) counts none.
    pub fn observe(&mut self, sequence: u32) -> u64 {
        let lost = match self.last {
            Some(last) => {
                let d = sequence.wrapping_sub(last);
                if d == 0 || d > u32::MAX / 2 {
                    0
                } else {
                    u64::from(d - 1)
                }
            }
            None => 0,
        };
        self.last = Some(sequence);
        self.dropped += lost;
        lost
    }

    pub fn reset(&mut self) {
        self.last = None;
    }
}

/// An open, streaming capture device.
pub struct V4l2Camera {
    device: PathBuf,
    width: usize,
    height: usize,
    stride: usize,
    format: PixelFormat,
    timeout: Duration,
    seq: SequenceTracker,
    // Declared before `_dev` so the stream (buffers, STREAMOFF) goes first.
    stream: Stream<'static>,
    _dev: Device,
}

fn fourcc(format: PixelFormat) -> FourCC {
    match format {
        PixelFormat::Grey => FourCC::new(b"GREY"),
        PixelFormat::Yuyv => FourCC::new(b"YUYV"),
    }
}

impl V4l2Camera {
    /// Opens `device` for `width x height` frames in `format`, requests
    /// `fps`, and starts mmap streaming; each later wait for a frame is
    /// bounded by `timeout`.
    pub fn open(
        device: &Path,
        width: u32,
        height: u32,
        format: PixelFormat,
        fps: f64,
        timeout: Duration,
    ) -> Result<Self, CaptureError> {
        let dp = || device.to_path_buf();
        let io_err = |what: &'static str| {
            move |source: io::Error| DeviceError::Io {
                device: device.to_path_buf(),
                what,
                source,
            }
        };
        // /dev/v4l/by-id/... are symlinks: resolve for clearer errors.
        let resolved = std::fs::canonicalize(device).unwrap_or_else(|_| device.to_path_buf());
        let dev = Device::with_path(&resolved).map_err(|source| DeviceError::Open {
            device: dp(),
            source,
        })?;
        let caps = dev.query_caps().map_err(io_err("VIDIOC_QUERYCAP"))?;
        let flags = caps.capabilities;
        if !flags.contains(v4l::capability::Flags::VIDEO_CAPTURE)
            || !flags.contains(v4l::capability::Flags::STREAMING)
        {
            return Err(CaptureError::Device(DeviceError::Unsupported {
                device: dp(),
                message: format!(
                    "`{}` ({}) is not a streaming capture device (capabilities {flags})",
                    caps.card, caps.driver
                ),
            }));
        }
        let want = fourcc(format);
        // A device already in the wanted format is left alone: v4l2loopback
        // refuses S_FMT on its capture side (EBUSY) once a writer fixed it.
        let got = match dev.format() {
            Ok(f) if f.width == width && f.height == height && f.fourcc == want => f,
            _ => dev
                .set_format(&Format::new(width, height, want))
                .map_err(io_err("VIDIOC_S_FMT"))?,
        };
        if got.width != width || got.height != height || got.fourcc != want {
            return Err(CaptureError::Device(DeviceError::Unsupported {
                device: dp(),
                message: format!(
                    "the driver gives {}x{} {}, the config asks for {width}x{height} {}",
                    got.width, got.height, got.fourcc, want
                ),
            }));
        }
        let bpp = if format == PixelFormat::Yuyv { 2 } else { 1 };
        let stride = if got.stride == 0 {
            width as usize * bpp
        } else {
            got.stride as usize
        };
        if stride < width as usize * bpp {
            return Err(CaptureError::Device(DeviceError::Unsupported {
                device: dp(),
                message: format!("bytesperline {stride} is shorter than a row"),
            }));
        }
        if fps.is_finite() && fps > 0.0 {
            // Many drivers (and loopback devices) fix the rate: not an error.
            let params = v4l::video::capture::Parameters::new(v4l::Fraction::new(
                1000,
                (fps * 1000.0).round() as u32,
            ));
            let _ = dev.set_params(&params);
        }
        let mut stream = Stream::with_buffers(&dev, Type::VideoCapture, MIN_BUFFERS)
            .map_err(io_err("VIDIOC_REQBUFS/mmap"))?;
        // Buffers 1.. are queued and the stream started here; the crate's
        // `next` queues buffer 0 (its current index) on the first call. The
        // waits are ours ([`Self::capture`]): short polls, so a stop request
        // is seen within [`POLL_SLICE`].
        for i in 1..MIN_BUFFERS as usize {
            CaptureStream::queue(&mut stream, i).map_err(io_err("VIDIOC_QBUF"))?;
        }
        v4l::io::traits::Stream::start(&mut stream).map_err(io_err("VIDIOC_STREAMON"))?;
        stream.set_timeout(POLL_SLICE);
        Ok(Self {
            device: dp(),
            width: width as usize,
            height: height as usize,
            stride,
            format,
            timeout,
            seq: SequenceTracker::default(),
            stream,
            _dev: dev,
        })
    }

    /// Opens the camera of a config block (its `device` is required).
    pub fn open_config(cam: &CameraConfig, timeout: Duration) -> Result<Self, CaptureError> {
        let Some(device) = cam.device.as_deref() else {
            return Err(CaptureError::Device(DeviceError::Unsupported {
                device: PathBuf::from(format!("<camera {}>", cam.name)),
                message: "no `device` configured".into(),
            }));
        };
        Self::open(
            Path::new(device),
            cam.width,
            cam.height,
            cam.pixel_format,
            cam.fps,
            timeout,
        )
    }

    pub fn device(&self) -> &Path {
        &self.device
    }

    /// Frames lost by the driver so far (sequence gaps).
    pub fn dropped(&self) -> u64 {
        self.seq.dropped
    }

    /// Waits (bounded by the frame timeout, and returning
    /// [`CaptureError::Stopped`] soon after `stop` is set) for the next frame
    /// and writes it into `dst` as mono8 (`dst` is resized only if its size
    /// differs: reuse it).
    pub fn capture(
        &mut self,
        dst: &mut GrayImage,
        stop: &AtomicBool,
    ) -> Result<FrameMeta, CaptureError> {
        let started = Instant::now();
        let slice_ms = POLL_SLICE.as_millis() as i32;
        loop {
            if stop.load(Ordering::Relaxed) {
                return Err(CaptureError::Stopped {
                    device: self.device.clone(),
                });
            }
            match self.stream.handle().poll(libc::POLLIN, slice_ms) {
                Ok(0) => {}
                Ok(_) => break,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(source) => {
                    return Err(CaptureError::Device(DeviceError::Io {
                        device: self.device.clone(),
                        what: "poll",
                        source,
                    }))
                }
            }
            if started.elapsed() >= self.timeout {
                return Err(CaptureError::Timeout {
                    device: self.device.clone(),
                    timeout_ms: self.timeout.as_millis() as u64,
                });
            }
        }
        // Ready: `next` re-queues the previous buffer and dequeues this one.
        let (buf, meta) =
            CaptureStream::next(&mut self.stream).map_err(|source| DeviceError::Io {
                device: self.device.clone(),
                what: "VIDIOC_DQBUF",
                source,
            })?;
        let now = super::monotonic_ns();
        let used = (meta.bytesused as usize).min(buf.len());
        let data = &buf[..used];
        let converted = match self.format {
            PixelFormat::Grey => grey_to_mono(data, self.width, self.height, self.stride, dst),
            PixelFormat::Yuyv => yuyv_to_mono(data, self.width, self.height, self.stride, dst),
        };
        if let Err(expected) = converted {
            return Err(CaptureError::ShortFrame {
                device: self.device.clone(),
                got: used,
                expected,
            });
        }
        let driver_ns = (meta.timestamp.sec as u64)
            .saturating_mul(1_000_000_000)
            .saturating_add((meta.timestamp.usec as u64).saturating_mul(1000));
        let (timestamp_ns, driver_timestamp) = frame_time_ns(meta.flags.bits(), driver_ns, now);
        let dropped_before = self.seq.observe(meta.sequence);
        Ok(FrameMeta {
            sequence: meta.sequence,
            timestamp_ns,
            driver_timestamp,
            dropped_before,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yuyv_keeps_the_luma_bytes_with_padding() {
        // 4x2 pixels, 8 bytes of YUYV per row plus 4 bytes of padding.
        let mut src = Vec::new();
        for y in 0..2u8 {
            for x in 0..4u8 {
                src.push(10 * y + x); // Y
                src.push(200); // U or V
            }
            src.extend_from_slice(&[99; 4]);
        }
        let mut dst = GrayImage::new(0, 0);
        yuyv_to_mono(&src, 4, 2, 12, &mut dst).unwrap();
        assert_eq!(dst.row(0), &[0, 1, 2, 3]);
        assert_eq!(dst.row(1), &[10, 11, 12, 13]);
        // The last row needs no padding; one byte less is too short.
        yuyv_to_mono(&src[..20], 4, 2, 12, &mut dst).unwrap();
        assert_eq!(yuyv_to_mono(&src[..19], 4, 2, 12, &mut dst), Err(20));
        // A stride shorter than a row is rejected.
        assert!(yuyv_to_mono(&src, 4, 2, 6, &mut dst).is_err());
    }

    #[test]
    fn grey_rows_are_copied_and_the_buffer_reused() {
        let src: Vec<u8> = (0..30).collect();
        let mut dst = GrayImage::new(4, 3);
        let ptr = dst.data().as_ptr();
        grey_to_mono(&src, 4, 3, 10, &mut dst).unwrap();
        assert_eq!(dst.row(2), &[20, 21, 22, 23]);
        assert_eq!(dst.data().as_ptr(), ptr, "no reallocation");
        assert_eq!(grey_to_mono(&src[..23], 4, 3, 10, &mut dst), Err(24));
    }

    #[test]
    fn timestamps_follow_the_flags() {
        let mono = Flags::TIMESTAMP_MONOTONIC.bits();
        let now = 100_000_000_000;
        assert_eq!(
            frame_time_ns(mono, now - 5_000_000_000, now),
            (now - 5_000_000_000, true)
        );
        // Unknown flags: plausible recent values are taken, others replaced.
        assert_eq!(
            frame_time_ns(0, now - 10_000_000, now),
            (now - 10_000_000, true)
        );
        assert_eq!(frame_time_ns(0, now - 3_000_000_000, now), (now, false));
        assert_eq!(frame_time_ns(0, 0, now), (now, false));
        // A wall-clock (realtime) stamp is in the future of the monotonic clock.
        let copy = Flags::TIMESTAMP_COPY.bits();
        assert_eq!(
            frame_time_ns(copy, 1_700_000_000_000_000_000, now),
            (now, false)
        );
        assert_eq!(frame_time_ns(mono, now + 1, now), (now, false));
    }

    #[test]
    fn sequence_gaps_count_as_drops() {
        let mut s = SequenceTracker::default();
        assert_eq!(s.observe(10), 0);
        assert_eq!(s.observe(11), 0);
        assert_eq!(s.observe(14), 2);
        assert_eq!(s.observe(14), 0, "repeat");
        assert_eq!(s.observe(3), 0, "restart");
        assert_eq!(s.observe(u32::MAX), 0, "backwards");
        assert_eq!(s.observe(1), 1, "wraps");
        assert_eq!(s.dropped, 3);
        s.reset();
        assert_eq!(s.observe(100), 0);
    }

    #[test]
    fn a_missing_device_is_an_error_naming_it() {
        let e = V4l2Camera::open(
            Path::new("/nonexistent/video9"),
            640,
            480,
            PixelFormat::Grey,
            30.0,
            Duration::from_millis(10),
        )
        .err()
        .unwrap();
        assert!(e.to_string().contains("/nonexistent/video9"), "{e}");
        assert!(e.needs_reopen());
    }
}
