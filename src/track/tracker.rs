//! Frame-to-frame feature tracker for one camera: KLT plus corner replenishment.
//!
//! Per frame ([`Tracker::process`]): build the new image's pyramid into the free buffer of a
//! double-buffered pair, track every live feature from the previous pyramid (KLT, optional
//! forward-backward check, optional per-feature prediction), report one [`TrackResult`] per
//! feature that was alive, keep the tracked ones, and when fewer than `min_features` remain
//! detect new Shi-Tomasi corners away from them, up to `max_features`. Everything is sized in
//! [`Tracker::new`]: the steady state allocates nothing.

use super::anchor::{AnchorOptions, Anchors};
use super::corners::{CornerDetector, CornerOptions};
use super::klt::{Klt, KltOptions, KltResult};
use super::{ImageView, Pyramid, TrackError, TrackStatus};

/// Parameters of [`Tracker`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackerOptions {
    /// KLT and pyramid parameters.
    pub klt: KltOptions,
    /// Corner detector parameters (its `max_corners` is raised to `max_features` if smaller).
    pub corners: CornerOptions,
    /// Most features alive at once (300).
    pub max_features: usize,
    /// Detect new corners when fewer than this many features survive (200).
    pub min_features: usize,
    /// Re-alignment of every tracked position against the feature's first appearance
    /// ([`super::anchor`]): tracks that do not drift.
    pub anchor: AnchorOptions,
}

impl Default for TrackerOptions {
    fn default() -> Self {
        Self {
            klt: KltOptions::default(),
            corners: CornerOptions::default(),
            max_features: 300,
            min_features: 200,
            anchor: AnchorOptions::default(),
        }
    }
}

/// A live feature.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Feature {
    /// Unique id (per tracker), increasing.
    pub id: u64,
    /// Position in the latest image (pixels).
    pub pos: [f32; 2],
    /// Number of frames it has been tracked through (0 when just detected).
    pub age: u32,
}

/// What happened to one feature between the previous and the current frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackResult {
    /// Feature id.
    pub id: u64,
    /// Position in the previous image.
    pub prev: [f32; 2],
    /// Position in the current image (meaningful when `status` is `Tracked`).
    pub curr: [f32; 2],
    /// Outcome.
    pub status: TrackStatus,
    /// Mean absolute grey-level residual over the window.
    pub residual: f32,
    /// Frames tracked so far, this one included.
    pub age: u32,
}

/// Per-camera tracker owning its pyramids, features and scratch buffers.
#[derive(Clone, Debug)]
pub struct Tracker {
    opts: TrackerOptions,
    pyramids: [Pyramid; 2],
    /// Index of the pyramid holding the latest frame.
    latest: usize,
    has_frame: bool,
    klt: Klt,
    detector: CornerDetector,
    features: Vec<Feature>,
    /// `slots[i]`: the anchor slot of `features[i]`.
    slots: Vec<u32>,
    /// Anchor slots not in use.
    free_slots: Vec<u32>,
    anchors: Anchors,
    results: Vec<TrackResult>,
    prev_pts: Vec<[f32; 2]>,
    guesses: Vec<[f32; 2]>,
    klt_out: Vec<KltResult>,
    positions: Vec<[f32; 2]>,
    next_id: u64,
    /// Frames processed (schedules the anchored refinement).
    frames: u64,
}

impl Tracker {
    /// A tracker for `width x height` mono8 frames.
    pub fn new(width: usize, height: usize, opts: TrackerOptions) -> Result<Self, TrackError> {
        opts.klt.validate()?;
        if opts.max_features == 0 {
            return Err(TrackError::InvalidOptions("max_features must be >= 1"));
        }
        let mut corner_opts = opts.corners;
        corner_opts.max_corners = corner_opts.max_corners.max(opts.max_features);
        let n = opts.max_features;
        Ok(Self {
            pyramids: [
                opts.klt.pyramid(width, height)?,
                opts.klt.pyramid(width, height)?,
            ],
            latest: 0,
            has_frame: false,
            klt: Klt::new(opts.klt)?,
            detector: CornerDetector::new(width, height, corner_opts)?,
            features: Vec::with_capacity(n),
            slots: Vec::with_capacity(n),
            free_slots: (0..n as u32).rev().collect(),
            anchors: Anchors::new(opts.anchor, n).map_err(TrackError::InvalidOptions)?,
            results: Vec::with_capacity(n),
            prev_pts: Vec::with_capacity(n),
            guesses: Vec::with_capacity(n),
            klt_out: Vec::with_capacity(n),
            positions: Vec::with_capacity(n),
            next_id: 0,
            frames: 0,
            opts,
        })
    }

    /// The options in use.
    pub fn options(&self) -> &TrackerOptions {
        &self.opts
    }

    /// Processes a frame without motion prediction.
    pub fn process(&mut self, image: ImageView<'_>) -> Result<&[TrackResult], TrackError> {
        self.process_with_prediction(image, |p| p)
    }

    /// Processes a frame; `predict` maps a feature's previous position to its expected position
    /// in this frame (for example through the gyro rotation `K R K^-1`), used as the KLT start.
    /// Returns the fate of every feature alive before this frame.
    pub fn process_with_prediction(
        &mut self,
        image: ImageView<'_>,
        mut predict: impl FnMut([f32; 2]) -> [f32; 2],
    ) -> Result<&[TrackResult], TrackError> {
        let next = 1 - self.latest;
        self.frames += 1;
        self.pyramids[next].build(image)?;
        self.results.clear();
        if self.has_frame && !self.features.is_empty() {
            self.prev_pts.clear();
            self.guesses.clear();
            self.klt_out.clear();
            for f in &self.features {
                self.prev_pts.push(f.pos);
                self.guesses.push(predict(f.pos));
                self.klt_out.push(KltResult::default());
            }
            let (prev, curr) = (&self.pyramids[self.latest], &self.pyramids[next]);
            self.klt.track(
                prev,
                curr,
                &self.prev_pts,
                Some(&self.guesses),
                &mut self.klt_out,
            )?;
            let level0 = self.pyramids[next].level(0);
            for (i, (f, r)) in self.features.iter().zip(&self.klt_out).enumerate() {
                let mut curr = r.pos;
                let slot = self.slots[i] as usize;
                // Each feature is re-aligned every `every`-th frame (spread over the slots):
                // in between it drifts by at most that many frame-to-frame steps.
                let every = self.opts.anchor.every.max(1) as u64;
                let due = (self.frames + slot as u64).is_multiple_of(every);
                if r.status == TrackStatus::Tracked && self.opts.anchor.enabled && due {
                    if let Some(level) = level0 {
                        match self.anchors.refine(slot, level, curr) {
                            Ok(p) => curr = p,
                            // Appearance changed too much (or never anchored): the track
                            // goes on from the frame-to-frame position, anchored anew.
                            Err(_) => {
                                self.anchors.anchor(slot, level, curr);
                            }
                        }
                    }
                }
                self.results.push(TrackResult {
                    id: f.id,
                    prev: f.pos,
                    curr,
                    status: r.status,
                    residual: r.residual,
                    age: f.age + 1,
                });
            }
            self.features.clear();
            let mut kept = 0;
            for (i, r) in self.results.iter().enumerate() {
                if r.status == TrackStatus::Tracked {
                    self.features.push(Feature {
                        id: r.id,
                        pos: r.curr,
                        age: r.age,
                    });
                    self.slots[kept] = self.slots[i];
                    kept += 1;
                } else {
                    self.free_slots.push(self.slots[i]);
                }
            }
            self.slots.truncate(kept);
        } else {
            self.features.clear();
            self.free_slots.append(&mut self.slots);
        }
        self.latest = next;
        self.has_frame = true;
        if self.features.len() < self.opts.min_features.min(self.opts.max_features)
            || self.features.is_empty()
        {
            self.replenish(image)?;
        }
        Ok(&self.results)
    }

    fn replenish(&mut self, image: ImageView<'_>) -> Result<(), TrackError> {
        let want = self.opts.max_features.saturating_sub(self.features.len());
        self.positions.clear();
        self.positions.extend(self.features.iter().map(|f| f.pos));
        let corners = self.detector.detect(image, &self.positions, want)?;
        let level0 = self.pyramids[self.latest].level(0);
        for c in corners {
            // One slot per feature: `want` never exceeds the free slots.
            let Some(slot) = self.free_slots.pop() else {
                break;
            };
            if self.opts.anchor.enabled {
                if let Some(level) = level0 {
                    self.anchors.anchor(slot as usize, level, c.pos);
                }
            }
            self.features.push(Feature {
                id: self.next_id,
                pos: c.pos,
                age: 0,
            });
            self.slots.push(slot);
            self.next_id += 1;
        }
        Ok(())
    }

    /// Live features, positioned in the latest frame.
    pub fn features(&self) -> &[Feature] {
        &self.features
    }

    /// Results of the latest [`Tracker::process`] call.
    pub fn results(&self) -> &[TrackResult] {
        &self.results
    }

    /// Pyramid of the latest frame, if any.
    pub fn latest_pyramid(&self) -> Option<&Pyramid> {
        self.has_frame.then(|| &self.pyramids[self.latest])
    }

    /// Forgets all features and the previous frame (ids keep increasing).
    pub fn reset(&mut self) {
        self.features.clear();
        self.free_slots.append(&mut self.slots);
        self.results.clear();
        self.has_frame = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::synth::{BlobTexture, RigidMotion};
    use crate::track::GrayImage;

    /// Whether `p` is at least 12 px inside a `w x h` image (windows near the edge see the
    /// replicated border and are biased).
    fn interior(p: [f32; 2], w: usize, h: usize) -> bool {
        p[0] >= 12.0 && p[1] >= 12.0 && p[0] <= w as f32 - 13.0 && p[1] <= h as f32 - 13.0
    }

    #[test]
    fn tracks_and_replenishes_without_growing_buffers() {
        let (w, h) = (320, 240);
        let tex = BlobTexture::new(5, w, h, 40.0);
        let mut tracker = Tracker::new(w, h, TrackerOptions::default()).unwrap();
        let first = tex.render(w, h, |p| p);
        assert!(tracker.process(first.view()).unwrap().is_empty());
        let n0 = tracker.features().len();
        assert!(n0 > 150, "{n0}");
        let caps = (tracker.features.capacity(), tracker.results.capacity());
        let mut shift = 0.0;
        for _ in 0..4 {
            shift += 1.5;
            let m = RigidMotion::translation(shift, 0.5 * shift);
            let img = tex.render(w, h, |q| m.inverse(q));
            let before: Vec<Feature> = tracker.features().to_vec();
            let results = tracker.process(img.view()).unwrap().to_vec();
            assert_eq!(results.len(), before.len());
            let mut tracked = 0;
            for (r, f) in results.iter().zip(&before) {
                assert_eq!(r.id, f.id);
                if r.status == TrackStatus::Tracked {
                    tracked += 1;
                    assert!(r.curr[0] >= 0.0 && r.curr[0] <= (w - 1) as f32);
                    if !interior(r.curr, w, h) {
                        continue;
                    }
                    let e = ((r.curr[0] - r.prev[0] - 1.5).powi(2)
                        + (r.curr[1] - r.prev[1] - 0.75).powi(2))
                    .sqrt();
                    assert!(e < 0.1, "{r:?}");
                }
            }
            assert!(tracked as f32 > 0.9 * before.len() as f32, "{tracked}");
            assert!(tracker.features().len() >= 200);
        }
        assert_eq!(
            (tracker.features.capacity(), tracker.results.capacity()),
            caps
        );
        // A frame of another size is an error, not a panic.
        assert!(tracker.process(GrayImage::new(10, 10).view()).is_err());
    }

    #[test]
    fn prediction_rescues_large_motion() {
        let (w, h) = (320, 240);
        let tex = BlobTexture::new(9, w, h, 80.0);
        let mut opts = TrackerOptions::default();
        opts.klt.levels = 1;
        let mut tracker = Tracker::new(w, h, opts).unwrap();
        tracker.process(tex.render(w, h, |p| p).view()).unwrap();
        let m = RigidMotion::translation(25.0, -20.0);
        let img = tex.render(w, h, |q| m.inverse(q));
        let res = tracker
            .process_with_prediction(img.view(), |p| [p[0] + 24.0, p[1] - 19.5])
            .unwrap();
        let ok: Vec<_> = res
            .iter()
            .filter(|r| r.status == TrackStatus::Tracked)
            .collect();
        assert!(ok.len() > res.len() / 2, "{} of {}", ok.len(), res.len());
        for r in ok.iter().filter(|r| interior(r.curr, w, h)) {
            assert!((r.curr[0] - r.prev[0] - 25.0).abs() < 0.1, "{r:?}");
            assert!((r.curr[1] - r.prev[1] + 20.0).abs() < 0.1, "{r:?}");
        }
    }

    #[test]
    fn constant_frames_give_no_features() {
        let mut tracker = Tracker::new(64, 48, TrackerOptions::default()).unwrap();
        let flat = GrayImage::from_fn(64, 48, |_, _| 100);
        for _ in 0..3 {
            assert!(tracker.process(flat.view()).unwrap().is_empty());
            assert!(tracker.features().is_empty());
        }
        assert!(Tracker::new(0, 48, TrackerOptions::default()).is_err());
    }
}
