//! MCAP bags: recorded (or simulated) frame sets of the rig, written by
//! [`BagWriter`] and read back by [`BagReader`].
//!
//! # Why MCAP
//! - **Foxglove-compatible**: images are `foxglove.RawImage` and ground truth is
//!   `foxglove.PoseInFrame`, protobuf-encoded, so a bag opens in Foxglove Studio
//!   (Image and 3D panels) and in the Python `mcap` + `mcap-protobuf-support`
//!   reader (`scripts/check_bag.py`) with no spherevo code.
//! - **Self-describing**: each channel carries its protobuf schema (a serialized
//!   `FileDescriptorSet`), and the rig TOML (intrinsics, distortion,
//!   `R_rig_cam`, offsets) travels as the attachment `rig.toml`, so a bag alone
//!   is enough to replay or calibrate.
//! - **Indexed**: chunk and attachment indexes in the summary section let the
//!   reader find `rig.toml` without a scan and stream chunks in log-time order,
//!   so a 270 MB bag (300 frame sets x 3 cameras x 300 KB) is read one chunk
//!   (one frame set) at a time.
//! - **Crash-safe**: the writer puts `rig.toml`, the schemas and the channels
//!   at the start and syncs every frame set as its own chunk, so a recording
//!   cut off (SIGKILL, power loss) loses at most the set being written; the
//!   reader's salvage mode ([`Recovery::Salvage`]) reads such a bag, and one
//!   with damaged chunks, by a linear scan (`reader` module doc).
//!
//! # Layout (the contract of `docs/contracts.md`, section "Bag")
//! | topic | schema | content |
//! |---|---|---|
//! | `/cam{i}/image` | `foxglove.RawImage` | mono8, `frame_id` = camera `i`'s name, `step >= width`, `data.len() == step * height` |
//! | `/rig/ground_truth` | `foxglove.PoseInFrame` | simulated bags only: `T_world_rig`, `frame_id = "world"` |
//! | `/imu` | `sensor_msgs/msg/Imu` (`ros2msg` schema, `cdr` messages) | optional: one gyro + accelerometer sample per message, logged at its `header.stamp` ([`ros2_imu`]) |
//! | attachment `rig.toml` | `application/toml` | the [`RigConfig`](crate::rig_file::RigConfig) of the cameras above |
//!
//! Camera `i` is the `i`-th `[[cameras]]` block of `rig.toml` (with an `[imu]`
//! block giving `R_rig_imu` when the bag has an IMU). Every message of
//! one frame set has the same log time, which is also the message's own
//! `timestamp`: the mid-exposure time of the set in nanoseconds
//! (`CLOCK_MONOTONIC` on the vehicle, simulated time in `sim`). Chunks are
//! zstd-compressed. IMU messages have their own log times; the reader gives
//! each frame set the samples stamped in `(previous set, this set]`.
//!
//! # Errors
//! Every [`BagError`] names the bag file and, where there is one, the record
//! (topic, message index on that topic, log time). Bad input never panics and
//! never hangs: offsets and lengths from the file are bounds-checked against
//! the file size before any read or allocation, the summary section is
//! CRC-checked, and the one record type whose parser in the `mcap` crate
//! trusts its lengths (attachments) is parsed here.
//!
//! The CRC-32 below is hand-written (20 lines) because the summary and
//! attachment checks need one and the crate's dependency list is fixed.

mod decode;
mod error;
pub mod proto;
mod reader;
pub mod ros2_imu;
mod scan;
pub mod source;
mod stream;
mod writer;

pub use error::BagError;
pub use reader::{BagReader, FrameSetRecord, Recovery, SalvageNote};
pub use ros2_imu::{ImuCovariance, IMU_TOPIC};
pub use source::BagSource;
pub use stream::FrameSets;
pub use writer::{BagChannels, BagWriter};

/// Topic of camera `i`'s images.
pub fn image_topic(camera: usize) -> String {
    format!("/cam{camera}/image")
}

/// Topic of the simulated ground-truth pose `T_world_rig`.
pub const GROUND_TRUTH_TOPIC: &str = "/rig/ground_truth";
/// Name of the attachment that holds the rig TOML.
pub const RIG_ATTACHMENT: &str = "rig.toml";
/// `frame_id` of the ground-truth poses.
pub const WORLD_FRAME: &str = "world";
/// The only image encoding spherevo writes and reads.
pub const MONO8: &str = "mono8";
/// MCAP message and schema encoding of every channel.
pub const PROTOBUF: &str = "protobuf";

/// Length of the MCAP magic at both ends of the file.
pub(crate) const MAGIC_LEN: u64 = 8;

/// CRC-32 (IEEE 802.3, reflected polynomial 0xEDB88320), as MCAP uses for its
/// summary, attachment, chunk and data-section checksums.
pub(crate) fn crc32(data: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut table = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
                k += 1;
            }
            table[i] = c;
            i += 1;
        }
        table
    };
    let mut crc = 0xFFFF_FFFFu32;
    for &b in data {
        crc = TABLE[((crc ^ b as u32) & 0xFF) as usize] ^ (crc >> 8);
    }
    crc ^ 0xFFFF_FFFF
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_matches_the_standard_check_value() {
        // The CRC-32/ISO-HDLC check value of "123456789".
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(b""), 0);
    }

    #[test]
    fn topics_are_as_documented() {
        assert_eq!(image_topic(2), "/cam2/image");
    }
}
