//! [`FrameSets`]: a bag's frame sets streamed chunk by chunk in log-time
//! order (see the `reader` module doc for the merge rule and salvage mode).
//!
//! IMU messages (`/imu`) are not part of a frame set's log time: they are
//! buffered in log-time order, and a frame set that completes takes the
//! buffered samples stamped up to its own timestamp, so each set holds those
//! of `(previous delivered set, this set]` (a set dropped in salvage leaves
//! its samples to the next one).

use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::PathBuf;
use std::sync::Arc;

use mcap::records::{op, ChunkIndex, Record};
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use nalgebra::Isometry3;

use super::decode::{decode, Decoded};
use super::reader::{check_schema_of, CameraSpec, Ctx, FrameSetRecord, Recovery, Role, MAX_RECORD};
use super::scan::{indexed_log_times, ChunkEntry};
use super::{proto, BagError, GROUND_TRUTH_TOPIC, IMU_TOPIC};
use crate::stream::ImuSample;
use crate::track::image::GrayImage;

struct Queued {
    role: Role,
    decoded: Result<Decoded, String>,
}

struct Pending {
    timestamp_ns: u64,
    images: Vec<Option<GrayImage>>,
    ground_truth: Option<Isometry3<f64>>,
}

/// Iterator over a bag's frame sets, from [`BagReader::frame_sets`].
pub struct FrameSets {
    path: PathBuf,
    file: File,
    file_len: u64,
    recovery: Recovery,
    chunks: Vec<ChunkEntry>,
    next_chunk: usize,
    /// Decoded messages not yet released, by (log time, chunk, position).
    queue: BTreeMap<(u64, usize, usize), Queued>,
    cameras: Vec<CameraSpec>,
    roles: HashMap<u16, Role>,
    /// Schemas declared inside chunks (channels added while streaming).
    schemas: HashMap<u16, Arc<mcap::Schema<'static>>>,
    /// Messages released per camera, then ground truth, then IMU (message
    /// indexes in errors).
    message_counts: Vec<u64>,
    /// IMU samples released and not yet given to a frame set, oldest first.
    imu: Vec<ImuSample>,
    pending: Option<Pending>,
    done: bool,
    /// Salvage: what was skipped, yielded before the next frame set.
    warnings: VecDeque<BagError>,
    /// Salvage: log times of the frame sets counted as lost.
    lost_times: BTreeSet<u64>,
    /// The messages of the chunk being read, queued once the chunk checks out.
    chunk_messages: Vec<(u64, Queued)>,
}

/// Reads the chunk record that `index` points to with `mcap`'s sans-io
/// reader (decompression, CRC check) and hands every record in it to
/// `on_record`. The chunk's messages are only trustworthy once this returns
/// `Ok` (the CRC is checked at the end).
pub(super) fn read_chunk_records(
    file: &mut File,
    ctx: &Ctx,
    index: &ChunkIndex,
    mut on_record: impl FnMut(u8, &[u8]) -> Result<(), BagError>,
) -> Result<(), BagError> {
    let at = index.chunk_start_offset;
    if index.uncompressed_size > MAX_RECORD || index.chunk_length > MAX_RECORD {
        return Err(ctx.corrupt(format!(
            "chunk at byte {at} claims {} bytes ({} uncompressed), more than {MAX_RECORD}",
            index.chunk_length, index.uncompressed_size
        )));
    }
    let mut remaining = index.chunk_length;
    file.seek(SeekFrom::Start(at))
        .map_err(|e| ctx.io("cannot seek to a chunk", e))?;
    let options = LinearReaderOptions::default()
        .with_skip_start_magic(true)
        .with_skip_end_magic(true)
        .with_validate_chunk_crcs(true)
        .with_record_length_limit(MAX_RECORD as usize);
    let mut reader = LinearReader::new_with_options(options);
    while let Some(event) = reader.next_event() {
        let event = event.map_err(|e| ctx.corrupt(format!("chunk at byte {at}: {e}")))?;
        match event {
            LinearReadEvent::ReadRequest(need) => {
                let want = need.min(usize::try_from(remaining).unwrap_or(usize::MAX));
                let buf = reader.insert(want);
                let n = file
                    .read(buf)
                    .map_err(|e| ctx.io("cannot read a chunk", e))?;
                if n == 0 && want > 0 {
                    return Err(
                        ctx.truncated(format!("the file ends inside the chunk at byte {at}"))
                    );
                }
                remaining -= n as u64;
                reader.notify_read(n);
            }
            LinearReadEvent::Record { opcode, data } => on_record(opcode, data)?,
        }
    }
    Ok(())
}

impl FrameSets {
    pub(super) fn new(
        path: PathBuf,
        file: File,
        file_len: u64,
        recovery: Recovery,
        chunks: Vec<ChunkEntry>,
        cameras: Vec<CameraSpec>,
        roles: HashMap<u16, Role>,
    ) -> Self {
        let message_counts = vec![0; cameras.len() + 2];
        Self {
            path,
            file,
            file_len,
            recovery,
            chunks,
            next_chunk: 0,
            queue: BTreeMap::new(),
            cameras,
            roles,
            schemas: HashMap::new(),
            message_counts,
            imu: Vec::new(),
            pending: None,
            done: false,
            warnings: VecDeque::new(),
            lost_times: BTreeSet::new(),
            chunk_messages: Vec::new(),
        }
    }

    fn ctx(&self) -> Ctx<'_> {
        Ctx { path: &self.path }
    }

    /// Frame sets lost so far (each counted once, by log time): those listed
    /// by the message indexes of skipped chunks, and those dropped for a
    /// missing image. A skipped chunk whose message indexes are damaged too
    /// adds nothing (its count is unknown).
    pub fn skipped_frame_sets(&self) -> u64 {
        self.lost_times.len() as u64
    }

    /// Counts the frame set at `t` as lost (once).
    fn lose(&mut self, t: u64) {
        self.lost_times.insert(t);
    }

    /// Reads chunk `k` and queues its decoded messages. In salvage mode a
    /// damaged chunk is skipped whole and reported in `warnings`.
    fn load_chunk(&mut self, k: usize) -> Result<(), BagError> {
        let Some(entry) = self.chunks.get(k) else {
            return Ok(());
        };
        let at = entry.index.chunk_start_offset;
        let ctx = Ctx { path: &self.path };
        let roles = &mut self.roles;
        let cameras = &self.cameras;
        let schemas = &mut self.schemas;
        let messages = &mut self.chunk_messages;
        messages.clear();
        let mut new_channels = Vec::new();
        let read = read_chunk_records(&mut self.file, &ctx, &entry.index, |opcode, data| {
            match opcode {
                op::MESSAGE => {}
                op::SCHEMA | op::CHANNEL => {
                    match mcap::parse_record(opcode, data) {
                        Ok(Record::Schema { header, data }) => {
                            let schema = mcap::Schema {
                                id: header.id,
                                name: header.name,
                                encoding: header.encoding,
                                data: std::borrow::Cow::Owned(data.into_owned()),
                            };
                            schemas.entry(schema.id).or_insert(Arc::new(schema));
                        }
                        Ok(Record::Channel(c)) => new_channels.push(c),
                        _ => {}
                    }
                    return Ok(());
                }
                _ => return Ok(()),
            }
            let record = mcap::parse_record(opcode, data).map_err(|e| {
                ctx.corrupt(format!("message record in the chunk at byte {at}: {e}"))
            })?;
            let Record::Message { header, data } = record else {
                return Ok(());
            };
            let Some(&role) = roles.get(&header.channel_id) else {
                return Ok(()); // a channel spherevo does not use
            };
            let decoded = decode(cameras, role, header.log_time, &data);
            messages.push((header.log_time, Queued { role, decoded }));
            Ok(())
        });
        match read {
            Ok(()) => {
                // Channels declared in the chunk (the ground truth's, declared
                // with its first pose): only one spherevo uses and the
                // summary did not list.
                for c in new_channels {
                    if roles.contains_key(&c.id) || c.topic != GROUND_TRUTH_TOPIC {
                        continue;
                    }
                    let channel = mcap::Channel {
                        id: c.id,
                        topic: c.topic,
                        schema: schemas.get(&c.schema_id).cloned(),
                        message_encoding: c.message_encoding,
                        metadata: c.metadata,
                    };
                    if check_schema_of(&ctx, &channel, proto::POSE_IN_FRAME_SCHEMA).is_ok() {
                        roles.insert(c.id, Role::GroundTruth);
                    }
                }
                for (position, (t, q)) in messages.drain(..).enumerate() {
                    self.queue.insert((t, k, position), q);
                }
                Ok(())
            }
            Err(e) if self.recovery == Recovery::Salvage && !matches!(e, BagError::Io { .. }) => {
                messages.clear();
                let span = entry.message_indexes;
                let lost = span.and_then(|span| {
                    let is_camera = |id: u16| matches!(roles.get(&id), Some(Role::Camera(_)));
                    indexed_log_times(&ctx, &mut self.file, self.file_len, span, is_camera)
                });
                let what = match &lost {
                    Some(t) => format!("the chunk at byte {at} ({} frame sets)", t.len()),
                    None => format!("the chunk at byte {at} (frame sets: unknown)"),
                };
                let detail = match &e {
                    BagError::Corrupt { detail, .. } | BagError::Truncated { detail, .. } => {
                        detail.clone()
                    }
                    other => other.to_string(),
                };
                self.warnings.push_back(BagError::Skipped {
                    path: self.path.clone(),
                    what,
                    detail,
                });
                for t in lost.into_iter().flatten() {
                    self.lose(t);
                }
                Ok(())
            }
            Err(e) => Err(e),
        }
    }

    /// The next message in log-time order, loading chunks as needed.
    fn next_message(&mut self) -> Result<Option<(u64, Queued)>, BagError> {
        loop {
            let release = match (
                self.queue.first_key_value(),
                self.chunks.get(self.next_chunk),
            ) {
                (Some((&(t, _, _), _)), Some(next)) => t < next.index.message_start_time,
                (Some(_), None) => true,
                (None, Some(_)) => false,
                (None, None) => return Ok(None),
            };
            if release {
                return Ok(self.queue.pop_first().map(|((t, _, _), q)| (t, q)));
            }
            let k = self.next_chunk;
            self.next_chunk += 1;
            self.load_chunk(k)?;
        }
    }

    fn finish_set(&mut self, set: Pending) -> Result<FrameSetRecord, BagError> {
        let missing: Vec<String> = set
            .images
            .iter()
            .zip(self.cameras.iter())
            .filter(|(img, _)| img.is_none())
            .map(|(_, cam)| cam.name.clone())
            .collect();
        if !missing.is_empty() {
            return Err(BagError::IncompleteFrameSet {
                path: self.path.clone(),
                timestamp_ns: set.timestamp_ns,
                missing,
            });
        }
        let upto = self
            .imu
            .partition_point(|s| s.timestamp_ns <= set.timestamp_ns);
        Ok(FrameSetRecord {
            timestamp_ns: set.timestamp_ns,
            images: set.images.into_iter().flatten().collect(),
            ground_truth: set.ground_truth,
            imu: self.imu.drain(..upto).collect(),
        })
    }

    /// Advances by one message; returns a finished set when one is complete.
    fn step(&mut self) -> Result<Option<Result<FrameSetRecord, BagError>>, BagError> {
        let Some((log_time, queued)) = self.next_message()? else {
            self.done = true;
            let finished = self.pending.take().map(|set| self.finish_set(set));
            if let Some(Err(BagError::IncompleteFrameSet { timestamp_ns, .. })) = &finished {
                let t = *timestamp_ns;
                self.lose(t);
            }
            return Ok(finished);
        };
        let (slot, topic) = match queued.role {
            Role::Camera(i) => (i, self.cameras[i].topic.clone()),
            Role::GroundTruth => (self.cameras.len(), GROUND_TRUTH_TOPIC.to_string()),
            Role::Imu => (self.cameras.len() + 1, IMU_TOPIC.to_string()),
        };
        let index = self.message_counts[slot];
        self.message_counts[slot] += 1;
        let bad = |detail: String| BagError::BadMessage {
            path: self.path.clone(),
            topic: topic.clone(),
            index,
            log_time_ns: log_time,
            detail,
        };
        let salvage = self.recovery == Recovery::Salvage;
        // Salvage: a bad message is skipped (its frame set then lacks it).
        let skip = |e: BagError| BagError::Skipped {
            path: self.path.clone(),
            what: format!("{topic} message #{index} (log time {log_time} ns)"),
            detail: match e {
                BagError::BadMessage { detail, .. } | BagError::Corrupt { detail, .. } => detail,
                other => other.to_string(),
            },
        };
        let decoded = match queued.decoded.map_err(&bad) {
            Ok(d) => d,
            Err(e) if salvage => {
                self.warnings.push_back(skip(e));
                return Ok(None);
            }
            Err(e) => return Err(e),
        };
        if let Decoded::Imu(sample) = decoded {
            // Released in log-time order, so the buffer stays sorted.
            self.imu.push(sample);
            return Ok(None);
        }
        let mut finished = None;
        match &self.pending {
            Some(p) if p.timestamp_ns == log_time => {}
            Some(p) if log_time < p.timestamp_ns => {
                let e = self.ctx().corrupt(format!(
                    "{topic} message #{index} at {log_time} ns comes after {} ns: chunk index times are wrong",
                    p.timestamp_ns
                ));
                if salvage {
                    self.warnings.push_back(skip(e));
                    return Ok(None);
                }
                return Err(e);
            }
            _ => {
                let fresh = Pending {
                    timestamp_ns: log_time,
                    images: vec![None; self.cameras.len()],
                    ground_truth: None,
                };
                finished = self.pending.replace(fresh);
            }
        }
        let duplicate = || bad("a second message at this log time".into());
        let mut problem = None;
        if let Some(p) = self.pending.as_mut() {
            match (queued.role, decoded) {
                (Role::Camera(i), Decoded::Image(img)) => {
                    if p.images[i].is_some() {
                        problem = Some(duplicate());
                    } else {
                        p.images[i] = Some(img);
                    }
                }
                (Role::GroundTruth, Decoded::Pose(pose)) => {
                    if p.ground_truth.is_some() {
                        problem = Some(duplicate());
                    } else {
                        p.ground_truth = Some(pose);
                    }
                }
                _ => problem = Some(bad("decoded as the wrong message type".into())),
            }
        }
        if let Some(e) = problem {
            if !salvage {
                return Err(e);
            }
            self.warnings.push_back(skip(e));
        }
        let finished = finished.map(|set| self.finish_set(set));
        if let Some(Err(BagError::IncompleteFrameSet { timestamp_ns, .. })) = &finished {
            let t = *timestamp_ns;
            self.lose(t);
        }
        Ok(finished)
    }
}

impl Iterator for FrameSets {
    type Item = Result<FrameSetRecord, BagError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(w) = self.warnings.pop_front() {
                return Some(Err(w));
            }
            if self.done {
                return None;
            }
            match self.step() {
                Ok(Some(item)) => return Some(item),
                Ok(None) => {}
                Err(e) => {
                    self.done = true;
                    self.pending = None;
                    self.queue.clear();
                    return Some(Err(e));
                }
            }
        }
    }
}
