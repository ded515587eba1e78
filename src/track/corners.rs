//! Shi-Tomasi ("good features to track") corners, spread over the image.
//!
//! For every pixel the structure tensor of the Sobel gradients `(g_x, g_y)` summed over a 3x3
//! block `B` (OpenCV's `blockSize = 3`, `ksize = 3`),
//!
//! ```text
//! M = sum_B [ g_x^2    g_x g_y ]  = [ a  b ]     lambda_min = (a + c) / 2 - sqrt(((a - c) / 2)^2 + b^2)
//!           [ g_x g_y  g_y^2   ]    [ b  c ]
//! ```
//!
//! is reduced to its smaller eigenvalue. Scores are reported normalised to mean squared grey-level
//! gradient per pixel (`lambda_min / (8^2 * 9)`: a Sobel kernel has gain 8, the block 9 pixels).
//! A pixel is a candidate if its score exceeds `quality_level * max_score` (and the absolute floor
//! `min_score`), is a 3x3 local maximum, and lies at least `border` pixels inside the image.
//! Candidates are taken strongest first; one is accepted if no accepted corner (or existing
//! feature passed in by the caller, so the tracker can replenish without duplicates) lies within
//! `min_distance`, and, in a first pass, if its grid bucket (`grid_cols x grid_rows` over the
//! image) holds fewer than `ceil(max_corners / buckets)` points, so corners spread over the whole
//! image; a second pass without the bucket cap tops up to the requested count.
//!
//! Hand-written, allocation-free per call (all buffers sized in [`CornerDetector::new`]), and
//! streamed row by row: the Sobel terms, the three tensor channels and their 3x3 box sums live in
//! rings of three rows, so only the score image is written to memory. The minimum-distance test
//! uses a grid of cells of side `min_distance / sqrt(2)`, so two accepted corners never share a
//! cell and only the 5x5 cells around a candidate need checking.

use super::{ImageView, TrackError};

/// Parameters of [`CornerDetector`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CornerOptions {
    /// Upper bound of corners per call (also sets the per-bucket cap).
    pub max_corners: usize,
    /// Relative threshold: keep scores above `quality_level * max score` (OpenCV's 0.01).
    pub quality_level: f32,
    /// Minimum distance in pixels between returned corners and to existing features.
    pub min_distance: f32,
    /// Absolute score floor, in squared grey levels per pixel (rejects noise in flat images).
    pub min_score: f32,
    /// Corners closer than this to the image edge are not returned (at least 3).
    pub border: usize,
    /// Number of bucket columns used to spread corners.
    pub grid_cols: usize,
    /// Number of bucket rows used to spread corners.
    pub grid_rows: usize,
}

impl Default for CornerOptions {
    fn default() -> Self {
        Self {
            max_corners: 300,
            quality_level: 0.01,
            min_distance: 10.0,
            min_score: 1.0,
            border: 8,
            grid_cols: 8,
            grid_rows: 6,
        }
    }
}

/// A detected corner: pixel position and normalised Shi-Tomasi score.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Corner {
    /// Pixel position `(x, y)` (pixel centres at integers).
    pub pos: [f32; 2],
    /// `lambda_min` normalised to squared grey levels per pixel.
    pub score: f32,
}

/// Slots per minimum-distance cell (existing features may crowd a cell; new corners never do).
const CELL_SLOTS: usize = 4;

/// Shi-Tomasi detector with buffers for one image size.
#[derive(Clone, Debug)]
pub struct CornerDetector {
    opts: CornerOptions,
    width: usize,
    height: usize,
    /// Score image, `width * height`, zero where not computed.
    score: Vec<f32>,
    /// Rings of three rows: horizontal Sobel difference and smoothing of input rows.
    diff: Vec<f32>,
    smooth: Vec<f32>,
    /// The current input row as f32.
    row_f32: Vec<f32>,
    /// Ring of three rows of tensor channels (a, b, c interleaved by channel blocks).
    tensor: Vec<f32>,
    /// Vertical 3-row sums of the tensor channels.
    vsum: Vec<f32>,
    /// NMS rings (horizontal 3-max of score rows) and a flag row.
    hmax: Vec<f32>,
    flags: Vec<u8>,
    /// Candidates: `score bits << 32 | pixel index`.
    candidates: Vec<u64>,
    max_candidates: usize,
    /// Minimum-distance grid.
    cell_size: f32,
    cells_x: usize,
    cells_y: usize,
    cell_count: Vec<u8>,
    cell_pts: Vec<[f32; 2]>,
    /// Spread buckets.
    bucket_count: Vec<u16>,
    out: Vec<Corner>,
}

impl CornerDetector {
    /// A detector for `width x height` images.
    pub fn new(width: usize, height: usize, opts: CornerOptions) -> Result<Self, TrackError> {
        if width == 0 || height == 0 {
            return Err(TrackError::InvalidImage("image has zero width or height"));
        }
        if !(opts.quality_level.is_finite() && opts.quality_level >= 0.0) {
            return Err(TrackError::InvalidOptions("quality_level must be >= 0"));
        }
        if !(opts.min_distance.is_finite() && opts.min_distance >= 0.0) {
            return Err(TrackError::InvalidOptions("min_distance must be >= 0"));
        }
        if !opts.min_score.is_finite() {
            return Err(TrackError::InvalidOptions("min_score must be finite"));
        }
        if opts.grid_cols == 0 || opts.grid_rows == 0 {
            return Err(TrackError::InvalidOptions(
                "grid_cols and grid_rows must be >= 1",
            ));
        }
        let cell_size = (opts.min_distance / std::f32::consts::SQRT_2).max(1.0);
        let cells_x = (width as f32 / cell_size).ceil() as usize + 1;
        let cells_y = (height as f32 / cell_size).ceil() as usize + 1;
        let max_candidates = width * height / 4 + 1024;
        Ok(Self {
            opts,
            width,
            height,
            score: vec![0.0; width * height],
            diff: vec![0.0; 3 * width],
            smooth: vec![0.0; 3 * width],
            row_f32: vec![0.0; width],
            tensor: vec![0.0; 9 * width],
            vsum: vec![0.0; 3 * width],
            hmax: vec![0.0; 3 * width],
            flags: vec![0; width],
            candidates: Vec::with_capacity(max_candidates),
            max_candidates,
            cell_size,
            cells_x,
            cells_y,
            cell_count: vec![0; cells_x * cells_y],
            cell_pts: vec![[0.0; 2]; cells_x * cells_y * CELL_SLOTS],
            bucket_count: vec![0; opts.grid_cols * opts.grid_rows],
            out: Vec::with_capacity(opts.max_corners),
        })
    }

    /// The options in use.
    pub fn options(&self) -> &CornerOptions {
        &self.opts
    }

    /// Normalised score image of the last call (`width * height`, row-major, zero at the edge).
    pub fn score_image(&self) -> &[f32] {
        &self.score
    }

    /// Detects up to `min(max_new, max_corners)` corners in `image`, at least `min_distance`
    /// from each other and from every point of `existing` (features already tracked).
    pub fn detect(
        &mut self,
        image: ImageView<'_>,
        existing: &[[f32; 2]],
        max_new: usize,
    ) -> Result<&[Corner], TrackError> {
        if image.width() != self.width || image.height() != self.height {
            return Err(TrackError::SizeMismatch {
                expected: (self.width, self.height),
                got: (image.width(), image.height()),
            });
        }
        self.out.clear();
        self.candidates.clear();
        let want = max_new.min(self.opts.max_corners);
        if want == 0 || self.width < 7 || self.height < 7 {
            return Ok(&self.out);
        }
        let max_score = self.compute_scores(image);
        let threshold = (self.opts.quality_level * max_score).max(self.opts.min_score);
        if max_score <= 0.0 || max_score < threshold {
            return Ok(&self.out);
        }
        self.collect_candidates(threshold);
        self.select(existing, want);
        Ok(&self.out)
    }

    /// Fills `score` with normalised `lambda_min`; returns its maximum.
    fn compute_scores(&mut self, image: ImageView<'_>) -> f32 {
        let (w, h) = (self.width, self.height);
        let norm = 1.0 / (64.0 * 9.0);
        let mut max8 = [0f32; 8];
        for r in 0..h {
            // Horizontal Sobel parts of input row r: diff = I(x+1) - I(x-1), smooth = [1 2 1].
            let src = image.row(r);
            let slot = r % 3;
            let fl = &mut self.row_f32[..w];
            for (o, &v) in fl.iter_mut().zip(src) {
                *o = f32::from(v);
            }
            let d = &mut self.diff[slot * w..(slot + 1) * w];
            let s = &mut self.smooth[slot * w..(slot + 1) * w];
            for ((((od, os), &a), &b), &c) in d[1..w - 1]
                .iter_mut()
                .zip(s[1..w - 1].iter_mut())
                .zip(&fl[..w - 2])
                .zip(&fl[1..w - 1])
                .zip(&fl[2..])
            {
                *od = c - a;
                *os = (a + c) + 2.0 * b;
            }
            if r >= 2 {
                self.tensor_row(r - 1);
            }
            if r >= 4 {
                let y = r - 2;
                self.score_row(y, norm);
                let row = &self.score[y * w..(y + 1) * w];
                for c in row.chunks_exact(8) {
                    for k in 0..8 {
                        max8[k] = fmax(max8[k], c[k]);
                    }
                }
                for &v in row.chunks_exact(8).remainder() {
                    max8[0] = fmax(max8[0], v);
                }
            }
        }
        // Rows and columns never scored stay zero.
        for y in [0, 1, h - 2, h - 1] {
            self.score[y * w..(y + 1) * w].fill(0.0);
        }
        max8.iter().fold(0.0, |m, &v| fmax(m, v))
    }

    /// Tensor channels of Sobel row `r` (needs input rows r-1, r, r+1) into ring slot `r % 3`.
    fn tensor_row(&mut self, r: usize) {
        let w = self.width;
        let (s0, s1, s2) = ((r - 1) % 3, r % 3, (r + 1) % 3);
        let d0 = &self.diff[s0 * w..(s0 + 1) * w];
        let d1 = &self.diff[s1 * w..(s1 + 1) * w];
        let d2 = &self.diff[s2 * w..(s2 + 1) * w];
        let m0 = &self.smooth[s0 * w..(s0 + 1) * w];
        let m2 = &self.smooth[s2 * w..(s2 + 1) * w];
        let slot = r % 3;
        let t = &mut self.tensor[slot * 3 * w..(slot + 1) * 3 * w];
        let (ta, rest) = t.split_at_mut(w);
        let (tb, tc) = rest.split_at_mut(w);
        let n = w - 2;
        for (((((((a, b), c), &x0), &x1), &x2), &y0), &y2) in ta[1..w - 1]
            .iter_mut()
            .zip(&mut tb[1..w - 1])
            .zip(&mut tc[1..w - 1])
            .zip(&d0[1..1 + n])
            .zip(&d1[1..1 + n])
            .zip(&d2[1..1 + n])
            .zip(&m0[1..1 + n])
            .zip(&m2[1..1 + n])
        {
            let gx = x0 + 2.0 * x1 + x2;
            let gy = y2 - y0;
            *a = gx * gx;
            *b = gx * gy;
            *c = gy * gy;
        }
    }

    /// Score row `y` from tensor rows y-1, y, y+1 (box 3x3) and the eigenvalue formula.
    fn score_row(&mut self, y: usize, norm: f32) {
        let w = self.width;
        let slots = [(y - 1) % 3, y % 3, (y + 1) % 3];
        for ch in 0..3 {
            let v = &mut self.vsum[ch * w..(ch + 1) * w];
            let row = |s: usize| &self.tensor[(s * 3 + ch) * w..(s * 3 + ch + 1) * w];
            let (r0, r1, r2) = (row(slots[0]), row(slots[1]), row(slots[2]));
            for (((o, &a), &b), &c) in v[1..w - 1]
                .iter_mut()
                .zip(&r0[1..w - 1])
                .zip(&r1[1..w - 1])
                .zip(&r2[1..w - 1])
            {
                *o = a + b + c;
            }
        }
        let (va, rest) = self.vsum.split_at(w);
        let (vb, vc) = rest.split_at(w);
        let out = &mut self.score[y * w..(y + 1) * w];
        out[..2].fill(0.0);
        out[w - 2..].fill(0.0);
        let n = w - 4;
        let (a0, a1, a2) = (&va[1..1 + n], &va[2..2 + n], &va[3..3 + n]);
        let (b0, b1, b2) = (&vb[1..1 + n], &vb[2..2 + n], &vb[3..3 + n]);
        let (c0, c1, c2) = (&vc[1..1 + n], &vc[2..2 + n], &vc[3..3 + n]);
        for (((((((((o, &a0), &a1), &a2), &b0), &b1), &b2), &c0), &c1), &c2) in out[2..w - 2]
            .iter_mut()
            .zip(a0)
            .zip(a1)
            .zip(a2)
            .zip(b0)
            .zip(b1)
            .zip(b2)
            .zip(c0)
            .zip(c1)
            .zip(c2)
        {
            let a = a0 + a1 + a2;
            let b = b0 + b1 + b2;
            let c = c0 + c1 + c2;
            let half_diff = 0.5 * (a - c);
            let lmin = 0.5 * (a + c) - (half_diff * half_diff + b * b).sqrt();
            *o = fmax(lmin, 0.0) * norm;
        }
    }

    /// 3x3 non-maximum suppression and thresholding into `candidates`.
    fn collect_candidates(&mut self, threshold: f32) {
        let (w, h) = (self.width, self.height);
        let b = self.opts.border.max(3);
        if w <= 2 * b || h <= 2 * b {
            return;
        }
        let hmax_row = |score: &[f32], hmax: &mut [f32], y: usize| {
            let src = &score[y * w..(y + 1) * w];
            let dst = &mut hmax[(y % 3) * w..(y % 3 + 1) * w];
            for (((o, &l), &c), &r) in dst[1..w - 1]
                .iter_mut()
                .zip(&src[..w - 2])
                .zip(&src[1..w - 1])
                .zip(&src[2..])
            {
                *o = fmax(fmax(l, c), r);
            }
        };
        hmax_row(&self.score, &mut self.hmax, b - 1);
        hmax_row(&self.score, &mut self.hmax, b);
        for y in b..h - b {
            hmax_row(&self.score, &mut self.hmax, y + 1);
            let (s0, s1, s2) = ((y - 1) % 3, y % 3, (y + 1) % 3);
            let m0 = &self.hmax[s0 * w..(s0 + 1) * w];
            let m1 = &self.hmax[s1 * w..(s1 + 1) * w];
            let m2 = &self.hmax[s2 * w..(s2 + 1) * w];
            let row = &self.score[y * w..(y + 1) * w];
            let flags = &mut self.flags[..w - 2 * b];
            for ((((f, &v), &a), &c), &d) in flags
                .iter_mut()
                .zip(&row[b..w - b])
                .zip(&m0[b..w - b])
                .zip(&m1[b..w - b])
                .zip(&m2[b..w - b])
            {
                *f = u8::from(v > threshold) & u8::from(v >= fmax(fmax(a, c), d));
            }
            // Scan eight flags at a time; candidates are sparse.
            let mut chunks = flags.chunks_exact(8);
            for (ci, chunk) in chunks.by_ref().enumerate() {
                let mut bits = u64::from_le_bytes(chunk.try_into().unwrap_or([0; 8]));
                while bits != 0 {
                    let k = (bits.trailing_zeros() / 8) as usize;
                    bits &= !(0xFFu64 << (8 * k));
                    let x = b + ci * 8 + k;
                    push_candidate(&mut self.candidates, self.max_candidates, row[x], y * w + x);
                }
            }
            let done = flags.len() - chunks.remainder().len();
            for (k, &f) in chunks.remainder().iter().enumerate() {
                if f != 0 {
                    let x = b + done + k;
                    push_candidate(&mut self.candidates, self.max_candidates, row[x], y * w + x);
                }
            }
        }
    }

    fn cell_of(&self, p: [f32; 2]) -> Option<(usize, usize)> {
        if !(p[0].is_finite() && p[1].is_finite()) || p[0] < 0.0 || p[1] < 0.0 {
            return None;
        }
        let cx = (p[0] / self.cell_size) as usize;
        let cy = (p[1] / self.cell_size) as usize;
        (cx < self.cells_x && cy < self.cells_y).then_some((cx, cy))
    }

    fn bucket_of(&self, p: [f32; 2]) -> usize {
        let gx = ((p[0] * self.opts.grid_cols as f32 / self.width as f32) as usize)
            .min(self.opts.grid_cols - 1);
        let gy = ((p[1] * self.opts.grid_rows as f32 / self.height as f32) as usize)
            .min(self.opts.grid_rows - 1);
        gy * self.opts.grid_cols + gx
    }

    fn far_enough(&self, p: [f32; 2], cx: usize, cy: usize) -> bool {
        let d2 = self.opts.min_distance * self.opts.min_distance;
        for y in cy.saturating_sub(2)..(cy + 3).min(self.cells_y) {
            for x in cx.saturating_sub(2)..(cx + 3).min(self.cells_x) {
                let c = y * self.cells_x + x;
                let n = self.cell_count[c] as usize;
                for q in &self.cell_pts[c * CELL_SLOTS..c * CELL_SLOTS + n] {
                    let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
                    if dx * dx + dy * dy < d2 {
                        return false;
                    }
                }
            }
        }
        true
    }

    fn occupy(&mut self, p: [f32; 2], cx: usize, cy: usize) {
        let c = cy * self.cells_x + cx;
        let n = self.cell_count[c] as usize;
        if n < CELL_SLOTS {
            self.cell_pts[c * CELL_SLOTS + n] = p;
            self.cell_count[c] += 1;
        }
    }

    fn select(&mut self, existing: &[[f32; 2]], want: usize) {
        self.cell_count.fill(0);
        self.bucket_count.fill(0);
        for &p in existing {
            if let Some((cx, cy)) = self.cell_of(p) {
                self.occupy(p, cx, cy);
                let b = self.bucket_of(p);
                self.bucket_count[b] = self.bucket_count[b].saturating_add(1);
            }
        }
        let buckets = self.opts.grid_cols * self.opts.grid_rows;
        let cap = self.opts.max_corners.div_ceil(buckets).max(1) as u16;
        // Strongest first; sort only a generous head, the tail if it is ever needed.
        let n = self.candidates.len();
        let head = (16 * want + 1024).min(n);
        if head < n {
            self.candidates
                .select_nth_unstable_by(head, |a, b| b.cmp(a));
        }
        self.candidates[..head].sort_unstable_by(|a, b| b.cmp(a));
        let mut tail_sorted = head == n;
        for pass in 0..2 {
            let mut i = 0;
            while i < n && self.out.len() < want {
                if i == head && !tail_sorted {
                    self.candidates[head..].sort_unstable_by(|a, b| b.cmp(a));
                    tail_sorted = true;
                }
                let key = self.candidates[i];
                i += 1;
                if key == 0 {
                    continue; // taken in pass 0
                }
                let idx = (key & 0xFFFF_FFFF) as usize;
                let p = [(idx % self.width) as f32, (idx / self.width) as f32];
                let bucket = self.bucket_of(p);
                if pass == 0 && self.bucket_count[bucket] >= cap {
                    continue;
                }
                let Some((cx, cy)) = self.cell_of(p) else {
                    continue;
                };
                if !self.far_enough(p, cx, cy) {
                    continue;
                }
                self.occupy(p, cx, cy);
                self.bucket_count[bucket] = self.bucket_count[bucket].saturating_add(1);
                self.out.push(Corner {
                    pos: p,
                    score: f32::from_bits((key >> 32) as u32),
                });
                self.candidates[i - 1] = 0;
            }
            if self.out.len() >= want {
                break;
            }
        }
    }
}

/// Appends a candidate key (`score bits << 32 | pixel index`) unless the buffer is full.
#[inline(always)]
fn push_candidate(candidates: &mut Vec<u64>, max: usize, score: f32, index: usize) {
    if candidates.len() < max {
        candidates.push((u64::from(score.to_bits()) << 32) | index as u64);
    }
}

/// `max` without NaN handling (one `maxps`; scores are never NaN).
#[inline(always)]
fn fmax(a: f32, b: f32) -> f32 {
    if a > b {
        a
    } else {
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::synth::{checkerboard, BlobTexture};
    use crate::track::GrayImage;

    #[test]
    fn checkerboard_corners_land_on_lattice_corners() {
        let sq = 16;
        let img = checkerboard(160, 128, sq, 40, 200);
        let mut det = CornerDetector::new(160, 128, CornerOptions::default()).unwrap();
        let corners = det.detect(img.view(), &[], 300).unwrap();
        // Inner lattice corners at least `border` inside: x in {16..144}, y in {16..112}.
        let expected = 9 * 7;
        assert_eq!(corners.len(), expected, "{corners:?}");
        for c in corners {
            let lx = ((c.pos[0] + 0.5) / sq as f32).round() * sq as f32 - 0.5;
            let ly = ((c.pos[1] + 0.5) / sq as f32).round() * sq as f32 - 0.5;
            assert!(
                (c.pos[0] - lx).abs() <= 0.5 && (c.pos[1] - ly).abs() <= 0.5,
                "{c:?}"
            );
        }
    }

    #[test]
    fn textured_image_gives_spread_distinct_corners() {
        let (w, h) = (640, 480);
        let img = BlobTexture::new(11, w, h, 0.0).render(w, h, |p| p);
        let opts = CornerOptions::default();
        let mut det = CornerDetector::new(w, h, opts).unwrap();
        let corners = det.detect(img.view(), &[], 300).unwrap().to_vec();
        assert_eq!(corners.len(), 300);
        let mut per_bucket = [0usize; 48];
        for (i, a) in corners.iter().enumerate() {
            assert!(a.pos[0] >= 8.0 && a.pos[0] < (w - 8) as f32);
            assert!(a.pos[1] >= 8.0 && a.pos[1] < (h - 8) as f32);
            per_bucket[det.bucket_of(a.pos)] += 1;
            for b in &corners[i + 1..] {
                let d = ((a.pos[0] - b.pos[0]).powi(2) + (a.pos[1] - b.pos[1]).powi(2)).sqrt();
                assert!(d >= 10.0, "{a:?} {b:?}");
            }
        }
        assert!(per_bucket.iter().all(|&n| n >= 3), "{per_bucket:?}");
        // Replenishing around existing features keeps the distance to them too.
        let existing: Vec<[f32; 2]> = corners[..200].iter().map(|c| c.pos).collect();
        let more = det.detect(img.view(), &existing, 100).unwrap();
        assert_eq!(more.len(), 100);
        for c in more {
            for e in &existing {
                let d2 = (c.pos[0] - e[0]).powi(2) + (c.pos[1] - e[1]).powi(2);
                assert!(d2 >= 100.0);
            }
        }
    }

    #[test]
    fn degenerate_images_give_no_corners() {
        let mut det = CornerDetector::new(64, 48, CornerOptions::default()).unwrap();
        let flat = GrayImage::from_fn(64, 48, |_, _| 77);
        assert!(det.detect(flat.view(), &[], 300).unwrap().is_empty());
        assert!(det.detect(GrayImage::new(63, 48).view(), &[], 1).is_err());
        let nan = [[f32::NAN, 1.0], [-5.0, 1e9]];
        let board = checkerboard(64, 48, 8, 0, 255);
        assert!(!det.detect(board.view(), &nan, 300).unwrap().is_empty());
        for (w, h) in [(1, 1), (3, 2), (7, 7), (12, 9)] {
            let mut tiny = CornerDetector::new(w, h, CornerOptions::default()).unwrap();
            let img = checkerboard(w, h, 2, 0, 255);
            assert!(tiny.detect(img.view(), &[], 10).is_ok());
        }
        assert!(CornerDetector::new(0, 10, CornerOptions::default()).is_err());
    }
}
