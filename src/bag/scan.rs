//! Linear salvage scan: the records of a bag whose footer or summary is
//! missing or damaged (a recorder killed mid-flight, a battery pulled), read
//! one after the other from the start magic.
//!
//! The scan reads only record headers and the small records (header,
//! schemas, channels, the `rig.toml` attachment, chunk headers); chunk bodies
//! are skipped with a seek and read later, one at a time, by the frame-set
//! iterator. It stops at the first record that does not fit in the file
//! (the cut), that has an opcode MCAP does not define, that cannot be parsed,
//! or at the end of the data section (`DataEnd`, footer, summary records).
//! What it found before that point is returned with the byte offset where it
//! stopped and why, so the caller can say where the bag ends.
//!
//! Every length taken from the file is checked against what is left of the
//! file before a byte is read or allocated; the records read into memory are
//! bounded by [`MAX_SMALL_RECORD`] (the rig attachment by its own bound).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, Read, Seek};

use mcap::records::{op, ChunkIndex, Record};

use super::reader::{parse_attachment, u32_at, u64_at, Ctx, MAX_RECORD, MAX_RIG_ATTACHMENT};
use super::{BagError, MAGIC_LEN, RIG_ATTACHMENT};

/// Largest header, schema or channel record read by the scan.
const MAX_SMALL_RECORD: u64 = 1 << 20;
/// Longest compression name in a chunk header ("zstd", "lz4", "").
const MAX_COMPRESSION_NAME: usize = 16;

/// A chunk found by the scan (or listed by the summary's chunk index).
#[derive(Clone, Debug)]
pub(super) struct ChunkEntry {
    pub index: ChunkIndex,
    /// Bytes `(offset, length)` of the chunk's message index records, which
    /// tell how many frame sets a damaged chunk held.
    pub message_indexes: Option<(u64, u64)>,
}

/// An attachment named `rig.toml`: its offset and record body.
pub(super) struct RigRecord {
    pub offset: u64,
    pub body: Vec<u8>,
}

/// What the scan found.
pub(super) struct Scan {
    pub schemas: Vec<mcap::Schema<'static>>,
    pub channels: Vec<mcap::records::Channel>,
    pub rigs: Vec<RigRecord>,
    pub chunks: Vec<ChunkEntry>,
    /// First byte after the last complete record read.
    pub end: u64,
    /// Why the scan stopped at `end`.
    pub stop: String,
    /// Whether it stopped at the end of the data section (not at damage).
    pub clean: bool,
}

/// A byte-counting reader over the file.
struct Cursor<'f> {
    r: BufReader<&'f mut File>,
    pos: u64,
    len: u64,
}

impl Cursor<'_> {
    fn left(&self) -> u64 {
        self.len - self.pos
    }
    fn read(&mut self, ctx: &Ctx, n: u64) -> Result<Vec<u8>, BagError> {
        let mut buf = vec![0u8; n as usize]; // n <= left() <= file size, checked by callers
        self.r
            .read_exact(&mut buf)
            .map_err(|e| ctx.io("cannot read a record", e))?;
        self.pos += n;
        Ok(buf)
    }
    fn skip(&mut self, ctx: &Ctx, n: u64) -> Result<(), BagError> {
        let n_i64 = i64::try_from(n).map_err(|_| ctx.corrupt("record length overflows"))?;
        self.r
            .seek_relative(n_i64)
            .map_err(|e| ctx.io("cannot seek past a record", e))?;
        self.pos += n;
        Ok(())
    }
}

/// Scans `file` (of `file_len` bytes, whose start magic was checked) record
/// by record; see the module doc. Errors only on I/O failure.
pub(super) fn scan(ctx: &Ctx, file: &mut File, file_len: u64) -> Result<Scan, BagError> {
    file.seek(std::io::SeekFrom::Start(MAGIC_LEN))
        .map_err(|e| ctx.io("cannot seek past the start magic", e))?;
    let mut c = Cursor {
        r: BufReader::with_capacity(64 << 10, file),
        pos: MAGIC_LEN,
        len: file_len,
    };
    let mut out = Scan {
        schemas: Vec::new(),
        channels: Vec::new(),
        rigs: Vec::new(),
        chunks: Vec::new(),
        end: MAGIC_LEN,
        stop: String::new(),
        clean: false,
    };
    // End of the last chunk or of the message index records following it.
    let mut after_chunk: Option<u64> = None;
    let stop = |out: &mut Scan, at: u64, why: String, clean: bool| {
        out.end = at;
        out.stop = why;
        out.clean = clean;
    };
    loop {
        let at = c.pos;
        if c.left() == 0 {
            stop(
                &mut out,
                at,
                "the file ends after a complete record".into(),
                false,
            );
            break;
        }
        if c.left() < 9 {
            stop(
                &mut out,
                at,
                format!("the file ends inside the record header at byte {at}"),
                false,
            );
            break;
        }
        let head = c.read(ctx, 9)?;
        let opcode = head[0];
        let len = u64_at(&head, 1);
        if len > c.left() {
            stop(
                &mut out,
                at,
                format!(
                    "the record at byte {at} (opcode {opcode:#04x}) needs {len} bytes, the file has {} left: it was cut off",
                    c.left()
                ),
                false,
            );
            break;
        }
        let invalid =
            |why: &str| format!("invalid record at byte {at} (opcode {opcode:#04x}): {why}");
        if at == MAGIC_LEN && opcode != op::HEADER {
            stop(
                &mut out,
                at,
                invalid("the first record is not a header"),
                false,
            );
            break;
        }
        match opcode {
            op::HEADER => {
                if at != MAGIC_LEN {
                    stop(&mut out, at, invalid("a second header"), false);
                    break;
                }
                c.skip(ctx, len)?;
            }
            op::DATA_END | op::FOOTER => {
                stop(&mut out, at, "the end of the data section".into(), true);
                break;
            }
            op::CHUNK_INDEX
            | op::ATTACHMENT_INDEX
            | op::STATISTICS
            | op::METADATA_INDEX
            | op::SUMMARY_OFFSET => {
                stop(
                    &mut out,
                    at,
                    "the summary section (no data-end record before it)".into(),
                    true,
                );
                break;
            }
            op::SCHEMA | op::CHANNEL => {
                if len > MAX_SMALL_RECORD {
                    stop(
                        &mut out,
                        at,
                        invalid("larger than a schema or channel can be"),
                        false,
                    );
                    break;
                }
                let body = c.read(ctx, len)?;
                match mcap::parse_record(opcode, &body) {
                    Ok(Record::Schema { header, data }) => out.schemas.push(mcap::Schema {
                        id: header.id,
                        name: header.name,
                        encoding: header.encoding,
                        data: std::borrow::Cow::Owned(data.into_owned()),
                    }),
                    Ok(Record::Channel(ch)) => out.channels.push(ch),
                    Ok(_) => {}
                    Err(e) => {
                        stop(&mut out, at, invalid(&e.to_string()), false);
                        break;
                    }
                }
            }
            op::ATTACHMENT => {
                if len <= MAX_RIG_ATTACHMENT {
                    let body = c.read(ctx, len)?;
                    let is_rig = match parse_attachment(&body) {
                        Some(a) => a.name == RIG_ATTACHMENT.as_bytes(),
                        None => {
                            stop(&mut out, at, invalid("attachment fields overrun it"), false);
                            break;
                        }
                    };
                    if is_rig {
                        out.rigs.push(RigRecord { offset: at, body });
                    }
                } else {
                    c.skip(ctx, len)?;
                }
            }
            op::CHUNK => {
                if len > MAX_RECORD {
                    stop(&mut out, at, invalid("larger than a chunk can be"), false);
                    break;
                }
                // start, end, uncompressed size, crc, compression name length.
                let fixed = 8 + 8 + 8 + 4 + 4;
                if len < fixed + 8 {
                    stop(&mut out, at, invalid("shorter than a chunk header"), false);
                    break;
                }
                let h = c.read(ctx, fixed)?;
                let name_len = u32_at(&h, 28) as usize;
                if name_len > MAX_COMPRESSION_NAME || fixed + name_len as u64 + 8 > len {
                    stop(&mut out, at, invalid("bad compression name"), false);
                    break;
                }
                let rest = c.read(ctx, name_len as u64 + 8)?;
                let compression = String::from_utf8_lossy(&rest[..name_len]).into_owned();
                let compressed_size = u64_at(&rest, name_len);
                let header_len = fixed + name_len as u64 + 8;
                if compressed_size > len - header_len {
                    stop(&mut out, at, invalid("its records overrun it"), false);
                    break;
                }
                c.skip(ctx, len - header_len)?;
                out.chunks.push(ChunkEntry {
                    index: ChunkIndex {
                        message_start_time: u64_at(&h, 0),
                        message_end_time: u64_at(&h, 8),
                        chunk_start_offset: at,
                        chunk_length: 9 + len,
                        message_index_offsets: BTreeMap::new(),
                        message_index_length: 0,
                        compression,
                        compressed_size,
                        uncompressed_size: u64_at(&h, 16),
                    },
                    message_indexes: None,
                });
                after_chunk = Some(c.pos);
                continue;
            }
            op::MESSAGE_INDEX => {
                c.skip(ctx, len)?;
                // Message indexes directly follow their chunk.
                if let (Some(end), Some(chunk)) = (after_chunk, out.chunks.last_mut()) {
                    if end == at {
                        let start = chunk.message_indexes.map_or(at, |(s, _)| s);
                        chunk.message_indexes = Some((start, c.pos - start));
                        after_chunk = Some(c.pos);
                        continue;
                    }
                }
            }
            op::MESSAGE | op::METADATA => c.skip(ctx, len)?,
            o if o >= 0x80 => c.skip(ctx, len)?, // private records
            _ => {
                stop(&mut out, at, invalid("not an MCAP record type"), false);
                break;
            }
        }
        after_chunk = None;
    }
    Ok(out)
}

/// Log times of the messages of channels `wanted` listed in the message index
/// records at `span` (bounds-checked against the file), or `None` if the
/// records do not parse.
pub(super) fn indexed_log_times(
    ctx: &Ctx,
    file: &mut File,
    file_len: u64,
    span: (u64, u64),
    wanted: impl Fn(u16) -> bool,
) -> Option<Vec<u64>> {
    let (at, len) = span;
    let end = at.checked_add(len)?;
    if at < MAGIC_LEN || end > file_len || len > MAX_RECORD {
        return None;
    }
    let b = ctx.read_at(file, at, len, "message index records").ok()?;
    let mut times = Vec::new();
    let mut pos = 0usize;
    while pos < b.len() {
        if b.len() - pos < 9 + 2 + 4 || b[pos] != op::MESSAGE_INDEX {
            return None;
        }
        let rec_len = usize::try_from(u64_at(&b, pos + 1)).ok()?;
        let body_end = (pos + 9).checked_add(rec_len).filter(|&e| e <= b.len())?;
        let channel = u16::from_le_bytes([b[pos + 9], b[pos + 10]]);
        let array_len = u32_at(&b, pos + 11) as usize;
        let array_start = pos + 15;
        if array_start.checked_add(array_len)? > body_end || !array_len.is_multiple_of(16) {
            return None;
        }
        if wanted(channel) {
            for k in 0..array_len / 16 {
                times.push(u64_at(&b, array_start + 16 * k));
            }
        }
        pos = body_end;
    }
    times.sort_unstable();
    times.dedup();
    Some(times)
}
