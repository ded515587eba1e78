//! Image pyramids with preallocated, border-padded f32 levels.
//!
//! Level 0 is the mono8 image converted to f32; level `l + 1` is level `l` low-pass filtered and
//! subsampled by two, either
//! - [`Downsample::Gaussian5`]: the separable 5-tap binomial `[1 4 6 4 1] / 16` kernel centred on
//!   the even pixels (as OpenCV's `pyrDown`), size `ceil(w / 2)`, and level coordinates
//!   `x_l = x_0 / 2^l`; or
//! - [`Downsample::Box2x2`]: the mean of 2x2 blocks, size `floor(w / 2)` (at least 1), and
//!   `x_l = (x_0 + 0.5) / 2^l - 0.5` (a level pixel sits at the centre of its block).
//!
//! Every level is stored with a `margin` of replicated border pixels on all four sides, so the
//! tracker can read whole windows near (and a little beyond) the border without bounds logic in
//! its inner loops; rows are contiguous and `stride` is a multiple of 8 floats. A `Pyramid` is
//! sized once ([`Pyramid::new`]) and rebuilt in place for every frame ([`Pyramid::build`]),
//! allocating nothing.

use super::{ImageView, TrackError};

/// Low-pass filter used between pyramid levels.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Downsample {
    /// Separable `[1 4 6 4 1] / 16` Gaussian, then keep the even pixels.
    #[default]
    Gaussian5,
    /// Mean of each 2x2 block.
    Box2x2,
}

/// One pyramid level: an f32 image with a replicated border of `margin` pixels.
#[derive(Clone, Debug)]
pub struct Level {
    data: Vec<f32>,
    width: usize,
    height: usize,
    stride: usize,
    margin: usize,
}

impl Level {
    fn new(width: usize, height: usize, margin: usize) -> Self {
        let stride = (width + 2 * margin).div_ceil(8) * 8;
        Self {
            data: vec![0.0; stride * (height + 2 * margin)],
            width,
            height,
            stride,
            margin,
        }
    }

    /// Width in pixels (without the border).
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels (without the border).
    pub fn height(&self) -> usize {
        self.height
    }

    /// Border width in pixels on each side.
    pub fn margin(&self) -> usize {
        self.margin
    }

    /// Floats between the starts of two consecutive rows of [`Level::data`].
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Width including both borders (the readable part of a row of [`Level::data`]).
    pub fn padded_width(&self) -> usize {
        self.width + 2 * self.margin
    }

    /// Height including both borders.
    pub fn padded_height(&self) -> usize {
        self.height + 2 * self.margin
    }

    /// The padded buffer: pixel `(x, y)` is at `(y + margin) * stride + x + margin` for
    /// `-margin <= x < width + margin`, same for `y`.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// Pixel `(x, y)`; inside the border it is the replicated edge pixel; `None` beyond.
    pub fn get(&self, x: isize, y: isize) -> Option<f32> {
        let m = self.margin as isize;
        let (px, py) = (x + m, y + m);
        if px < 0 || py < 0 || px >= self.padded_width() as isize {
            return None;
        }
        if py >= self.padded_height() as isize {
            return None;
        }
        self.data
            .get(py as usize * self.stride + px as usize)
            .copied()
    }

    /// Bilinear interpolation at the real point `(x, y)` (pixel centres at integers); `None` if
    /// the 2x2 neighbourhood leaves the padded buffer or the point is not finite.
    pub fn sample(&self, x: f32, y: f32) -> Option<f32> {
        if !(x.is_finite() && y.is_finite()) {
            return None;
        }
        let (fx, fy) = (x.floor(), y.floor());
        let (ax, ay) = (x - fx, y - fy);
        let (ix, iy) = (fx as isize, fy as isize);
        let v00 = self.get(ix, iy)?;
        let v01 = self.get(ix + 1, iy)?;
        let v10 = self.get(ix, iy + 1)?;
        let v11 = self.get(ix + 1, iy + 1)?;
        Some((1.0 - ay) * ((1.0 - ax) * v00 + ax * v01) + ay * ((1.0 - ax) * v10 + ax * v11))
    }

    /// Interior row `y` (`width` floats).
    pub fn row(&self, y: usize) -> &[f32] {
        let start = (y + self.margin) * self.stride + self.margin;
        &self.data[start..start + self.width]
    }

    /// Replicates the edge pixels of the interior into the border.
    fn fill_border(&mut self) {
        let (m, w, h, s) = (self.margin, self.width, self.height, self.stride);
        let pw = w + 2 * m;
        for y in m..m + h {
            let row = &mut self.data[y * s..y * s + pw];
            let (left, rest) = row.split_at_mut(m);
            let (mid, right) = rest.split_at_mut(w);
            left.fill(mid[0]);
            right.fill(mid[w - 1]);
        }
        for y in 0..m {
            self.data.copy_within(m * s..m * s + pw, y * s);
            let last = (m + h - 1) * s;
            self.data.copy_within(last..last + pw, (m + h + y) * s);
        }
    }

    /// Padded row `py` (0-based in the padded buffer), `padded_width` floats.
    fn padded_row(&self, py: usize) -> &[f32] {
        &self.data[py * self.stride..py * self.stride + self.padded_width()]
    }
}

/// A preallocated image pyramid, rebuilt in place for every frame.
#[derive(Clone, Debug)]
pub struct Pyramid {
    levels: Vec<Level>,
    downsample: Downsample,
    tmp: Vec<f32>,
    built: bool,
}

impl Pyramid {
    /// Allocates `levels` levels for `width x height` images with `margin` border pixels
    /// (at least 3, which the 5-tap filter needs; the tracker asks for more, see
    /// [`super::KltOptions::pyramid_margin`]).
    pub fn new(
        width: usize,
        height: usize,
        levels: usize,
        margin: usize,
        downsample: Downsample,
    ) -> Result<Self, TrackError> {
        if width == 0 || height == 0 {
            return Err(TrackError::InvalidImage("image has zero width or height"));
        }
        if levels == 0 || levels > 12 {
            return Err(TrackError::InvalidOptions(
                "pyramid levels must be in 1..=12",
            ));
        }
        let margin = margin.max(3);
        let mut all = Vec::with_capacity(levels);
        let (mut w, mut h) = (width, height);
        for _ in 0..levels {
            all.push(Level::new(w, h, margin));
            (w, h) = match downsample {
                Downsample::Gaussian5 => (w.div_ceil(2), h.div_ceil(2)),
                Downsample::Box2x2 => ((w / 2).max(1), (h / 2).max(1)),
            };
        }
        Ok(Self {
            tmp: vec![0.0; width + 2 * margin + 8],
            levels: all,
            downsample,
            built: false,
        })
    }

    /// Rebuilds every level from `image`, which must have the size given to [`Pyramid::new`].
    pub fn build(&mut self, image: ImageView<'_>) -> Result<(), TrackError> {
        let l0 = &mut self.levels[0];
        if image.width() != l0.width || image.height() != l0.height {
            return Err(TrackError::SizeMismatch {
                expected: (l0.width, l0.height),
                got: (image.width(), image.height()),
            });
        }
        let (m, s) = (l0.margin, l0.stride);
        for y in 0..l0.height {
            let start = (y + m) * s + m;
            let dst = &mut l0.data[start..start + l0.width];
            for (d, &v) in dst.iter_mut().zip(image.row(y)) {
                *d = f32::from(v);
            }
        }
        l0.fill_border();
        for l in 1..self.levels.len() {
            let (lower, upper) = self.levels.split_at_mut(l);
            let src = &lower[l - 1];
            let dst = &mut upper[0];
            match self.downsample {
                Downsample::Gaussian5 => gaussian5_down(src, dst, &mut self.tmp),
                Downsample::Box2x2 => box2x2_down(src, dst),
            }
            dst.fill_border();
        }
        self.built = true;
        Ok(())
    }

    /// Whether [`Pyramid::build`] has run since construction.
    pub fn is_built(&self) -> bool {
        self.built
    }

    /// Number of levels.
    pub fn num_levels(&self) -> usize {
        self.levels.len()
    }

    /// Level `l` (0 = full resolution), if it exists.
    pub fn level(&self, l: usize) -> Option<&Level> {
        self.levels.get(l)
    }

    /// All levels, finest first.
    pub fn levels(&self) -> &[Level] {
        &self.levels
    }

    /// Filter used between levels.
    pub fn downsample(&self) -> Downsample {
        self.downsample
    }

    /// Border width of every level.
    pub fn margin(&self) -> usize {
        self.levels[0].margin
    }

    /// Level-0 width and height.
    pub fn size(&self) -> (usize, usize) {
        (self.levels[0].width, self.levels[0].height)
    }

    /// Maps a level-0 point to level `l` coordinates.
    pub fn to_level(&self, p: [f32; 2], l: usize) -> [f32; 2] {
        let s = 1.0 / (1u32 << l.min(31)) as f32;
        match self.downsample {
            Downsample::Gaussian5 => [p[0] * s, p[1] * s],
            Downsample::Box2x2 => [(p[0] + 0.5) * s - 0.5, (p[1] + 0.5) * s - 0.5],
        }
    }

    /// Maps a level-`l` point back to level-0 coordinates.
    pub fn from_level(&self, p: [f32; 2], l: usize) -> [f32; 2] {
        let s = (1u32 << l.min(31)) as f32;
        match self.downsample {
            Downsample::Gaussian5 => [p[0] * s, p[1] * s],
            Downsample::Box2x2 => [(p[0] + 0.5) * s - 0.5, (p[1] + 0.5) * s - 0.5],
        }
    }
}

/// `dst(x, y) = sum_ij k_i k_j src(2x + i, 2y + j)`, `k = [1 4 6 4 1] / 16`, `i, j in -2..=2`.
///
/// The vertical pass writes the even and odd source columns `2k - 2` and `2k - 1` to separate
/// rows `even[k]`, `odd[k]`, so the horizontal pass is a contiguous, vectorisable map:
/// `dst(x) = even[x] + 4 odd[x] + 6 even[x + 1] + 4 odd[x + 1] + even[x + 2]`.
fn gaussian5_down(src: &Level, dst: &mut Level, tmp: &mut [f32]) {
    let m = src.margin;
    let (dw, dm, ds) = (dst.width, dst.margin, dst.stride);
    let pairs = dw + 2;
    let (even, rest) = tmp.split_at_mut(pairs);
    let odd = &mut rest[..pairs];
    let cols = m - 2..m - 2 + 2 * pairs;
    for oy in 0..dst.height {
        let cy = 2 * oy + m;
        let r0 = &src.padded_row(cy - 2)[cols.clone()];
        let r1 = &src.padded_row(cy - 1)[cols.clone()];
        let r2 = &src.padded_row(cy)[cols.clone()];
        let r3 = &src.padded_row(cy + 1)[cols.clone()];
        let r4 = &src.padded_row(cy + 2)[cols.clone()];
        for ((((((e, o), a), b), c), d), f) in even
            .iter_mut()
            .zip(odd.iter_mut())
            .zip(r0.chunks_exact(2))
            .zip(r1.chunks_exact(2))
            .zip(r2.chunks_exact(2))
            .zip(r3.chunks_exact(2))
            .zip(r4.chunks_exact(2))
        {
            *e = (a[0] + f[0]) + 4.0 * (b[0] + d[0]) + 6.0 * c[0];
            *o = (a[1] + f[1]) + 4.0 * (b[1] + d[1]) + 6.0 * c[1];
        }
        let start = (oy + dm) * ds + dm;
        let out = &mut dst.data[start..start + dw];
        for ((((o, &e0), &e1), &e2), (&o0, &o1)) in out
            .iter_mut()
            .zip(&even[..dw])
            .zip(&even[1..dw + 1])
            .zip(&even[2..dw + 2])
            .zip(odd[..dw].iter().zip(&odd[1..dw + 1]))
        {
            *o = ((e0 + e2) + 4.0 * (o0 + o1) + 6.0 * e1) * (1.0 / 256.0);
        }
    }
}

/// `dst(x, y) = mean of src(2x..2x+1, 2y..2y+1)`.
fn box2x2_down(src: &Level, dst: &mut Level) {
    let m = src.margin;
    let (dw, dm, ds) = (dst.width, dst.margin, dst.stride);
    for oy in 0..dst.height {
        let r0 = &src.padded_row(2 * oy + m)[m..m + 2 * dw];
        let r1 = &src.padded_row(2 * oy + 1 + m)[m..m + 2 * dw];
        let start = (oy + dm) * ds + dm;
        let out = &mut dst.data[start..start + dw];
        for ((o, a), b) in out
            .iter_mut()
            .zip(r0.chunks_exact(2))
            .zip(r1.chunks_exact(2))
        {
            *o = 0.25 * ((a[0] + a[1]) + (b[0] + b[1]));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::synth::BlobTexture;
    use crate::track::GrayImage;

    #[test]
    fn level_sizes_and_borders() {
        let img = GrayImage::from_fn(13, 7, |x, y| (x * 10 + y) as u8);
        let mut pyr = Pyramid::new(13, 7, 4, 5, Downsample::Gaussian5).unwrap();
        pyr.build(img.view()).unwrap();
        let sizes: Vec<_> = pyr
            .levels()
            .iter()
            .map(|l| (l.width(), l.height()))
            .collect();
        assert_eq!(sizes, vec![(13, 7), (7, 4), (4, 2), (2, 1)]);
        let l0 = pyr.level(0).unwrap();
        assert_eq!(l0.get(3, 2), Some(32.0));
        assert_eq!(l0.get(-5, -5), Some(0.0));
        assert_eq!(l0.get(17, 2), Some(122.0));
        assert_eq!(l0.get(-6, 0), None);
        assert_eq!(l0.row(6)[12], 126.0);
        assert!(pyr.build(GrayImage::new(12, 7).view()).is_err());
    }

    #[test]
    fn gaussian_preserves_constant_and_linear_ramps() {
        // The symmetric kernel reproduces linear functions exactly: level 1 at (x, y) must be
        // level 0 at (2x, 2y) away from the replicated border.
        let img = GrayImage::from_fn(64, 32, |x, y| (2 * x + y) as u8);
        let mut pyr = Pyramid::new(64, 32, 3, 4, Downsample::Gaussian5).unwrap();
        pyr.build(img.view()).unwrap();
        let l1 = pyr.level(1).unwrap();
        for y in 2..14 {
            for x in 2..30 {
                let want = (4 * x + 2 * y) as f32;
                assert!((l1.get(x, y).unwrap() - want).abs() < 1e-4);
            }
        }
        let q = pyr.to_level([10.0, 6.0], 1);
        assert_eq!(q, [5.0, 3.0]);
        assert_eq!(pyr.from_level(q, 1), [10.0, 6.0]);
    }

    #[test]
    fn box_levels_follow_their_coordinate_map() {
        let img = GrayImage::from_fn(64, 32, |x, y| (2 * x + y) as u8);
        let mut pyr = Pyramid::new(64, 32, 3, 4, Downsample::Box2x2).unwrap();
        pyr.build(img.view()).unwrap();
        for l in 1..3 {
            let lv = pyr.level(l).unwrap();
            for y in 1..lv.height() as isize - 1 {
                for x in 1..lv.width() as isize - 1 {
                    let p0 = pyr.from_level([x as f32, y as f32], l);
                    let want = 2.0 * p0[0] + p0[1];
                    assert!((lv.get(x, y).unwrap() - want).abs() < 1e-3, "l{l} {x} {y}");
                }
            }
        }
    }

    #[test]
    fn bilinear_sample_matches_texture() {
        let tex = BlobTexture::new(3, 80, 60, 10.0);
        let img = tex.render(80, 60, |p| p);
        let mut pyr = Pyramid::new(80, 60, 1, 4, Downsample::Gaussian5).unwrap();
        pyr.build(img.view()).unwrap();
        let l0 = pyr.level(0).unwrap();
        assert_eq!(
            l0.sample(10.0, 20.0),
            Some(f32::from(img.get(10, 20).unwrap()))
        );
        let s = l0.sample(10.5, 20.25).unwrap();
        let truth = tex.value(10.5, 20.25) as f32;
        assert!((s - truth).abs() < 4.0, "{s} vs {truth}");
        assert_eq!(l0.sample(f32::NAN, 1.0), None);
        assert_eq!(l0.sample(-100.0, 1.0), None);
    }
}
