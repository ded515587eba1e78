//! [`BagReader`]: opens a bag, checks that it describes itself, and streams
//! its frame sets ([`FrameSets`]).
//!
//! Files: this one opens (footer, summary, rig, channels); `scan` is the
//! linear salvage scan, `stream` the frame-set iterator, `decode` the
//! message decoding, `reader_tests` the tests.
//!
//! Opening reads only the ends of the file: the start magic, the footer, the
//! summary section (CRC-checked, then parsed record by record after checking
//! that each record fits) and the `rig.toml` attachment that the summary's
//! attachment index points to. Every offset and length taken from the file is
//! checked against the file's size before it is used. The channels are then
//! checked against the rig: `/cam{i}/image` for every camera `i`, no more,
//! with the `foxglove.RawImage` protobuf schema (field numbers and types
//! verified, see [`proto::check_schema`]), and `/imu`, if present, with the
//! `sensor_msgs/msg/Imu` `ros2msg` schema and `cdr` messages.
//!
//! Iterating streams the chunks in log-time order of their first message, one
//! chunk at a time through `mcap`'s sans-io `LinearReader` (which decompresses
//! and checks the chunk's CRC), and merges messages by `(log time, chunk,
//! position)`: a message is released once no chunk still to be read can hold
//! an earlier one, so overlapping chunks are ordered too. Messages with one log
//! time form a frame set. Memory: one chunk (one frame set in spherevo's
//! bags, at most 4 MB) plus its decoded images; no memory map (the crate has
//! no `unsafe`) and no full read.
//!
//! # Salvage ([`Recovery::Salvage`])
//! [`BagReader::open`] is strict: a bag without a valid footer and summary is
//! refused and the first damaged chunk ends the stream. With
//! [`BagReader::open_with`]`(path, Recovery::Salvage)`:
//! - a bag whose footer or summary is missing or damaged (a recording cut
//!   off) is opened by a linear scan of its records from the start magic
//!   (`scan` module): the `rig.toml` attachment, the schemas and channels
//!   (top-level, or in the first chunks, where the `mcap` writer puts them)
//!   and every complete chunk before the first incomplete or invalid record.
//!   [`BagReader::salvage_note`] says why and where the bag ends;
//! - a chunk that fails its CRC, decompression or parsing is skipped whole
//!   (its messages are buffered until the chunk has been checked), and the
//!   iterator yields [`BagError::Skipped`] naming its byte offset and the
//!   frame sets lost, counted from the chunk's message index records
//!   ("unknown" if those are damaged too); a malformed or misplaced message
//!   is skipped the same way;
//! - a frame set left without a camera's image is dropped
//!   ([`BagError::IncompleteFrameSet`], as in strict mode);
//! - [`FrameSets::skipped_frame_sets`] counts the frame sets lost, each once.

use std::collections::HashMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::records::{op, ChunkIndex, Record};
use nalgebra::Isometry3;

use super::ros2_imu::{CDR, IMU_SCHEMA, IMU_TOPIC, ROS2MSG};
use super::scan::{indexed_log_times, scan, ChunkEntry, Scan};
use super::stream::{read_chunk_records, FrameSets};
use super::writer::rig_attachment_path;
use super::{crc32, image_topic, proto, BagError, GROUND_TRUTH_TOPIC, PROTOBUF, RIG_ATTACHMENT};
use crate::rig_file::{ConfigError, RigConfig};
use crate::stream::ImuSample;
use crate::track::image::GrayImage;

/// MCAP magic, at both ends of the file.
const MAGIC: &[u8] = mcap::MAGIC;
/// Footer record (opcode, length, summary start, summary offset start, CRC) + end magic.
const FOOTER_AND_MAGIC: u64 = 1 + 8 + 8 + 8 + 4 + 8;
/// Largest summary section accepted (a 1 GB bag has a few hundred kB).
const MAX_SUMMARY: u64 = 256 << 20;
/// Largest attachment `rig.toml` accepted.
pub(super) const MAX_RIG_ATTACHMENT: u64 = 16 << 20;
/// Largest chunk (compressed or not) or record accepted: far above an
/// 8192 x 8192 mono8 image (64 MiB), far below what would exhaust memory.
pub(super) const MAX_RECORD: u64 = 512 << 20;

/// One frame set read from a bag.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameSetRecord {
    /// Mid-exposure time of the set, ns (the messages' log time).
    pub timestamp_ns: u64,
    /// `images[i]` is camera `i`'s image (`rig.toml`'s `i`-th camera).
    pub images: Vec<GrayImage>,
    /// `T_world_rig` at this time, in simulated bags.
    pub ground_truth: Option<Isometry3<f64>>,
    /// The `/imu` samples stamped in `(previous set's timestamp, this one's]`
    /// (the first set: every sample up to it), oldest first; empty without
    /// an IMU channel.
    pub imu: Vec<ImuSample>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Role {
    Camera(usize),
    GroundTruth,
    Imu,
}

#[derive(Clone, Debug)]
pub(super) struct CameraSpec {
    pub name: String,
    pub topic: String,
    pub width: usize,
    pub height: usize,
}

/// How [`BagReader::open_with`] treats a damaged bag.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Recovery {
    /// Refuse a bag without a valid footer and summary; the first damaged
    /// chunk or message ends the stream with an error.
    #[default]
    Strict,
    /// Read what can be read; see "Salvage" in the module doc.
    Salvage,
}

/// How a bag without a usable footer or summary was opened: by a linear scan.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SalvageNote {
    /// Why the footer and summary could not be used.
    pub reason: String,
    /// Where the scan stopped: the end of what is read of the bag.
    pub end: u64,
    /// The file's size.
    pub file_len: u64,
    /// Why the scan stopped there.
    pub stop: String,
    /// Chunks found before `end`.
    pub chunks: usize,
}

impl std::fmt::Display for SalvageNote {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}; salvaging by a linear scan: the bag ends at byte {} of {} ({}), {} complete chunks before it",
            self.reason, self.end, self.file_len, self.stop, self.chunks
        )
    }
}

/// An opened bag: its rig and channels, checked; see the module doc.
#[derive(Debug)]
pub struct BagReader {
    path: PathBuf,
    recovery: Recovery,
    file_len: u64,
    rig: RigConfig,
    cameras: Vec<CameraSpec>,
    roles: HashMap<u16, Role>,
    ground_truth_channel: Option<u16>,
    imu_channel: Option<u16>,
    /// Chunks in reading order (first log time, then file position).
    chunks: Vec<ChunkEntry>,
    stats: Option<mcap::records::Statistics>,
    /// Frame sets listed by the message indexes (salvaged bags, no statistics).
    indexed_frame_sets: Option<u64>,
    salvage: Option<SalvageNote>,
}

impl BagReader {
    /// Opens and checks a bag, strictly. Fails, naming the file, if it is not
    /// MCAP, is truncated or corrupt, has no summary, lacks or has an invalid
    /// `rig.toml`, or lacks a camera's image channel.
    pub fn open(path: &Path) -> Result<Self, BagError> {
        Self::open_with(path, Recovery::Strict)
    }

    /// Opens and checks a bag; with [`Recovery::Salvage`] a bag whose footer
    /// or summary is missing or damaged is opened by a linear scan (see the
    /// module doc). The rig and channel checks are the same in both modes.
    pub fn open_with(path: &Path, recovery: Recovery) -> Result<Self, BagError> {
        let ctx = Ctx { path };
        let mut file = File::open(path).map_err(|e| ctx.io("cannot open the bag", e))?;
        let file_len = file
            .metadata()
            .map_err(|e| ctx.io("cannot stat the bag", e))?
            .len();
        check_start_magic(&ctx, &mut file, file_len)?;
        match open_indexed(&ctx, &mut file, file_len) {
            Ok((summary, chunks, data_end)) => {
                let rig = read_rig(&ctx, &mut file, &summary, data_end)?;
                let cameras = camera_specs(&rig);
                let (roles, ground_truth_channel) = check_channels(&ctx, &summary, &cameras)?;
                let imu_channel = imu_channel_of(&roles);
                Ok(Self {
                    path: path.to_path_buf(),
                    recovery,
                    file_len,
                    rig,
                    cameras,
                    roles,
                    ground_truth_channel,
                    imu_channel,
                    chunks,
                    stats: summary.stats,
                    indexed_frame_sets: None,
                    salvage: None,
                })
            }
            Err(e) if recovery == Recovery::Salvage && index_damage(&e) => {
                let reason = match &e {
                    BagError::Truncated { detail, .. } => format!("truncated: {detail}"),
                    BagError::Corrupt { detail, .. } => format!("corrupt: {detail}"),
                    BagError::Unsupported { detail, .. } => format!("unsupported: {detail}"),
                    other => other.to_string(),
                };
                let found = scan(&ctx, &mut file, file_len)?;
                Self::open_scanned(&ctx, file, file_len, found, reason)
            }
            Err(e) => Err(e),
        }
    }

    /// Builds the reader from a linear scan (salvage).
    fn open_scanned(
        ctx: &Ctx,
        mut file: File,
        file_len: u64,
        found: Scan,
        reason: String,
    ) -> Result<Self, BagError> {
        let note = SalvageNote {
            reason,
            end: found.end,
            file_len,
            stop: found.stop.clone(),
            chunks: found.chunks.len(),
        };
        let rig = match found.rigs.as_slice() {
            [one] => rig_from_body(ctx, one.offset, &one.body)?,
            [] => {
                return Err(ctx.missing_rig(format!(
                    "none in the bag before byte {} ({note})",
                    found.end
                )))
            }
            many => {
                return Err(ctx.missing_rig(format!("{} attachments have that name", many.len())))
            }
        };
        let cameras = camera_specs(&rig);
        let mut chunks = found.chunks;
        chunks.sort_by_key(|c| (c.index.message_start_time, c.index.chunk_start_offset));
        // Schemas and channels: top-level records, then those in the chunks
        // (where the `mcap` writer puts them) up to the first intact chunk
        // with messages, further only while a camera's channel is missing.
        let mut schemas: Vec<mcap::Schema<'static>> = found.schemas;
        let mut channels: Vec<mcap::records::Channel> = found.channels;
        let mut by_file_order: Vec<&ChunkEntry> = chunks.iter().collect();
        by_file_order.sort_by_key(|c| c.index.chunk_start_offset);
        for entry in by_file_order {
            let has_all_cameras = |channels: &[mcap::records::Channel]| {
                cameras
                    .iter()
                    .all(|cam| channels.iter().any(|c| c.topic == cam.topic))
            };
            let mut saw_message = false;
            let mut found_schemas = Vec::new();
            let mut found_channels = Vec::new();
            let read = read_chunk_records(&mut file, ctx, &entry.index, |opcode, data| {
                match opcode {
                    op::MESSAGE => saw_message = true,
                    op::SCHEMA | op::CHANNEL => match mcap::parse_record(opcode, data) {
                        Ok(Record::Schema { header, data }) => found_schemas.push(mcap::Schema {
                            id: header.id,
                            name: header.name,
                            encoding: header.encoding,
                            data: std::borrow::Cow::Owned(data.into_owned()),
                        }),
                        Ok(Record::Channel(c)) => found_channels.push(c),
                        _ => {}
                    },
                    _ => {}
                }
                Ok(())
            });
            if read.is_ok() {
                for s in found_schemas {
                    if !schemas.iter().any(|have| have.id == s.id) {
                        schemas.push(s);
                    }
                }
                for c in found_channels {
                    if !channels.iter().any(|have| have.id == c.id) {
                        channels.push(c);
                    }
                }
            }
            // A damaged chunk may have held the ground truth's channel
            // (declared with the first pose): go on to an intact one.
            if read.is_ok() && saw_message && has_all_cameras(&channels) {
                break;
            }
        }
        let mut summary = mcap::Summary::default();
        for s in schemas {
            summary.schemas.insert(s.id, Arc::new(s));
        }
        add_channels(ctx, &mut summary, channels)?;
        let (roles, ground_truth_channel) = check_channels(ctx, &summary, &cameras)?;
        let imu_channel = imu_channel_of(&roles);
        let mut indexed = 0u64;
        for c in &chunks {
            if let Some(span) = c.message_indexes {
                let is_camera = |id: u16| matches!(roles.get(&id), Some(Role::Camera(_)));
                if let Some(t) = indexed_log_times(ctx, &mut file, file_len, span, is_camera) {
                    indexed += t.len() as u64;
                }
            }
        }
        Ok(Self {
            path: ctx.path.to_path_buf(),
            recovery: Recovery::Salvage,
            file_len,
            rig,
            cameras,
            roles,
            ground_truth_channel,
            imu_channel,
            chunks,
            stats: None,
            indexed_frame_sets: Some(indexed),
            salvage: Some(note),
        })
    }

    /// How the bag was salvaged, if it had no usable footer or summary.
    pub fn salvage_note(&self) -> Option<&SalvageNote> {
        self.salvage.as_ref()
    }

    /// The mode the bag was opened in.
    pub fn recovery(&self) -> Recovery {
        self.recovery
    }

    /// The bag file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The rig of the `rig.toml` attachment (validated like a rig file).
    pub fn rig(&self) -> &RigConfig {
        &self.rig
    }

    /// Number of cameras (= image channels).
    pub fn camera_count(&self) -> usize {
        self.cameras.len()
    }

    fn count_of(&self, channel_id: u16) -> u64 {
        self.stats
            .as_ref()
            .and_then(|s| s.channel_message_counts.get(&channel_id).copied())
            .unwrap_or(0)
    }

    /// Whether the bag has ground-truth poses (a `/rig/ground_truth` channel
    /// with messages; in a salvaged bag, a ground-truth channel).
    pub fn has_ground_truth(&self) -> bool {
        match self.stats {
            Some(_) => self
                .ground_truth_channel
                .is_some_and(|id| self.count_of(id) > 0),
            None => self.ground_truth_channel.is_some(),
        }
    }

    /// Whether the bag has an `/imu` channel (its samples fill
    /// [`FrameSetRecord::imu`]).
    pub fn has_imu(&self) -> bool {
        self.imu_channel.is_some()
    }

    /// IMU messages according to the summary statistics (0 if unknown).
    pub fn imu_sample_count(&self) -> u64 {
        self.imu_channel.map_or(0, |id| self.count_of(id))
    }

    /// Number of frame sets according to the summary statistics: the largest
    /// image count of any camera (0 without statistics). Sets missing a camera
    /// still count. In a salvaged bag: the frame sets the message indexes of
    /// its complete chunks list.
    pub fn frame_set_count(&self) -> u64 {
        if let Some(n) = self.indexed_frame_sets {
            return n;
        }
        self.roles
            .iter()
            .filter(|(_, r)| matches!(r, Role::Camera(_)))
            .map(|(&id, _)| self.count_of(id))
            .max()
            .unwrap_or(0)
    }

    /// First and last log time of any message, ns (from the statistics).
    pub fn time_range_ns(&self) -> Option<(u64, u64)> {
        self.stats
            .as_ref()
            .filter(|s| s.message_count > 0)
            .map(|s| (s.message_start_time, s.message_end_time))
    }

    /// Streams the frame sets in time order. Each item is a complete set, or
    /// [`BagError::IncompleteFrameSet`] for a set missing a camera (iteration
    /// goes on), or another error, after which the iterator ends.
    pub fn frame_sets(&self) -> Result<FrameSets, BagError> {
        let ctx = Ctx { path: &self.path };
        let file = File::open(&self.path).map_err(|e| ctx.io("cannot open the bag", e))?;
        Ok(FrameSets::new(
            self.path.clone(),
            file,
            self.file_len,
            self.recovery,
            self.chunks.clone(),
            self.cameras.clone(),
            self.roles.clone(),
        ))
    }
}

/// Whether an error of the footer/summary path means damage a linear scan
/// may get around (not an I/O error).
fn index_damage(e: &BagError) -> bool {
    matches!(
        e,
        BagError::Truncated { .. } | BagError::Corrupt { .. } | BagError::Unsupported { .. }
    )
}

fn imu_channel_of(roles: &HashMap<u16, Role>) -> Option<u16> {
    roles
        .iter()
        .find(|(_, r)| **r == Role::Imu)
        .map(|(&id, _)| id)
}

fn camera_specs(rig: &RigConfig) -> Vec<CameraSpec> {
    rig.cameras
        .iter()
        .enumerate()
        .map(|(i, c)| CameraSpec {
            name: c.name.clone(),
            topic: image_topic(i),
            width: c.width as usize,
            height: c.height as usize,
        })
        .collect()
}

/// The footer/summary path: footer, summary, chunk indexes; returns the
/// summary, the chunks in reading order and the end of the data section.
fn open_indexed(
    ctx: &Ctx,
    file: &mut File,
    file_len: u64,
) -> Result<(mcap::Summary, Vec<ChunkEntry>, u64), BagError> {
    if file_len < MAGIC.len() as u64 + FOOTER_AND_MAGIC {
        return Err(ctx.truncated(format!(
            "{file_len} bytes, shorter than the smallest MCAP file"
        )));
    }
    let footer = read_footer(ctx, file, file_len)?;
    let summary = read_summary(ctx, file, file_len, &footer)?;
    let chunks = check_chunk_indexes(ctx, &summary, footer.summary_start)?;
    let chunks = chunks
        .into_iter()
        .map(|index| {
            let start = index.message_index_offsets.values().min().copied();
            let message_indexes = start.map(|s| (s, index.message_index_length));
            ChunkEntry {
                index,
                message_indexes,
            }
        })
        .collect();
    Ok((summary, chunks, footer.summary_start))
}

/// Names the bag in errors.
pub(super) struct Ctx<'a> {
    pub path: &'a Path,
}

impl Ctx<'_> {
    pub(super) fn io(&self, what: &str, source: std::io::Error) -> BagError {
        BagError::Io {
            path: self.path.to_path_buf(),
            what: what.into(),
            source,
        }
    }
    pub(super) fn truncated(&self, detail: impl Into<String>) -> BagError {
        BagError::Truncated {
            path: self.path.to_path_buf(),
            detail: detail.into(),
        }
    }
    pub(super) fn corrupt(&self, detail: impl Into<String>) -> BagError {
        BagError::Corrupt {
            path: self.path.to_path_buf(),
            detail: detail.into(),
        }
    }
    fn unsupported(&self, detail: impl Into<String>) -> BagError {
        BagError::Unsupported {
            path: self.path.to_path_buf(),
            detail: detail.into(),
        }
    }
    fn bad_channel(&self, topic: &str, detail: impl Into<String>) -> BagError {
        BagError::BadChannel {
            path: self.path.to_path_buf(),
            topic: topic.into(),
            detail: detail.into(),
        }
    }
    fn missing_rig(&self, detail: impl Into<String>) -> BagError {
        BagError::MissingRig {
            path: self.path.to_path_buf(),
            detail: detail.into(),
        }
    }

    /// Reads `len` bytes at `offset` (already checked to lie in the file).
    pub(super) fn read_at(
        &self,
        file: &mut File,
        offset: u64,
        len: u64,
        what: &str,
    ) -> Result<Vec<u8>, BagError> {
        let len_usize = usize::try_from(len)
            .map_err(|_| self.corrupt(format!("{what}: length {len} does not fit in memory")))?;
        file.seek(SeekFrom::Start(offset))
            .map_err(|e| self.io(&format!("cannot seek to {what}"), e))?;
        let mut buf = vec![0u8; len_usize];
        file.read_exact(&mut buf).map_err(|e| {
            if e.kind() == std::io::ErrorKind::UnexpectedEof {
                self.truncated(format!(
                    "{what} (bytes {offset}..{}) is past the end",
                    offset + len
                ))
            } else {
                self.io(&format!("cannot read {what}"), e)
            }
        })?;
        Ok(buf)
    }
}

fn check_start_magic(ctx: &Ctx, file: &mut File, file_len: u64) -> Result<(), BagError> {
    let n = file_len.min(MAGIC.len() as u64);
    let head = ctx.read_at(file, 0, n, "the start magic")?;
    if head.as_slice() != &MAGIC[..head.len()] {
        return Err(BagError::NotMcap {
            path: ctx.path.to_path_buf(),
            detail: "it does not start with the MCAP magic bytes".into(),
        });
    }
    if file_len < MAGIC.len() as u64 {
        return Err(ctx.truncated(format!(
            "{file_len} bytes, shorter than the smallest MCAP file"
        )));
    }
    Ok(())
}

struct Footer {
    summary_start: u64,
    /// Offset of the footer record (= end of the summary section).
    footer_start: u64,
    summary_crc: u32,
}

pub(super) fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

pub(super) fn u32_at(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(a)
}

fn read_footer(ctx: &Ctx, file: &mut File, file_len: u64) -> Result<Footer, BagError> {
    let footer_start = file_len - FOOTER_AND_MAGIC;
    let b = ctx.read_at(file, footer_start, FOOTER_AND_MAGIC, "the footer")?;
    if &b[29..37] != MAGIC {
        return Err(ctx.truncated(
            "no MCAP footer and end magic: the recording was cut off or never finished",
        ));
    }
    if b[0] != op::FOOTER || u64_at(&b, 1) != 20 {
        return Err(ctx.corrupt("the record before the end magic is not a footer"));
    }
    let summary_start = u64_at(&b, 9);
    if summary_start == 0 {
        return Err(
            ctx.unsupported("no summary section (no indexes); re-index it with `mcap recover`")
        );
    }
    if summary_start < MAGIC.len() as u64 || summary_start > footer_start {
        return Err(ctx.corrupt(format!(
            "the footer puts the summary at byte {summary_start}, outside the file"
        )));
    }
    Ok(Footer {
        summary_start,
        footer_start,
        summary_crc: u32_at(&b, 25),
    })
}

/// Reads, CRC-checks and parses the summary section into an `mcap::Summary`.
fn read_summary(
    ctx: &Ctx,
    file: &mut File,
    file_len: u64,
    footer: &Footer,
) -> Result<mcap::Summary, BagError> {
    let summary_len = footer.footer_start - footer.summary_start;
    if summary_len > MAX_SUMMARY {
        return Err(ctx.unsupported(format!("summary section of {summary_len} bytes")));
    }
    // The CRC covers the summary records and the footer up to its CRC field.
    let crc_end = file_len - 8 - 4;
    let bytes = ctx.read_at(
        file,
        footer.summary_start,
        crc_end - footer.summary_start,
        "the summary section",
    )?;
    if footer.summary_crc != 0 {
        let calculated = crc32(&bytes);
        if calculated != footer.summary_crc {
            return Err(ctx.corrupt(format!(
                "summary section CRC mismatch (stored {:08X}, computed {calculated:08X})",
                footer.summary_crc
            )));
        }
    }
    let records = &bytes[..summary_len as usize];
    let mut summary = mcap::Summary::default();
    let mut channels = Vec::new();
    let mut pos = 0usize;
    while pos < records.len() {
        let at = footer.summary_start + pos as u64;
        if records.len() - pos < 9 {
            return Err(ctx.corrupt(format!("summary record at byte {at} is cut short")));
        }
        let opcode = records[pos];
        let len = u64_at(records, pos + 1);
        let body_start = pos + 9;
        let body_end = usize::try_from(len)
            .ok()
            .and_then(|l| body_start.checked_add(l))
            .filter(|&end| end <= records.len())
            .ok_or_else(|| {
                ctx.corrupt(format!(
                    "summary record at byte {at} (opcode {opcode:#04x}) overruns the summary"
                ))
            })?;
        let body = &records[body_start..body_end];
        pos = body_end;
        // Only the record types a summary may hold are parsed (the `mcap`
        // crate's attachment parser trusts its input); private ones are skipped.
        let allowed = [
            op::SCHEMA,
            op::CHANNEL,
            op::CHUNK_INDEX,
            op::ATTACHMENT_INDEX,
            op::METADATA_INDEX,
            op::STATISTICS,
            op::SUMMARY_OFFSET,
        ];
        if opcode >= 0x80 {
            continue;
        }
        if !allowed.contains(&opcode) {
            return Err(ctx.corrupt(format!(
                "record with opcode {opcode:#04x} at byte {at} has no place in a summary"
            )));
        }
        let record = mcap::parse_record(opcode, body).map_err(|e| {
            ctx.corrupt(format!(
                "summary record at byte {at} (opcode {opcode:#04x}): {e}"
            ))
        })?;
        match record {
            Record::Schema { header, data } => {
                let schema = mcap::Schema {
                    id: header.id,
                    name: header.name,
                    encoding: header.encoding,
                    data: std::borrow::Cow::Owned(data.into_owned()),
                };
                summary.schemas.insert(schema.id, Arc::new(schema));
            }
            Record::Channel(c) => channels.push(c),
            Record::ChunkIndex(c) => summary.chunk_indexes.push(c),
            Record::AttachmentIndex(a) => summary.attachment_indexes.push(a),
            Record::MetadataIndex(m) => summary.metadata_indexes.push(m),
            Record::Statistics(s) => summary.stats = Some(s),
            _ => {}
        }
    }
    add_channels(ctx, &mut summary, channels)?;
    Ok(summary)
}

/// Adds channel records to `summary`, resolving their schemas.
fn add_channels(
    ctx: &Ctx,
    summary: &mut mcap::Summary,
    channels: Vec<mcap::records::Channel>,
) -> Result<(), BagError> {
    for c in channels {
        let schema = match c.schema_id {
            0 => None,
            id => Some(summary.schemas.get(&id).cloned().ok_or_else(|| {
                ctx.corrupt(format!(
                    "channel `{}` refers to unknown schema {id}",
                    c.topic
                ))
            })?),
        };
        let channel = mcap::Channel {
            id: c.id,
            topic: c.topic,
            schema,
            message_encoding: c.message_encoding,
            metadata: c.metadata,
        };
        if summary.channels.insert(c.id, Arc::new(channel)).is_some() {
            return Err(ctx.corrupt(format!("channel id {} is declared twice", c.id)));
        }
    }
    Ok(())
}

/// Checks every chunk index against the data section and returns them in
/// reading order.
fn check_chunk_indexes(
    ctx: &Ctx,
    summary: &mcap::Summary,
    data_end: u64,
) -> Result<Vec<ChunkIndex>, BagError> {
    let mut chunks = summary.chunk_indexes.clone();
    for c in &chunks {
        let at = c.chunk_start_offset;
        let fits = c
            .chunk_start_offset
            .checked_add(c.chunk_length)
            .is_some_and(|end| at >= MAGIC.len() as u64 && end <= data_end);
        if !fits {
            return Err(ctx.corrupt(format!(
                "chunk index points outside the data section (bytes {at}+{})",
                c.chunk_length
            )));
        }
        if c.chunk_length > MAX_RECORD || c.uncompressed_size > MAX_RECORD {
            return Err(ctx.unsupported(format!(
                "chunk at byte {at} is larger than {MAX_RECORD} bytes"
            )));
        }
        if !matches!(c.compression.as_str(), "" | "zstd" | "lz4") {
            return Err(ctx.unsupported(format!(
                "chunk at byte {at} uses compression `{}`",
                c.compression
            )));
        }
        if c.message_start_time > c.message_end_time {
            return Err(ctx.corrupt(format!("chunk at byte {at} ends before it starts")));
        }
    }
    let message_count = summary.stats.as_ref().map_or(0, |s| s.message_count);
    if chunks.is_empty() && message_count > 0 {
        return Err(ctx.unsupported(
            "messages outside chunks (no chunk index); re-chunk it with `mcap recover`",
        ));
    }
    chunks.sort_by_key(|c| (c.message_start_time, c.chunk_start_offset));
    Ok(chunks)
}

/// Small bounds-checked reader over a record body.
struct Fields<'a> {
    b: &'a [u8],
    pos: usize,
}

impl<'a> Fields<'a> {
    fn bytes(&mut self, n: usize) -> Option<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.b.len())?;
        let s = &self.b[self.pos..end];
        self.pos = end;
        Some(s)
    }
    fn u32(&mut self) -> Option<u32> {
        self.bytes(4).map(|s| u32_at(s, 0))
    }
    fn u64(&mut self) -> Option<u64> {
        self.bytes(8).map(|s| u64_at(s, 0))
    }
    fn string(&mut self) -> Option<&'a [u8]> {
        let n = self.u32()? as usize;
        self.bytes(n)
    }
}

/// The fields of an attachment record body that the reader checks.
pub(super) struct AttachmentFields<'a> {
    pub name: &'a [u8],
    data: &'a [u8],
    /// End of the CRC's coverage (everything before the CRC field).
    crc_end: usize,
    crc: u32,
    /// Whether the fields fill the body exactly.
    exact: bool,
}

/// Splits an attachment body: log_time u64, create_time u64, name,
/// media_type, data_len u64, data, crc u32 (of everything before it).
pub(super) fn parse_attachment(body: &[u8]) -> Option<AttachmentFields<'_>> {
    let mut fields = Fields { b: body, pos: 0 };
    fields.u64()?;
    fields.u64()?;
    let name = fields.string()?;
    fields.string()?;
    let data_len = usize::try_from(fields.u64()?).ok()?;
    let data = fields.bytes(data_len)?;
    let crc_end = fields.pos;
    let crc = fields.u32()?;
    Some(AttachmentFields {
        name,
        data,
        crc_end,
        crc,
        exact: fields.pos == body.len(),
    })
}

/// Finds, reads, CRC-checks and parses the `rig.toml` attachment.
fn read_rig(
    ctx: &Ctx,
    file: &mut File,
    summary: &mcap::Summary,
    data_end: u64,
) -> Result<RigConfig, BagError> {
    let found: Vec<_> = summary
        .attachment_indexes
        .iter()
        .filter(|a| a.name == RIG_ATTACHMENT)
        .collect();
    let index = match found.as_slice() {
        [one] => *one,
        [] => {
            let names: Vec<&str> = summary
                .attachment_indexes
                .iter()
                .map(|a| a.name.as_str())
                .collect();
            return Err(ctx.missing_rig(format!(
                "the bag has no such attachment (attachments: {names:?}), so it does not describe its rig"
            )));
        }
        many => {
            return Err(ctx.missing_rig(format!("{} attachments have that name", many.len())));
        }
    };
    let at = index.offset;
    let fits = at
        .checked_add(index.length)
        .is_some_and(|end| at >= MAGIC.len() as u64 && end <= data_end);
    if !fits || index.length < 9 {
        return Err(ctx.corrupt(format!(
            "the rig.toml attachment index points outside the data section (bytes {at}+{})",
            index.length
        )));
    }
    if index.length > MAX_RIG_ATTACHMENT {
        return Err(ctx.missing_rig(format!(
            "{} bytes, larger than a rig file can be",
            index.length
        )));
    }
    let rec = ctx.read_at(file, at, index.length, "the rig.toml attachment")?;
    if rec[0] != op::ATTACHMENT || u64_at(&rec, 1) != index.length - 9 {
        return Err(ctx.corrupt(format!(
            "rig.toml attachment at byte {at}: not an attachment record of the indexed length"
        )));
    }
    rig_from_body(ctx, at, &rec[9..])
}

/// Checks and parses the body of the `rig.toml` attachment record at byte `at`.
fn rig_from_body(ctx: &Ctx, at: u64, body: &[u8]) -> Result<RigConfig, BagError> {
    let bad = |what: &str| ctx.corrupt(format!("rig.toml attachment at byte {at}: {what}"));
    let AttachmentFields {
        name,
        data,
        crc_end,
        crc,
        exact,
    } = parse_attachment(body).ok_or_else(|| bad("record is cut short"))?;
    if !exact {
        return Err(bad("record is longer than its fields"));
    }
    if name != RIG_ATTACHMENT.as_bytes() {
        return Err(bad("the indexed record has another name"));
    }
    if crc != 0 {
        let calculated = crc32(&body[..crc_end]);
        if calculated != crc {
            return Err(bad(&format!(
                "CRC mismatch (stored {crc:08X}, computed {calculated:08X})"
            )));
        }
    }
    let rig_path = rig_attachment_path(ctx.path);
    let text = std::str::from_utf8(data).map_err(|e| BagError::InvalidRig {
        path: ctx.path.to_path_buf(),
        source: ConfigError {
            file: rig_path.clone(),
            key: String::new(),
            message: format!("not UTF-8 text: {e}"),
        },
    })?;
    RigConfig::from_toml_str(text, &rig_path).map_err(|source| BagError::InvalidRig {
        path: ctx.path.to_path_buf(),
        source,
    })
}

/// Parses `/cam{i}/image` into `i`.
fn camera_of_topic(topic: &str) -> Option<usize> {
    let i = topic.strip_prefix("/cam")?.strip_suffix("/image")?;
    if i.is_empty() || !i.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    i.parse().ok()
}

pub(super) fn check_schema_of(
    ctx: &Ctx,
    channel: &mcap::Channel,
    schema_name: &str,
) -> Result<(), BagError> {
    let topic = &channel.topic;
    if channel.message_encoding != PROTOBUF {
        return Err(ctx.bad_channel(
            topic,
            format!(
                "message encoding `{}`, expected `{PROTOBUF}`",
                channel.message_encoding
            ),
        ));
    }
    let schema = channel
        .schema
        .as_ref()
        .ok_or_else(|| ctx.bad_channel(topic, format!("no schema, expected `{schema_name}`")))?;
    if schema.name != schema_name || schema.encoding != PROTOBUF {
        return Err(ctx.bad_channel(
            topic,
            format!(
                "schema `{}` ({}), expected `{schema_name}` ({PROTOBUF})",
                schema.name, schema.encoding
            ),
        ));
    }
    proto::check_schema(schema_name, &schema.data).map_err(|e| ctx.bad_channel(topic, e))
}

/// Maps the channels to cameras and ground truth, checking each one.
fn check_channels(
    ctx: &Ctx,
    summary: &mcap::Summary,
    cameras: &[CameraSpec],
) -> Result<(HashMap<u16, Role>, Option<u16>), BagError> {
    let mut by_topic: HashMap<&str, &mcap::Channel> = HashMap::new();
    for channel in summary.channels.values() {
        if by_topic.insert(&channel.topic, channel).is_some() {
            return Err(ctx.bad_channel(&channel.topic, "declared on more than one channel"));
        }
    }
    let mut roles = HashMap::new();
    for (i, cam) in cameras.iter().enumerate() {
        let channel = by_topic
            .get(cam.topic.as_str())
            .ok_or_else(|| BagError::MissingChannel {
                path: ctx.path.to_path_buf(),
                topic: cam.topic.clone(),
                detail: format!(
                    "rig.toml describes {} cameras; camera {i} is `{}`",
                    cameras.len(),
                    cam.name
                ),
            })?;
        check_schema_of(ctx, channel, proto::RAW_IMAGE_SCHEMA)?;
        roles.insert(channel.id, Role::Camera(i));
    }
    for topic in by_topic.keys() {
        if let Some(i) = camera_of_topic(topic) {
            if i >= cameras.len() {
                return Err(ctx.bad_channel(
                    topic,
                    format!(
                        "images of camera {i}, but rig.toml describes only {} cameras",
                        cameras.len()
                    ),
                ));
            }
        }
    }
    let ground_truth = match by_topic.get(GROUND_TRUTH_TOPIC) {
        Some(channel) => {
            check_schema_of(ctx, channel, proto::POSE_IN_FRAME_SCHEMA)?;
            roles.insert(channel.id, Role::GroundTruth);
            Some(channel.id)
        }
        None => None,
    };
    if let Some(channel) = by_topic.get(IMU_TOPIC) {
        check_imu_channel(ctx, channel)?;
        roles.insert(channel.id, Role::Imu);
    }
    Ok((roles, ground_truth))
}

/// The `/imu` channel must be `sensor_msgs/msg/Imu` (`ros2msg`) in `cdr`.
fn check_imu_channel(ctx: &Ctx, channel: &mcap::Channel) -> Result<(), BagError> {
    let topic = &channel.topic;
    if channel.message_encoding != CDR {
        return Err(ctx.bad_channel(
            topic,
            format!(
                "message encoding `{}`, expected `{CDR}`",
                channel.message_encoding
            ),
        ));
    }
    match channel.schema.as_ref() {
        Some(s) if s.name == IMU_SCHEMA && s.encoding == ROS2MSG => Ok(()),
        Some(s) => Err(ctx.bad_channel(
            topic,
            format!(
                "schema `{}` ({}), expected `{IMU_SCHEMA}` ({ROS2MSG})",
                s.name, s.encoding
            ),
        )),
        None => Err(ctx.bad_channel(topic, format!("no schema, expected `{IMU_SCHEMA}`"))),
    }
}

#[cfg(test)]
#[path = "reader_tests.rs"]
mod tests;
