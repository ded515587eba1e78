//! [`BagSource`]: a recorded (or simulated) MCAP bag as a [`FrameSource`].
//!
//! Frame sets come out in log-time order, numbered from 0; the bag's
//! `rig.toml` describes the cameras (`images[i]` is its `i`-th camera), and
//! each set carries the bag's `/imu` samples since the previous one. The
//! first bad record ends the stream with [`SourceError::Bag`], which names
//! the bag and the record (see [`crate::bag`]): `replay` reports it and exits
//! non-zero, after publishing every pose before it.
//!
//! Opened with [`Recovery::Salvage`], a bag cut off or with damaged chunks
//! is read as far as it can be: each skipped part and dropped frame set is a
//! warning on stderr naming the bag and the byte offset, the stream goes
//! on, and [`BagSource::skipped_counter`] counts the frame sets lost (the
//! replay JSON's `skipped_frames`).

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use super::{BagError, BagReader, FrameSets, Recovery};
use crate::rig_file::RigConfig;
use crate::stream::{FrameSet, FrameSource, SourceError};

/// Streams a bag's frame sets (one chunk in memory at a time).
pub struct BagSource {
    reader: BagReader,
    sets: FrameSets,
    next_sequence: u64,
    skipped: Arc<AtomicU64>,
    /// Warnings printed so far (salvage), for the closing line.
    warned: bool,
}

impl BagSource {
    /// Opens and checks the bag strictly (see [`BagReader::open`]).
    pub fn open(path: &Path) -> Result<Self, BagError> {
        Self::open_with(path, Recovery::Strict)
    }

    /// Opens and checks the bag (see [`BagReader::open_with`]); a salvaged
    /// bag is announced on stderr.
    pub fn open_with(path: &Path, recovery: Recovery) -> Result<Self, BagError> {
        let reader = BagReader::open_with(path, recovery)?;
        let warned = match reader.salvage_note() {
            Some(note) => {
                eprintln!("spherevo: warning: {}: {note}", path.display());
                true
            }
            None => false,
        };
        let sets = reader.frame_sets()?;
        Ok(Self {
            reader,
            sets,
            next_sequence: 0,
            skipped: Arc::new(AtomicU64::new(0)),
            warned,
        })
    }

    /// Frame sets lost to damage so far (salvage), readable after the
    /// source has been handed to a pipeline.
    pub fn skipped_counter(&self) -> Arc<AtomicU64> {
        self.skipped.clone()
    }

    /// The rig the bag was recorded with.
    pub fn rig(&self) -> &RigConfig {
        self.reader.rig()
    }

    /// Frame sets in the bag (from its statistics; 0 if unknown).
    pub fn frame_set_count(&self) -> u64 {
        self.reader.frame_set_count()
    }

    pub fn has_ground_truth(&self) -> bool {
        self.reader.has_ground_truth()
    }

    /// Whether the bag has an `/imu` channel (frame sets then carry its
    /// samples in [`FrameSet::imu`]).
    pub fn has_imu(&self) -> bool {
        self.reader.has_imu()
    }
}

impl FrameSource for BagSource {
    fn next_frame_set(&mut self) -> Option<Result<FrameSet, SourceError>> {
        let salvage = self.reader.recovery() == Recovery::Salvage;
        let record = loop {
            let item = self.sets.next();
            self.skipped
                .store(self.sets.skipped_frame_sets(), Ordering::Relaxed);
            match item {
                Some(Ok(r)) => break r,
                Some(Err(e)) if salvage && e.is_recoverable() => {
                    eprintln!("spherevo: warning: {e}");
                    self.warned = true;
                }
                Some(Err(e)) => return Some(Err(SourceError::Bag(Box::new(e)))),
                None => {
                    if self.warned {
                        self.warned = false;
                        eprintln!(
                            "spherevo: warning: {}: recovered {} frame sets, {} lost to damage",
                            self.reader.path().display(),
                            self.next_sequence,
                            self.sets.skipped_frame_sets()
                        );
                    }
                    return None;
                }
            }
        };
        let sequence = self.next_sequence;
        self.next_sequence += 1;
        Some(Ok(FrameSet {
            sequence,
            timestamp_ns: record.timestamp_ns,
            images: record.images,
            ground_truth: record.ground_truth,
            imu: record.imu,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bag::BagWriter;
    use crate::track::GrayImage;
    use nalgebra::Isometry3;

    /// The built-in rig with 32 x 24 images (principal points moved inside).
    fn tiny_rig() -> RigConfig {
        let mut rig = RigConfig::builtin_uav();
        for c in &mut rig.cameras {
            c.width = 32;
            c.height = 24;
            c.cx = 16.0;
            c.cy = 12.0;
        }
        rig
    }

    #[test]
    fn streams_frame_sets_then_reports_a_truncated_bag() {
        let dir = std::env::temp_dir().join(format!("spherevo-bagsrc-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("ok.mcap");
        let rig = tiny_rig();
        let mut w = BagWriter::create(&path, &rig).unwrap();
        let img = GrayImage::from_fn(32, 24, |x, y| (x * 7 + y * 3) as u8);
        for n in 0..5u64 {
            let views = [img.view(), img.view(), img.view()];
            let gt = Isometry3::translation(n as f64 * 0.1, 0.0, 0.0);
            w.write_frame_set(1_000 + n * 33_333_333, &views, Some(&gt))
                .unwrap();
        }
        w.finish().unwrap();
        let mut src = BagSource::open(&path).unwrap();
        assert_eq!(src.rig().cameras.len(), 3);
        assert!(src.has_ground_truth());
        let mut n = 0;
        while let Some(f) = src.next_frame_set() {
            let f = f.unwrap();
            assert_eq!(f.sequence, n);
            assert_eq!(f.images.len(), 3);
            assert_eq!(f.images[1], img);
            n += 1;
        }
        assert_eq!(n, 5);

        // Cut the file in half: opening fails with an error naming the bag.
        let bytes = std::fs::read(&path).unwrap();
        let cut = dir.join("cut.mcap");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let e = BagSource::open(&cut).err().unwrap().to_string();
        assert!(e.contains("cut.mcap"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
