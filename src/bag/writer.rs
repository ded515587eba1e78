//! [`BagWriter`]: records frame sets (and simulated ground truth) into an MCAP bag.
//!
//! On [`create`](BagWriter::create) the rig TOML is attached (`rig.toml`) and
//! one `foxglove.RawImage` channel per camera is declared; the ground-truth
//! channel is declared with its first pose, so recorded bags carry none.
//! [`write_frame_set`](BagWriter::write_frame_set) checks the whole set before
//! writing any of it (a rejected set leaves the bag unchanged) and reuses one
//! message and one encode buffer (no allocation per set once warm): each image
//! is copied row by row into the message, encoded, and handed to zstd.
//! [`finish`](BagWriter::finish) writes the summary (indexes, statistics) and
//! syncs the file; a bag dropped without `finish` still gets its summary from
//! the `mcap` writer's `Drop`, but I/O errors are then lost.
//!
//! A bag with an IMU ([`create_with_channels`](BagWriter::create_with_channels),
//! `imu: Some(..)`) declares the `/imu` channel (`sensor_msgs/msg/Imu`, CDR;
//! [`super::ros2_imu`]) at the start with the image channels;
//! [`write_imu`](BagWriter::write_imu) logs one sample at its own stamp into
//! the open chunk, which the next frame set's chunk sync puts on disk (the
//! samples of `(previous set, this set]` travel in this set's chunk).
//!
//! # Crash safety
//! A recorder can die without `finish` (SIGKILL, power cut): the file then
//! has no footer and no summary, and the reader salvages it by scanning its
//! records from the start (see the reader's module doc). So that such a file
//! still describes itself and loses at most one frame set:
//! - the start of the file holds the header, the `rig.toml` attachment and a
//!   small chunk with the schemas and image channels (finished at
//!   [`create`](BagWriter::create)), and the ground-truth channel of a
//!   simulated bag ([`create_with_ground_truth`](BagWriter::create_with_ground_truth));
//! - every frame set is its own chunk: [`write_frame_set`](BagWriter::write_frame_set)
//!   finishes the chunk, flushes the buffer and `fdatasync`s the file
//!   ([`File::sync_data`]) before it returns, so what it acknowledged is on
//!   disk.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use prost::Message as _;

use super::proto::{self, RawImage};
use super::ros2_imu::{self, ImuCovariance, CDR, IMU_SCHEMA, IMU_TOPIC, ROS2MSG};
use super::{
    image_topic, BagError, GROUND_TRUTH_TOPIC, MONO8, PROTOBUF, RIG_ATTACHMENT, WORLD_FRAME,
};
use crate::rig_file::RigConfig;
use crate::stream::ImuSample;
use crate::track::image::ImageView;

/// Upper bound on the uncompressed chunk size: every frame set is its own
/// chunk anyway (see "Crash safety"); a set larger than this (three 8-bit
/// images above 1.4 Mpixel each) is split into several chunks, so a reader
/// holds only a few MB at a time.
const CHUNK_SIZE: u64 = 4 << 20;

struct CameraChannel {
    name: String,
    width: usize,
    height: usize,
    channel_id: u16,
}

/// The optional channels of a bag, declared at create time so that a
/// cut-off bag still has them.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BagChannels {
    /// `/rig/ground_truth` (simulated bags).
    pub ground_truth: bool,
    /// `/imu`, with the covariances its messages carry (zero: unknown).
    pub imu: Option<ImuCovariance>,
}

/// The `/imu` channel of a bag being written.
struct ImuChannel {
    channel_id: u16,
    covariance: ImuCovariance,
    last_stamp_ns: Option<u64>,
    sequence: u32,
}

/// Writes a bag; see the module doc of [`crate::bag`] for the layout.
pub struct BagWriter {
    path: PathBuf,
    mcap: mcap::Writer<BufWriter<File>>,
    /// A second handle on the bag's file, to sync it after each chunk (the
    /// first one is inside the `mcap` writer).
    sync_handle: File,
    cameras: Vec<CameraChannel>,
    ground_truth_channel: Option<u16>,
    imu_channel: Option<ImuChannel>,
    last_timestamp_ns: Option<u64>,
    frame_sets: u64,
    /// Reused message (its `data` keeps its capacity) and encode buffer.
    image_msg: RawImage,
    encoded: Vec<u8>,
}

impl BagWriter {
    /// Creates (truncates) `path`, attaches the rig as `rig.toml` and declares
    /// the image channels `/cam{i}/image` of its cameras (the ground-truth
    /// channel is declared with the first pose, so recorded bags carry none).
    pub fn create(path: &Path, rig: &RigConfig) -> Result<Self, BagError> {
        Self::create_with_channels(path, rig, &BagChannels::default())
    }

    /// As [`create`](Self::create), for a bag that will carry ground truth
    /// (simulated): its channel is declared at the start with the image
    /// channels, so a cut-off bag whose first frame set is lost still has it.
    pub fn create_with_ground_truth(path: &Path, rig: &RigConfig) -> Result<Self, BagError> {
        let channels = BagChannels {
            ground_truth: true,
            imu: None,
        };
        Self::create_with_channels(path, rig, &channels)
    }

    /// As [`create`](Self::create), declaring the optional channels of
    /// `channels` at the start (the rig's `[imu]` block, if any, travels in
    /// `rig.toml` as every other key).
    pub fn create_with_channels(
        path: &Path,
        rig: &RigConfig,
        channels: &BagChannels,
    ) -> Result<Self, BagError> {
        let ground_truth = channels.ground_truth;
        let path_buf = path.to_path_buf();
        // The attachment must parse back, or the bag would not open.
        let rig_toml = rig.to_toml_string();
        RigConfig::from_toml_str(&rig_toml, &rig_attachment_path(path)).map_err(|source| {
            BagError::InvalidRig {
                path: path_buf.clone(),
                source,
            }
        })?;
        let file = File::create(path).map_err(|source| BagError::Io {
            path: path_buf.clone(),
            what: "cannot create the bag".into(),
            source,
        })?;
        let sync_handle = file.try_clone().map_err(|source| BagError::Io {
            path: path_buf.clone(),
            what: "cannot duplicate the bag's file handle".into(),
            source,
        })?;
        let mcap_err = |what: &str| {
            let path = path_buf.clone();
            let what = what.to_string();
            move |source| BagError::Mcap { path, what, source }
        };
        let options = mcap::WriteOptions::new()
            .library(format!("spherevo {}", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            // Single-threaded zstd: a recorder must not steal the cores of the
            // real-time stages.
            .compression_threads(0)
            .chunk_size(Some(CHUNK_SIZE));
        let mut mcap = options
            .create(BufWriter::new(file))
            .map_err(mcap_err("cannot start the MCAP file"))?;
        mcap.attach(&mcap::Attachment {
            log_time: 0,
            create_time: 0,
            name: RIG_ATTACHMENT.into(),
            media_type: "application/toml".into(),
            data: rig_toml.as_bytes().into(),
        })
        .map_err(mcap_err("cannot write the rig.toml attachment"))?;
        let schema_id = mcap
            .add_schema(
                proto::RAW_IMAGE_SCHEMA,
                PROTOBUF,
                &proto::raw_image_descriptor_set(),
            )
            .map_err(mcap_err("cannot write the RawImage schema"))?;
        let mut cameras = Vec::with_capacity(rig.cameras.len());
        for (i, cam) in rig.cameras.iter().enumerate() {
            let channel_id = mcap
                .add_channel(schema_id, &image_topic(i), PROTOBUF, &BTreeMap::new())
                .map_err(mcap_err("cannot write an image channel"))?;
            cameras.push(CameraChannel {
                name: cam.name.clone(),
                width: cam.width as usize,
                height: cam.height as usize,
                channel_id,
            });
        }
        let mut writer = Self {
            path: path_buf,
            mcap,
            sync_handle,
            cameras,
            ground_truth_channel: None,
            imu_channel: None,
            last_timestamp_ns: None,
            frame_sets: 0,
            image_msg: RawImage {
                encoding: MONO8.into(),
                ..Default::default()
            },
            encoded: Vec::new(),
        };
        // The schemas and channels go into a chunk of their own, so that the
        // start of a cut-off bag describes it.
        if ground_truth {
            writer.ground_truth_channel()?;
        }
        if let Some(covariance) = channels.imu {
            writer.declare_imu_channel(covariance)?;
        }
        writer.sync_chunk(None)?;
        Ok(writer)
    }

    /// Finishes the open chunk (the frame set at `timestamp_ns`, or the
    /// schemas and channels), flushes it and syncs the file's data.
    fn sync_chunk(&mut self, timestamp_ns: Option<u64>) -> Result<(), BagError> {
        let what = |verb: &str| match timestamp_ns {
            Some(t) => format!("cannot {verb} the chunk of the frame set at {t} ns"),
            None => format!("cannot {verb} the chunk of the schemas and channels"),
        };
        self.mcap.flush().map_err(|source| BagError::Mcap {
            path: self.path.clone(),
            what: what("write"),
            source,
        })?;
        self.sync_handle.sync_data().map_err(|source| BagError::Io {
            path: self.path.clone(),
            what: what("sync"),
            source,
        })
    }

    /// The bag file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Frame sets written so far.
    pub fn frame_sets_written(&self) -> u64 {
        self.frame_sets
    }

    /// Writes one frame set: `images[i]` is camera `i`'s image (its size must
    /// be the rig's), all logged at `timestamp_ns` (mid-exposure), which must
    /// increase from set to set. `ground_truth` is `T_world_rig` (simulated
    /// bags). Rows are packed (`step == width`) whatever the view's stride.
    pub fn write_frame_set(
        &mut self,
        timestamp_ns: u64,
        images: &[ImageView<'_>],
        ground_truth: Option<&Isometry3<f64>>,
    ) -> Result<(), BagError> {
        self.check_frame_set(timestamp_ns, images, ground_truth)?;
        let stamp = proto::timestamp_from_ns(timestamp_ns);
        let sequence = self.frame_sets as u32; // wraps after 2^32 sets, as MCAP allows
        for (i, (cam, img)) in self.cameras.iter().zip(images).enumerate() {
            let msg = &mut self.image_msg;
            msg.timestamp = Some(stamp);
            msg.frame_id.clone_from(&cam.name);
            msg.width = cam.width as u32;
            msg.height = cam.height as u32;
            msg.step = cam.width as u32;
            msg.data.clear();
            for y in 0..img.height() {
                msg.data.extend_from_slice(img.row(y));
            }
            self.encoded.clear();
            msg.encode(&mut self.encoded)
                .map_err(|e| BagError::InvalidInput {
                    path: self.path.clone(),
                    detail: format!("cannot encode the image of `{}`: {e}", cam.name),
                })?;
            let header = mcap::records::MessageHeader {
                channel_id: cam.channel_id,
                sequence,
                log_time: timestamp_ns,
                publish_time: timestamp_ns,
            };
            self.mcap
                .write_to_known_channel(&header, &self.encoded)
                .map_err(|source| BagError::Mcap {
                    path: self.path.clone(),
                    what: format!("cannot write {} at {timestamp_ns} ns", image_topic(i)),
                    source,
                })?;
        }
        if let Some(t_world_rig) = ground_truth {
            self.write_ground_truth(timestamp_ns, sequence, t_world_rig)?;
        }
        self.last_timestamp_ns = Some(timestamp_ns);
        self.frame_sets += 1;
        self.sync_chunk(Some(timestamp_ns))
    }

    fn check_frame_set(
        &self,
        timestamp_ns: u64,
        images: &[ImageView<'_>],
        ground_truth: Option<&Isometry3<f64>>,
    ) -> Result<(), BagError> {
        let invalid = |detail: String| BagError::InvalidInput {
            path: self.path.clone(),
            detail,
        };
        if images.len() != self.cameras.len() {
            return Err(invalid(format!(
                "frame set at {timestamp_ns} ns has {} images, the rig has {} cameras",
                images.len(),
                self.cameras.len()
            )));
        }
        if let Some(last) = self.last_timestamp_ns {
            if timestamp_ns <= last {
                return Err(invalid(format!(
                    "frame set timestamps must increase: {timestamp_ns} ns after {last} ns"
                )));
            }
        }
        for (cam, img) in self.cameras.iter().zip(images) {
            if (img.width(), img.height()) != (cam.width, cam.height) {
                return Err(invalid(format!(
                    "camera `{}` is {}x{} in the rig, its image at {timestamp_ns} ns is {}x{}",
                    cam.name,
                    cam.width,
                    cam.height,
                    img.width(),
                    img.height()
                )));
            }
        }
        if let Some(t) = ground_truth {
            let q = t.rotation.quaternion();
            let finite = t.translation.vector.iter().all(|v| v.is_finite())
                && q.coords.iter().all(|v| v.is_finite());
            if !finite || (q.norm() - 1.0).abs() > 1e-6 {
                return Err(invalid(format!(
                    "ground truth at {timestamp_ns} ns is not a finite rigid motion"
                )));
            }
        }
        Ok(())
    }

    fn declare_imu_channel(&mut self, covariance: ImuCovariance) -> Result<(), BagError> {
        let mcap_err = |what: &str| {
            let path = self.path.clone();
            let what = what.to_string();
            move |source| BagError::Mcap { path, what, source }
        };
        let schema_id = self
            .mcap
            .add_schema(IMU_SCHEMA, ROS2MSG, ros2_imu::IMU_SCHEMA_TEXT.as_bytes())
            .map_err(mcap_err("cannot write the sensor_msgs/msg/Imu schema"))?;
        let channel_id = self
            .mcap
            .add_channel(schema_id, IMU_TOPIC, CDR, &BTreeMap::new())
            .map_err(mcap_err("cannot write the /imu channel"))?;
        self.imu_channel = Some(ImuChannel {
            channel_id,
            covariance,
            last_stamp_ns: None,
            sequence: 0,
        });
        Ok(())
    }

    /// Writes one IMU sample on `/imu`, logged at its stamp, which must
    /// increase from sample to sample; its values must be finite. The bag
    /// must have been created with an IMU channel. The sample reaches the
    /// disk with the next frame set's chunk (or [`finish`](Self::finish)).
    pub fn write_imu(&mut self, sample: &ImuSample) -> Result<(), BagError> {
        let invalid = |detail: String| BagError::InvalidInput {
            path: self.path.clone(),
            detail,
        };
        let t = sample.timestamp_ns;
        let Some(imu) = self.imu_channel.as_mut() else {
            return Err(invalid(format!(
                "IMU sample at {t} ns: the bag was created without an {IMU_TOPIC} channel"
            )));
        };
        if let Some(last) = imu.last_stamp_ns {
            if t <= last {
                return Err(invalid(format!(
                    "IMU stamps must increase: {t} ns after {last} ns"
                )));
            }
        }
        if !sample.is_finite() || i32::try_from(t / 1_000_000_000).is_err() {
            return Err(invalid(format!(
                "IMU sample at {t} ns is not finite or its stamp does not fit a ROS 2 time"
            )));
        }
        ros2_imu::encode_imu(sample, &imu.covariance, &mut self.encoded);
        let header = mcap::records::MessageHeader {
            channel_id: imu.channel_id,
            sequence: imu.sequence,
            log_time: t,
            publish_time: t,
        };
        imu.sequence = imu.sequence.wrapping_add(1);
        imu.last_stamp_ns = Some(t);
        self.mcap
            .write_to_known_channel(&header, &self.encoded)
            .map_err(|source| BagError::Mcap {
                path: self.path.clone(),
                what: format!("cannot write {IMU_TOPIC} at {t} ns"),
                source,
            })
    }

    /// The ground-truth channel, declared (with its schema) on first use.
    fn ground_truth_channel(&mut self) -> Result<u16, BagError> {
        if let Some(id) = self.ground_truth_channel {
            return Ok(id);
        }
        let mcap_err = |what: &str| {
            let path = self.path.clone();
            let what = what.to_string();
            move |source| BagError::Mcap { path, what, source }
        };
        let schema_id = self
            .mcap
            .add_schema(
                proto::POSE_IN_FRAME_SCHEMA,
                PROTOBUF,
                &proto::pose_in_frame_descriptor_set(),
            )
            .map_err(mcap_err("cannot write the PoseInFrame schema"))?;
        let id = self
            .mcap
            .add_channel(schema_id, GROUND_TRUTH_TOPIC, PROTOBUF, &BTreeMap::new())
            .map_err(mcap_err("cannot write the ground-truth channel"))?;
        self.ground_truth_channel = Some(id);
        Ok(id)
    }

    fn write_ground_truth(
        &mut self,
        timestamp_ns: u64,
        sequence: u32,
        t_world_rig: &Isometry3<f64>,
    ) -> Result<(), BagError> {
        let channel_id = self.ground_truth_channel()?;
        let mcap_err = |what: &str| {
            let path = self.path.clone();
            let what = what.to_string();
            move |source| BagError::Mcap { path, what, source }
        };
        let p = &t_world_rig.translation.vector;
        let q = t_world_rig.rotation.quaternion();
        let msg = proto::PoseInFrame {
            timestamp: Some(proto::timestamp_from_ns(timestamp_ns)),
            frame_id: WORLD_FRAME.into(),
            pose: Some(proto::Pose {
                position: Some(proto::Vector3 {
                    x: p.x,
                    y: p.y,
                    z: p.z,
                }),
                orientation: Some(proto::Quaternion {
                    x: q.i,
                    y: q.j,
                    z: q.k,
                    w: q.w,
                }),
            }),
        };
        self.encoded.clear();
        msg.encode(&mut self.encoded)
            .map_err(|e| BagError::InvalidInput {
                path: self.path.clone(),
                detail: format!("cannot encode the ground truth: {e}"),
            })?;
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence,
            log_time: timestamp_ns,
            publish_time: timestamp_ns,
        };
        self.mcap
            .write_to_known_channel(&header, &self.encoded)
            .map_err(mcap_err("cannot write the ground truth"))
    }

    /// Writes the summary section and footer, flushes and syncs the file.
    /// Returns the number of frame sets written.
    pub fn finish(mut self) -> Result<u64, BagError> {
        self.mcap.finish().map_err(|source| BagError::Mcap {
            path: self.path.clone(),
            what: "cannot write the summary".into(),
            source,
        })?;
        let io_err = |what: &str, source| BagError::Io {
            path: self.path.clone(),
            what: what.into(),
            source,
        };
        let file = self
            .mcap
            .into_inner()
            .into_inner()
            .map_err(|e| io_err("cannot flush the bag", e.into_error()))?;
        file.sync_all()
            .map_err(|e| io_err("cannot sync the bag", e))?;
        Ok(self.frame_sets)
    }
}

/// The path named in errors about a bag's `rig.toml` (`<bag>#rig.toml`).
pub(super) fn rig_attachment_path(bag: &Path) -> PathBuf {
    let mut s = bag.as_os_str().to_owned();
    s.push("#");
    s.push(RIG_ATTACHMENT);
    PathBuf::from(s)
}
