//! [`BagError`]: what went wrong with which bag file, and where in it.

use std::path::PathBuf;

use crate::rig_file::ConfigError;

/// An error reading or writing a bag. Every variant names the bag file; those
/// about one message also name its topic, its index on that topic (0-based, in
/// log-time order) and its log time.
#[derive(Debug, thiserror::Error)]
pub enum BagError {
    /// The file could not be opened, created, read or written.
    #[error("{}: {what}: {source}", path.display())]
    Io {
        path: PathBuf,
        what: String,
        #[source]
        source: std::io::Error,
    },
    /// The file does not start with the MCAP magic: not a bag at all.
    #[error("{}: not an MCAP file: {detail}", path.display())]
    NotMcap { path: PathBuf, detail: String },
    /// The file ends early: a recording that was cut off or never finished.
    #[error("{}: truncated: {detail}", path.display())]
    Truncated { path: PathBuf, detail: String },
    /// The file's structure is damaged (bad CRC, offsets out of range,
    /// undecodable chunk, ...).
    #[error("{}: corrupt: {detail}", path.display())]
    Corrupt { path: PathBuf, detail: String },
    /// A valid MCAP file that this reader cannot use (no summary or index,
    /// unknown compression).
    #[error("{}: unsupported: {detail}", path.display())]
    Unsupported { path: PathBuf, detail: String },
    /// A channel the rig needs (`/cam{i}/image`) is absent.
    #[error("{}: missing channel `{topic}` ({detail})", path.display())]
    MissingChannel {
        path: PathBuf,
        topic: String,
        detail: String,
    },
    /// A channel exists but with the wrong schema, encoding, or duplicated.
    #[error("{}: channel `{topic}`: {detail}", path.display())]
    BadChannel {
        path: PathBuf,
        topic: String,
        detail: String,
    },
    /// The bag carries no `rig.toml` attachment (or more than one).
    #[error("{}: attachment `rig.toml`: {detail}", path.display())]
    MissingRig { path: PathBuf, detail: String },
    /// The `rig.toml` attachment is not a valid rig file.
    #[error("{}: attachment `rig.toml` is not a valid rig: {source}", path.display())]
    InvalidRig {
        path: PathBuf,
        #[source]
        source: ConfigError,
    },
    /// One message is malformed (undecodable, wrong encoding, wrong size, ...).
    #[error(
        "{}: {topic} message #{index} (log time {log_time_ns} ns): {detail}",
        path.display()
    )]
    BadMessage {
        path: PathBuf,
        topic: String,
        index: u64,
        log_time_ns: u64,
        detail: String,
    },
    /// A frame set lacks the image of one or more cameras. Not fatal: the
    /// frame-set iterator reports it and goes on with the next set.
    #[error(
        "{}: frame set at {timestamp_ns} ns has no image from camera(s) {}",
        path.display(),
        missing.join(", ")
    )]
    IncompleteFrameSet {
        path: PathBuf,
        timestamp_ns: u64,
        /// Names of the missing cameras, as in `rig.toml`.
        missing: Vec<String>,
    },
    /// Salvage mode ([`Recovery::Salvage`](super::Recovery)): a damaged
    /// chunk or message was skipped; reading goes on.
    #[error("{}: skipped {what}: {detail}", path.display())]
    Skipped {
        path: PathBuf,
        /// What was skipped: "the chunk at byte N (K frame sets)", a message.
        what: String,
        detail: String,
    },
    /// The writer was given something it cannot record (wrong image count or
    /// size, non-increasing timestamps, non-finite pose).
    #[error("{}: cannot write: {detail}", path.display())]
    InvalidInput { path: PathBuf, detail: String },
    /// The `mcap` writer failed.
    #[error("{}: {what}: {source}", path.display())]
    Mcap {
        path: PathBuf,
        what: String,
        #[source]
        source: mcap::McapError,
    },
}

impl BagError {
    /// Whether reading can go on after this error (a frame set missing a
    /// camera, or something skipped in salvage mode); after any other error
    /// the frame-set iterator is finished.
    pub fn is_recoverable(&self) -> bool {
        matches!(
            self,
            BagError::IncompleteFrameSet { .. } | BagError::Skipped { .. }
        )
    }
}
