//! [`BagSource`]: a recorded (or simulated) MCAP bag as a [`FrameSource`].
//!
//! Frame sets come out in log-time order, numbered from 0; the bag's
//! `rig.toml` describes the cameras (`images[i]` is its `i`-th camera). The
//! first bad record ends the stream with [`SourceError::Bag`], which names
//! the bag and the record (see [`crate::bag`]): `replay` reports it and exits
//! non-zero, after publishing every pose before it.

use std::path::Path;

use crate::bag::{BagError, BagReader, FrameSets};
use crate::config::RigConfig;

use super::{FrameSet, FrameSource, SourceError};

/// Streams a bag's frame sets (one chunk in memory at a time).
pub struct BagSource {
    reader: BagReader,
    sets: FrameSets,
    next_sequence: u64,
}

impl BagSource {
    /// Opens and checks the bag (see [`BagReader::open`]).
    pub fn open(path: &Path) -> Result<Self, BagError> {
        let reader = BagReader::open(path)?;
        let sets = reader.frame_sets()?;
        Ok(Self {
            reader,
            sets,
            next_sequence: 0,
        })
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
}

impl FrameSource for BagSource {
    fn next_frame_set(&mut self) -> Option<Result<FrameSet, SourceError>> {
        let record = match self.sets.next()? {
            Ok(r) => r,
            Err(e) => return Some(Err(SourceError::Bag(Box::new(e)))),
        };
        let sequence = self.next_sequence;
        self.next_sequence += 1;
        Some(Ok(FrameSet {
            sequence,
            timestamp_ns: record.timestamp_ns,
            images: record.images,
            ground_truth: record.ground_truth,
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
