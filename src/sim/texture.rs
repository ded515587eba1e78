//! Wall textures for the rendered hallway: procedural ones with detail at
//! every scale (so Shi-Tomasi corners and KLT find something to hold on to
//! at 1.5 m as at 20 m), and photographs loaded from PNG files, both tiled
//! across the walls and sampled through a mip-map pyramid.
//!
//! # Texture space
//! A texture is one tile of `width x height` texels covering
//! `tile_w_m x tile_h_m` metres; it repeats in both directions (wrap-around
//! addressing). Surface coordinates `(u, v)` are in metres; level `l` of the
//! pyramid has `max(1, width >> l) x max(1, height >> l)` texels over the same
//! tile, so texel `(i, j)` of level `l` has its centre at
//! `u = (i + 0.5) tile_w_m / width_l`. Dimensions are powers of two (so wrap
//! addressing is a bit mask); other sizes are resampled on input.
//!
//! # Filtering
//! A pixel sees a patch of the wall (its footprint), not a point: sampling
//! the finest texels at a point would alias (shimmer from frame to frame at
//! distance, which breaks KLT's brightness constancy). [`Texture::sample`]
//! chooses the pyramid level whose texels are as large as the footprint,
//! `lod = log2(footprint / texel)`, and blends bilinear lookups on the two
//! nearest levels (trilinear, with the blend confined to the middle half
//! between two levels, see [`footprint_filter`]). [`Texture::sample_aniso`]
//! handles oblique views, where the footprint is an ellipse of axes `minor`
//! and `major = minor / cos(incidence)`: it takes `n = round(major / minor)`
//! (capped) taps spread along the major axis at the level of
//! `max(minor, major / n)` (the usual anisotropic scheme of GPUs). Each level
//! is the 2x2 box average of the one below. `log2` is the piecewise-linear
//! `exponent + mantissa - 1`, exact at powers of two, continuous and
//! monotone, so levels blend smoothly.
//!
//! Texels are stored as 8-bit quads (a texel with its right, lower and
//! lower-right neighbours), so a bilinear lookup is one 4-byte load; the
//! filter arithmetic is branch-free so the renderer can run it on eight
//! pixels at once ([`sample_filtered_lanes`]: [`Texture::sample_filtered`]
//! on lane arrays, the same operations in the same order, so bit-identical).
//!
//! # Procedural texture
//! Multi-octave value noise (random lattice values on periods
//! `2, 4, ..., size/2` texels, smoothstep-interpolated, amplitude
//! `~ period^0.2` so fine octaves still carry gradient), overlaid with
//! sharp-edged rectangles and discs at every scale from 2 texels to a quarter
//! of the tile (log-spaced size bands, each covering ~12% of the tile, drawn
//! coarse to fine), each shape keeping half of the underlying noise, then a
//! grain of 2- and 4-texel noise over everything so that no region is smooth
//! when seen up close. Everything wraps, so the tile repeats seamlessly. The
//! result is normalised to mean 128, standard deviation 48, clamped to
//! `[8, 247]` (head-room for sensor noise).
//!
//! Hand-written: a few hundred lines with exactly the properties the
//! simulator needs (tileable, deterministic per seed, power-of-two mip chain,
//! f32 throughout, no allocation per sample).

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Why a texture could not be made or a PNG not read or written.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TextureError {
    /// A file could not be read, decoded or written; names the file.
    #[error("{}: {message}", file.display())]
    File { file: PathBuf, message: String },
    /// Invalid in-memory texture data.
    #[error("invalid texture: {0}")]
    Invalid(String),
}

fn file_error(file: &Path, message: impl Into<String>) -> TextureError {
    TextureError::File {
        file: file.to_path_buf(),
        message: message.into(),
    }
}

/// Physical width of one tile of a photograph, metres (4 m: a 1024-pixel
/// photo then has 4 mm texels, about the footprint of a pixel at 1.5 m).
pub const PHOTO_TILE_WIDTH_M: f64 = 4.0;
/// Largest side accepted from a PNG (larger ones are rejected, not decoded).
pub const MAX_PNG_SIDE: u32 = 16384;
/// Largest side of a texture level 0 (larger inputs are resampled down).
const MAX_SIDE: usize = 4096;
/// Most taps along the major axis in [`Texture::sample_aniso`].
pub const MAX_ANISOTROPY: u32 = 8;

#[derive(Debug, Clone, Copy, PartialEq)]
struct Level {
    w: usize,
    h: usize,
    offset: usize,
    mask_w: i32,
    mask_h: i32,
    /// Blocks of `BLOCK x BLOCK` texels per block row.
    blocks_per_row: usize,
    /// Texels per metre along u and v.
    scale_u: f32,
    scale_v: f32,
}

/// Side of the texel blocks of the storage layout.
const BLOCK: usize = 16;

impl Level {
    fn new(w: usize, h: usize, offset: usize) -> Self {
        Self {
            w,
            h,
            offset,
            mask_w: (w - 1) as i32,
            mask_h: (h - 1) as i32,
            blocks_per_row: w.div_ceil(BLOCK),
            scale_u: 0.0,
            scale_v: 0.0,
        }
    }

    /// Stored entries (whole blocks; levels smaller than a block are padded).
    fn stored_len(&self) -> usize {
        self.blocks_per_row * self.h.div_ceil(BLOCK) * BLOCK * BLOCK
    }

    /// Index of texel `(x, y)` (wrapped) in the blocked layout: 16 x 16
    /// blocks in row-major order, texels row-major inside a block. Walking
    /// the texture in any direction then stays within few pages and cache
    /// lines (a column of a 1024-texel row-major level would touch a new
    /// 4 KiB page per texel).
    #[inline(always)]
    fn index(&self, x: i32, y: i32) -> usize {
        let (x, y) = ((x & self.mask_w) as usize, (y & self.mask_h) as usize);
        let block = (y / BLOCK) * self.blocks_per_row + x / BLOCK;
        self.offset + block * (BLOCK * BLOCK) + (y % BLOCK) * BLOCK + x % BLOCK
    }
}

/// A tiling grey texture with its mip-map pyramid (grey levels 0..255).
///
/// Each level is stored as texel quads: entry `(x, y)` holds the 8-bit
/// texels `(x, y), (x+1, y), (x, y+1), (x+1, y+1)` (wrapped), so a bilinear
/// lookup is one 4-byte load. Levels are built in f32 from the full-precision
/// input and rounded to 8 bits only for storage (+-0.5 grey level).
#[derive(Debug, Clone, PartialEq)]
pub struct Texture {
    levels: Vec<Level>,
    quads: Vec<[u8; 4]>,
    tile_w_m: f64,
    tile_h_m: f64,
    /// `log2` of texels per metre of level 0 along the finer axis.
    log2_scale0: f32,
}

/// Parameters of [`Texture::procedural`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProceduralOptions {
    /// Tile side in texels is `2^size_log2` (clamped to 4..=12).
    pub size_log2: u32,
    /// Texel size in metres.
    pub texel_m: f64,
}

impl Default for ProceduralOptions {
    /// 1024 x 1024 texels of 1 cm: a 10.24 m tile.
    fn default() -> Self {
        Self {
            size_log2: 10,
            texel_m: 0.01,
        }
    }
}

impl Texture {
    /// A texture from row-major grey values (`width * height` of them) with
    /// square texels of `texel_m` metres. Non-power-of-two sizes are
    /// resampled to the nearest power of two (tent filter), keeping the
    /// tile's physical size.
    pub fn from_luma(
        width: usize,
        height: usize,
        texel_m: f64,
        data: &[f32],
    ) -> Result<Self, TextureError> {
        if width == 0 || height == 0 || data.len() != width.saturating_mul(height) {
            return Err(TextureError::Invalid(format!(
                "{} values for a {width} x {height} texture",
                data.len()
            )));
        }
        if !(texel_m.is_finite() && texel_m > 0.0) {
            return Err(TextureError::Invalid(format!(
                "texel size {texel_m} m is not a positive length"
            )));
        }
        if data.iter().any(|v| !v.is_finite()) {
            return Err(TextureError::Invalid("non-finite texel value".into()));
        }
        let tile_w_m = width as f64 * texel_m;
        let tile_h_m = height as f64 * texel_m;
        let (w2, h2) = (nearest_pow2(width), nearest_pow2(height));
        let base = if (w2, h2) == (width, height) {
            data.to_vec()
        } else {
            resample_wrap(data, width, height, w2, h2)
        };
        Ok(Self::from_pow2(base, w2, h2, tile_w_m, tile_h_m))
    }

    /// Loads a photograph (grey, grey+alpha, RGB, RGBA or palette; 8 or 16
    /// bits) as its luma `0.299 R + 0.587 G + 0.114 B`, alpha ignored. The
    /// tile is [`PHOTO_TILE_WIDTH_M`] wide (see [`Texture::with_tile_width_m`]).
    /// Errors name the file.
    pub fn from_png(path: &Path) -> Result<Self, TextureError> {
        let (w, h, luma) = read_png_luma(path)?;
        let texel_m = PHOTO_TILE_WIDTH_M / w as f64;
        Self::from_luma(w, h, texel_m, &luma).map_err(|e| file_error(path, e.to_string()))
    }

    /// Same texture with the tile scaled to `width_m` metres (aspect kept).
    /// Non-positive or non-finite widths leave it unchanged.
    pub fn with_tile_width_m(mut self, width_m: f64) -> Self {
        if width_m.is_finite() && width_m > 0.0 {
            let k = width_m / self.tile_w_m;
            self.tile_w_m = width_m;
            self.tile_h_m *= k;
            self.rescale_levels();
        }
        self
    }

    /// The procedural wall texture for `seed` (see module doc).
    pub fn procedural(seed: u64, opts: &ProceduralOptions) -> Self {
        let n = 1usize << opts.size_log2.clamp(4, 12);
        let texel_m = if opts.texel_m.is_finite() && opts.texel_m > 0.0 {
            opts.texel_m
        } else {
            ProceduralOptions::default().texel_m
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7e57_0000_0000_0001);
        let mut img = vec![0f32; n * n];
        let mut period = n / 2;
        while period >= 2 {
            let amp = (period as f32).powf(0.2);
            add_value_noise(&mut img, n, period, amp, &mut rng);
            period /= 2;
        }
        normalise(&mut img, 0.0, 1.0);
        // Sharp-edged shapes, coarse bands first so fine ones land on top.
        let mut lo = (n / 4).max(4);
        while lo >= 2 {
            let hi = lo * 2;
            let mean_area = (lo * hi) as f64 * 0.8;
            let count = ((0.12 * (n * n) as f64 / mean_area).round() as usize).max(1);
            for _ in 0..count {
                let level: f32 = rng.gen_range(-2.2..2.2);
                let w = rng.gen_range(lo..hi);
                let h = rng.gen_range(lo..hi);
                let x0 = rng.gen_range(0..n);
                let y0 = rng.gen_range(0..n);
                if rng.gen_bool(0.6) {
                    fill_rect(&mut img, n, x0, y0, w, h, level);
                } else {
                    let r = 0.5 * w as f32;
                    let cx = x0 as f32 + rng.gen_range(0.0..1.0);
                    let cy = y0 as f32 + rng.gen_range(0.0..1.0);
                    fill_disc(&mut img, n, cx, cy, r, level);
                }
            }
            lo /= 2;
        }
        // Grain over everything, so no shape interior is smooth up close.
        normalise(&mut img, 0.0, 1.0);
        for (period, amp) in [(2, 0.3), (4, 0.25)] {
            add_value_noise(&mut img, n, period, amp, &mut rng);
        }
        normalise(&mut img, 128.0, 48.0);
        for v in &mut img {
            *v = v.clamp(8.0, 247.0);
        }
        let side_m = n as f64 * texel_m;
        Self::from_pow2(img, n, n, side_m, side_m)
    }

    fn from_pow2(base: Vec<f32>, w: usize, h: usize, tile_w_m: f64, tile_h_m: f64) -> Self {
        let mut levels = Vec::new();
        let mut quads = Vec::with_capacity(w * h + w * h / 3 + 8);
        let (mut lw, mut lh) = (w, h);
        let mut cur = base;
        loop {
            let level = Level::new(lw, lh, quads.len());
            levels.push(level);
            quads.resize(quads.len() + level.stored_len(), [0u8; 4]);
            let q8 = |v: f32| (v + 0.5).clamp(0.0, 255.0) as u8;
            for y in 0..lh {
                let y1 = (y + 1) & (lh - 1);
                for x in 0..lw {
                    let x1 = (x + 1) & (lw - 1);
                    quads[level.index(x as i32, y as i32)] = [
                        q8(cur[y * lw + x]),
                        q8(cur[y * lw + x1]),
                        q8(cur[y1 * lw + x]),
                        q8(cur[y1 * lw + x1]),
                    ];
                }
            }
            if lw == 1 && lh == 1 {
                break;
            }
            let (nw, nh) = ((lw / 2).max(1), (lh / 2).max(1));
            let mut next = Vec::with_capacity(nw * nh);
            for y in 0..nh {
                for x in 0..nw {
                    let (x0, x1) = ((2 * x) & (lw - 1), (2 * x + 1) & (lw - 1));
                    let (y0, y1) = ((2 * y) & (lh - 1), (2 * y + 1) & (lh - 1));
                    let at = |xx: usize, yy: usize| cur[yy * lw + xx];
                    next.push(0.25 * (at(x0, y0) + at(x1, y0) + at(x0, y1) + at(x1, y1)));
                }
            }
            cur = next;
            lw = nw;
            lh = nh;
        }
        let mut t = Self {
            levels,
            quads,
            tile_w_m,
            tile_h_m,
            log2_scale0: 0.0,
        };
        t.rescale_levels();
        t
    }

    fn rescale_levels(&mut self) {
        for l in &mut self.levels {
            l.scale_u = (l.w as f64 / self.tile_w_m) as f32;
            l.scale_v = (l.h as f64 / self.tile_h_m) as f32;
        }
        let l0 = self.levels[0];
        self.log2_scale0 = l0.scale_u.max(l0.scale_v).log2();
    }

    /// Level-0 width and height in texels.
    pub fn size(&self) -> (usize, usize) {
        (self.levels[0].w, self.levels[0].h)
    }

    /// Physical size of one tile, metres.
    pub fn tile_size_m(&self) -> (f64, f64) {
        (self.tile_w_m, self.tile_h_m)
    }

    /// Number of pyramid levels.
    pub fn level_count(&self) -> usize {
        self.levels.len()
    }

    /// Texel `(x, y)` of `level` (wrapped); 0 for a level that does not exist.
    pub fn texel(&self, level: usize, x: i64, y: i64) -> f32 {
        match self.levels.get(level) {
            Some(l) => {
                let xi = x.rem_euclid(l.w as i64) as usize;
                let yi = y.rem_euclid(l.h as i64) as usize;
                f32::from(self.quads[l.index(xi as i32, yi as i32)][0])
            }
            None => 0.0,
        }
    }

    /// Trilinear sample at surface point `(u_m, v_m)` for a footprint of
    /// `footprint_m` metres.
    #[inline]
    pub fn sample(&self, u_m: f32, v_m: f32, footprint_m: f32) -> f32 {
        self.sample_aniso(u_m, v_m, footprint_m, footprint_m, 0.0, 0.0, 1)
    }

    /// Anisotropic sample: footprint ellipse with axes `minor_m <= major_m`,
    /// the major one along `(dir_u, dir_v)` (any length; zero means
    /// isotropic); at most `max_taps` (<= [`MAX_ANISOTROPY`]) trilinear
    /// taps. See [`footprint_filter`] for the exact rule.
    #[inline]
    #[allow(clippy::too_many_arguments)]
    pub fn sample_aniso(
        &self,
        u_m: f32,
        v_m: f32,
        minor_m: f32,
        major_m: f32,
        dir_u: f32,
        dir_v: f32,
        max_taps: u32,
    ) -> f32 {
        let cap = max_taps.clamp(1, MAX_ANISOTROPY) as f32;
        let f = footprint_filter(
            minor_m,
            major_m,
            dir_u,
            dir_v,
            cap,
            self.log2_scale0,
            self.top_level() as f32,
        );
        self.sample_filtered(u_m, v_m, &f)
    }

    /// `log2` of texels per metre of level 0 (finer axis).
    pub fn log2_texels_per_m(&self) -> f32 {
        self.log2_scale0
    }

    /// Index of the coarsest level (1 x 1 texel).
    pub fn top_level(&self) -> usize {
        self.levels.len() - 1
    }

    /// Filtered lookup with a filter from [`footprint_filter`] (computed
    /// with this texture's [`log2_texels_per_m`](Self::log2_texels_per_m)
    /// and [`top_level`](Self::top_level)).
    #[inline(always)]
    pub fn sample_filtered(&self, u_m: f32, v_m: f32, f: &FootprintFilter) -> f32 {
        // Negative or NaN levels become huge indices and miss.
        let level = round_i32(f.level) as usize;
        let Some(l0) = self.levels.get(level) else {
            return 0.0;
        };
        let l1 = self.levels.get(level + 1).unwrap_or(l0);
        let blend = f.frac > 0.0;
        let taps = (round_i32(f.taps) as u32).clamp(1, MAX_ANISOTROPY);
        if taps == 1 {
            let a = self.bilinear(l0, u_m, v_m);
            return if blend {
                a + f.frac * (self.bilinear(l1, u_m, v_m) - a)
            } else {
                a
            };
        }
        let n = taps as f32;
        let k0 = 0.5 * (1.0 - n);
        let (mut u, mut v) = (u_m + k0 * f.step_u, v_m + k0 * f.step_v);
        let (mut a, mut b) = (0.0, 0.0);
        for _ in 0..taps {
            a += self.bilinear(l0, u, v);
            if blend {
                b += self.bilinear(l1, u, v);
            }
            u += f.step_u;
            v += f.step_v;
        }
        if blend {
            (a + f.frac * (b - a)) / n
        } else {
            a / n
        }
    }

    /// Bilinear lookup on one level at `(u, v)` metres. The texel-centre
    /// coordinate is `x = u * scale - 1/2`; adding `1.5 * 2^23 - 1` to
    /// `u * scale` rounds `x - 1/2` to an integer `i` with `i <= x <= i + 1`
    /// (see [`round_i32`]), giving the texel index and, exactly, its float.
    #[inline(always)]
    fn bilinear(&self, l: &Level, u: f32, v: f32) -> f32 {
        const MAGIC: f32 = 12_582_912.0;
        let (tx, ty) = (u * l.scale_u, v * l.scale_v);
        let (xr, yr) = (tx + (MAGIC - 1.0), ty + (MAGIC - 1.0));
        let xi = (xr.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
        let yi = (yr.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
        let fx = (tx - 0.5) - (xr - MAGIC);
        let fy = (ty - 0.5) - (yr - MAGIC);
        let Some(q) = self.quads.get(l.index(xi, yi)) else {
            return 0.0;
        };
        let [a, b, c, d] = q.map(f32::from);
        let top = a + fx * (b - a);
        let bot = c + fx * (d - c);
        top + fy * (bot - top)
    }
}

/// Pixels per call of [`sample_filtered_lanes`].
pub const SAMPLE_LANES: usize = 8;

/// Per-lane parameters of one pyramid level (structure of arrays, so the
/// texel addressing runs on lane arrays).
#[derive(Debug, Clone, Copy, Default)]
struct LevelLanes {
    scale_u: [f32; SAMPLE_LANES],
    scale_v: [f32; SAMPLE_LANES],
    mask_w: [i32; SAMPLE_LANES],
    mask_h: [i32; SAMPLE_LANES],
    blocks_per_row: [u32; SAMPLE_LANES],
    offset: [u32; SAMPLE_LANES],
}

impl LevelLanes {
    #[inline(always)]
    fn splat(l: &Level) -> Self {
        Self {
            scale_u: [l.scale_u; SAMPLE_LANES],
            scale_v: [l.scale_v; SAMPLE_LANES],
            mask_w: [l.mask_w; SAMPLE_LANES],
            mask_h: [l.mask_h; SAMPLE_LANES],
            blocks_per_row: [l.blocks_per_row as u32; SAMPLE_LANES],
            offset: [l.offset as u32; SAMPLE_LANES],
        }
    }

    #[inline(always)]
    fn set(&mut self, j: usize, l: &Level) {
        self.scale_u[j] = l.scale_u;
        self.scale_v[j] = l.scale_v;
        self.mask_w[j] = l.mask_w;
        self.mask_h[j] = l.mask_h;
        self.blocks_per_row[j] = l.blocks_per_row as u32;
        self.offset[j] = l.offset as u32;
    }
}

/// [`Texture::sample_filtered`] on [`SAMPLE_LANES`] pixels at once, each
/// with its own texture and filter. The arithmetic is the same, in the same
/// order, so the results are bit-identical; but the texel addressing
/// ([`Level::index`]), the bilinear weights and the blends run on lane
/// arrays (vectorised), and only the 4-byte quad loads are per lane. Every
/// lane takes as many taps as the lane with the most, the extra ones
/// masked out of its sums; the next level is looked up only if some lane
/// blends.
#[inline(always)]
pub fn sample_filtered_lanes(
    tex: &[&Texture; SAMPLE_LANES],
    u_m: &[f32; SAMPLE_LANES],
    v_m: &[f32; SAMPLE_LANES],
    f: &[FootprintFilter; SAMPLE_LANES],
) -> [f32; SAMPLE_LANES] {
    const L: usize = SAMPLE_LANES;
    let mut p0 = LevelLanes::default();
    let mut p1 = LevelLanes::default();
    let mut ok = [false; L];
    let mut quads: [&[[u8; 4]]; L] = [&[]; L];
    // Negative or NaN levels become huge indices and miss (sample 0).
    let level: [usize; L] = std::array::from_fn(|j| round_i32(f[j].level) as usize);
    let taps: [u32; L] =
        std::array::from_fn(|j| (round_i32(f[j].taps) as u32).clamp(1, MAX_ANISOTROPY));
    // Usually all lanes see the same face at the same level: one lookup.
    let uniform = (1..L).all(|j| std::ptr::eq(tex[j], tex[0]) && level[j] == level[0]);
    if uniform {
        let t = tex[0];
        quads = [&t.quads; L];
        if let Some(l0) = t.levels.get(level[0]) {
            ok = [true; L];
            p0 = LevelLanes::splat(l0);
            p1 = LevelLanes::splat(t.levels.get(level[0] + 1).unwrap_or(l0));
        } else {
            return [0.0; L];
        }
    } else {
        for j in 0..L {
            let t = tex[j];
            quads[j] = &t.quads;
            let (l0, l1) = match t.levels.get(level[j]) {
                Some(l0) => {
                    ok[j] = true;
                    (l0, t.levels.get(level[j] + 1).unwrap_or(l0))
                }
                None => (&t.levels[0], &t.levels[0]),
            };
            p0.set(j, l0);
            p1.set(j, l1);
        }
    }
    let blend: [bool; L] = std::array::from_fn(|j| f[j].frac > 0.0);
    let any_blend = blend.iter().any(|&b| b);
    let most = taps.iter().copied().max().unwrap_or(1);
    let mut n = [0f32; L];
    let mut u = [0f32; L];
    let mut v = [0f32; L];
    for j in 0..L {
        n[j] = taps[j] as f32;
        let k0 = 0.5 * (1.0 - n[j]);
        // One tap: at the centre itself (as the scalar path).
        let single = taps[j] == 1;
        u[j] = if single {
            u_m[j]
        } else {
            u_m[j] + k0 * f[j].step_u
        };
        v[j] = if single {
            v_m[j]
        } else {
            v_m[j] + k0 * f[j].step_v
        };
    }
    let (mut a, mut b) = ([0f32; L], [0f32; L]);
    for tap in 0..most {
        let s0 = bilinear_lanes(&quads, &p0, &u, &v);
        for j in 0..L {
            a[j] = if tap < taps[j] { a[j] + s0[j] } else { a[j] };
        }
        if any_blend {
            let s1 = bilinear_lanes(&quads, &p1, &u, &v);
            for j in 0..L {
                b[j] = if tap < taps[j] { b[j] + s1[j] } else { b[j] };
            }
        }
        for j in 0..L {
            u[j] += f[j].step_u;
            v[j] += f[j].step_v;
        }
    }
    let mut out = [0f32; L];
    for j in 0..L {
        let r = if blend[j] {
            a[j] + f[j].frac * (b[j] - a[j])
        } else {
            a[j]
        };
        // x / 1 is exactly x, so one tap needs no special case.
        out[j] = if ok[j] { r / n[j] } else { 0.0 };
    }
    out
}

/// [`Texture::bilinear`] on lane arrays: the same rounding and weights;
/// [`Level::index`] with the lanes' level parameters.
#[inline(always)]
fn bilinear_lanes(
    quads: &[&[[u8; 4]]; SAMPLE_LANES],
    p: &LevelLanes,
    u: &[f32; SAMPLE_LANES],
    v: &[f32; SAMPLE_LANES],
) -> [f32; SAMPLE_LANES] {
    const L: usize = SAMPLE_LANES;
    const MAGIC: f32 = 12_582_912.0;
    let b = BLOCK as u32;
    let mut idx = [0u32; L];
    let mut fx = [0f32; L];
    let mut fy = [0f32; L];
    for j in 0..L {
        let (tx, ty) = (u[j] * p.scale_u[j], v[j] * p.scale_v[j]);
        let (xr, yr) = (tx + (MAGIC - 1.0), ty + (MAGIC - 1.0));
        let xi = (xr.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
        let yi = (yr.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
        fx[j] = (tx - 0.5) - (xr - MAGIC);
        fy[j] = (ty - 0.5) - (yr - MAGIC);
        let (x, y) = ((xi & p.mask_w[j]) as u32, (yi & p.mask_h[j]) as u32);
        let block = (y / b) * p.blocks_per_row[j] + x / b;
        idx[j] = p.offset[j] + block * (b * b) + (y % b) * b + x % b;
    }
    let mut q = [0u32; L];
    for j in 0..L {
        q[j] = quads[j]
            .get(idx[j] as usize)
            .map_or(0, |t| u32::from_le_bytes(*t));
    }
    let mut out = [0f32; L];
    for j in 0..L {
        // Bytes < 256: the signed conversion is exact (and vectorises).
        let a = (q[j] & 0xff) as i32 as f32;
        let bb = ((q[j] >> 8) & 0xff) as i32 as f32;
        let c = ((q[j] >> 16) & 0xff) as i32 as f32;
        let d = (q[j] >> 24) as i32 as f32;
        let top = a + fx[j] * (bb - a);
        let bot = c + fx[j] * (d - c);
        out[j] = top + fy[j] * (bot - top);
    }
    out
}

/// How one pixel's footprint is filtered: mip level (an integer, as f32),
/// blend weight towards the next level, number of taps and the step
/// between them (metres, along the major axis).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FootprintFilter {
    pub level: f32,
    pub frac: f32,
    pub taps: f32,
    pub step_u: f32,
    pub step_v: f32,
}

/// The filter for a footprint ellipse with axes `minor <= major` (metres),
/// the major one along `(dir_u, dir_v)`, on a texture with `log2_scale`
/// (`log2` texels per metre) and levels `0..=top`, with at most `cap` taps:
/// ```text
/// taps  = clamp(round(major / minor), 1, cap)    (1 if dir is ~0)
/// step  = major / taps,  lod = log2(max(step, minor)) + log2_scale
/// level = floor(lod), frac = clamp(2 (lod - level - 1/4), 0, 1)
/// ```
/// (level + 1 when `frac` reaches 1): levels are blended only in the middle
/// half between two levels, which is continuous and takes one bilinear
/// lookup per tap for the other half of the footprints. Footprints less than
/// 1.5 times longer than wide take one tap at the major axis' level (a
/// little blur rather than aliasing). Branch-free (selects only), so a loop
/// over pixels calling it vectorises; NaN input gives level 0, one tap.
#[inline(always)]
pub fn footprint_filter(
    minor: f32,
    major: f32,
    dir_u: f32,
    dir_v: f32,
    cap: f32,
    log2_scale: f32,
    top: f32,
) -> FootprintFilter {
    // Non-finite or huge footprints are taken as 1 km (NaN -> 1 km).
    let minor = if minor < 1e3 { minor } else { 1e3 };
    let major = if major < 1e3 { major } else { 1e3 };
    let len2 = dir_u * dir_u + dir_v * dir_v;
    let ratio = major / minor;
    let r = if ratio < cap { ratio } else { cap }; // NaN -> cap
    let taps = round_f32(r);
    let taps = if taps > 1.0 && len2 > 1e-12 {
        taps
    } else {
        1.0
    };
    let step = major / taps;
    let fp = if step > minor { step } else { minor };
    let fp = if fp > 1e-30 { fp } else { 1e-30 }; // NaN -> 1e-30
    let lod = fast_log2(fp) + log2_scale;
    let lod = if lod > 0.0 { lod } else { 0.0 };
    let lod = if lod < top { lod } else { top };
    let level = round_f32(lod - 0.5);
    let level = if level > 0.0 { level } else { 0.0 };
    let frac = (lod - level - 0.25) * 2.0;
    let frac = if frac > 0.0 { frac } else { 0.0 };
    let up = frac >= 1.0;
    let inv_len = if len2 > 1e-12 { 1.0 / len2.sqrt() } else { 0.0 };
    let s = step * inv_len;
    FootprintFilter {
        level: if up { level + 1.0 } else { level },
        frac: if up { 0.0 } else { frac },
        taps,
        step_u: dir_u * s,
        step_v: dir_v * s,
    }
}

/// Round to nearest (ties to even) for `|x| < 2^22`, as a float.
#[inline(always)]
fn round_f32(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0;
    (x + MAGIC) - MAGIC
}

/// Round to nearest (ties to even) for `|x| < 2^22` through the float adder:
/// adding `1.5 * 2^23` leaves the integer in the low mantissa bits. Rust's
/// `as i32` saturates and checks for NaN, which costs several instructions
/// in the innermost loop. Out-of-range or NaN input gives an arbitrary
/// integer (callers mask or clamp it), never a panic.
#[inline(always)]
pub(crate) fn round_i32(x: f32) -> i32 {
    const MAGIC: f32 = 12_582_912.0;
    ((x + MAGIC).to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32)
}

/// Piecewise-linear `log2` of a positive normal `x`: exponent plus
/// mantissa - 1 (error <= 0.086, exact at powers of two, monotone,
/// continuous). Bit operations only (vectorises); callers clamp `x` to
/// `>= 1e-30` first.
#[inline(always)]
fn fast_log2(x: f32) -> f32 {
    let bits = x.to_bits();
    let exp = ((bits >> 23) & 0xff) as i32 - 127;
    let mant = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000); // in [1, 2)
    exp as f32 + mant - 1.0
}

fn nearest_pow2(n: usize) -> usize {
    let n = n.clamp(1, MAX_SIDE);
    let up = n.next_power_of_two();
    let down = (up / 2).max(1);
    // Nearest in log scale: n^2 >= up * down picks `up`.
    if n * n >= up * down {
        up.min(MAX_SIDE)
    } else {
        down
    }
}

/// Resamples a wrapping image to `nw x nh` with a separable tent filter of
/// radius `max(1, scale)` source texels (area-like when shrinking, bilinear
/// when enlarging).
fn resample_wrap(src: &[f32], w: usize, h: usize, nw: usize, nh: usize) -> Vec<f32> {
    let mut rows = vec![0f32; nw * h];
    let mut line = vec![0f32; w.max(h)];
    let mut out_line = vec![0f32; nw.max(nh)];
    for y in 0..h {
        line[..w].copy_from_slice(&src[y * w..(y + 1) * w]);
        resample_line(&line[..w], &mut out_line[..nw]);
        rows[y * nw..(y + 1) * nw].copy_from_slice(&out_line[..nw]);
    }
    let mut out = vec![0f32; nw * nh];
    for x in 0..nw {
        for y in 0..h {
            line[y] = rows[y * nw + x];
        }
        resample_line(&line[..h], &mut out_line[..nh]);
        for y in 0..nh {
            out[y * nw + x] = out_line[y];
        }
    }
    out
}

fn resample_line(src: &[f32], dst: &mut [f32]) {
    let (n, m) = (src.len() as i64, dst.len());
    let scale = n as f64 / m as f64;
    let radius = scale.max(1.0);
    for (i, d) in dst.iter_mut().enumerate() {
        let c = (i as f64 + 0.5) * scale - 0.5;
        let lo = (c - radius).floor() as i64 + 1;
        let hi = (c + radius).ceil() as i64 - 1;
        let (mut acc, mut wsum) = (0.0f64, 0.0f64);
        for j in lo..=hi {
            let wgt = 1.0 - (j as f64 - c).abs() / radius;
            if wgt > 0.0 {
                acc += wgt * f64::from(src[j.rem_euclid(n) as usize]);
                wsum += wgt;
            }
        }
        *d = if wsum > 0.0 {
            (acc / wsum) as f32
        } else {
            src[(c.round() as i64).rem_euclid(n) as usize]
        };
    }
}

fn smoothstep(t: f32) -> f32 {
    t * t * (3.0 - 2.0 * t)
}

/// Adds wrapping value noise of lattice `period` texels and amplitude `amp`
/// to the `n x n` image (`n` and `period` powers of two: the wrap and the
/// lattice cell are bit masks and shifts, not divisions).
fn add_value_noise(img: &mut [f32], n: usize, period: usize, amp: f32, rng: &mut ChaCha8Rng) {
    let g = n / period;
    let shift = period.trailing_zeros();
    let lattice: Vec<f32> = (0..g * g).map(|_| rng.gen_range(-1.0..1.0)).collect();
    // Interpolate each lattice row along x, then blend rows along y.
    let mut rows = vec![0f32; g * n];
    let weights: Vec<f32> = (0..period)
        .map(|k| smoothstep(k as f32 / period as f32))
        .collect();
    for gy in 0..g {
        for x in 0..n {
            let (gx, k) = (x >> shift, x & (period - 1));
            let a = lattice[gy * g + gx];
            let b = lattice[gy * g + ((gx + 1) & (g - 1))];
            rows[gy * n + x] = a + weights[k] * (b - a);
        }
    }
    for y in 0..n {
        let (gy, k) = (y >> shift, y & (period - 1));
        let (r0, r1) = (gy * n, ((gy + 1) & (g - 1)) * n);
        let wy = weights[k];
        let out = &mut img[y * n..(y + 1) * n];
        for (x, o) in out.iter_mut().enumerate() {
            let a = rows[r0 + x];
            *o += amp * (a + wy * (rows[r1 + x] - a));
        }
    }
}

fn normalise(img: &mut [f32], mean: f32, std: f32) {
    let n = img.len().max(1) as f64;
    let m = img.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
    let var = img.iter().map(|&v| (f64::from(v) - m).powi(2)).sum::<f64>() / n;
    let k = if var > 0.0 {
        f64::from(std) / var.sqrt()
    } else {
        0.0
    };
    for v in img.iter_mut() {
        *v = (f64::from(mean) + k * (f64::from(*v) - m)) as f32;
    }
}

/// Shapes keep this fraction of what lies under them.
const SHAPE_KEEP: f32 = 0.5;

/// Rectangle on the wrapping `n x n` image (`n` a power of two).
fn fill_rect(img: &mut [f32], n: usize, x0: usize, y0: usize, w: usize, h: usize, level: f32) {
    for y in y0..y0 + h {
        let row = (y & (n - 1)) * n;
        for x in x0..x0 + w {
            let p = &mut img[row + (x & (n - 1))];
            *p = level + SHAPE_KEEP * *p;
        }
    }
}

/// Disc with a one-texel anti-aliased rim (`n` a power of two, as in
/// [`fill_rect`]).
fn fill_disc(img: &mut [f32], n: usize, cx: f32, cy: f32, r: f32, level: f32) {
    let ext = (r + 1.0).ceil() as i64;
    let (ix, iy) = (cx.floor() as i64, cy.floor() as i64);
    let ni = n as i64;
    for y in iy - ext..=iy + ext {
        for x in ix - ext..=ix + ext {
            let dx = x as f32 + 0.5 - cx;
            let dy = y as f32 + 0.5 - cy;
            let cover = (r + 0.5 - (dx * dx + dy * dy).sqrt()).clamp(0.0, 1.0);
            if cover > 0.0 {
                let idx = ((y & (ni - 1)) * ni + (x & (ni - 1))) as usize;
                let p = &mut img[idx];
                let painted = level + SHAPE_KEEP * *p;
                *p += cover * (painted - *p);
            }
        }
    }
}

/// Reads a PNG as luma in grey levels 0..255 (16-bit files keep their
/// precision). Returns `(width, height, values)`.
pub fn read_png_luma(path: &Path) -> Result<(usize, usize, Vec<f32>), TextureError> {
    let file = File::open(path).map_err(|e| file_error(path, format!("cannot open: {e}")))?;
    let mut decoder = png::Decoder::new(std::io::BufReader::new(file));
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder
        .read_info()
        .map_err(|e| file_error(path, format!("not a readable PNG: {e}")))?;
    let (w, h) = {
        let info = reader.info();
        (info.width, info.height)
    };
    if w == 0 || h == 0 || w > MAX_PNG_SIDE || h > MAX_PNG_SIDE {
        return Err(file_error(
            path,
            format!("image is {w} x {h}; expected sides between 1 and {MAX_PNG_SIDE}"),
        ));
    }
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let out = reader
        .next_frame(&mut buf)
        .map_err(|e| file_error(path, format!("corrupt PNG data: {e}")))?;
    let channels = match out.color_type {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => {
            return Err(file_error(path, "palette was not expanded"));
        }
    };
    let wide = out.bit_depth == png::BitDepth::Sixteen;
    let bytes = if wide { 2 } else { 1 };
    let (w, h) = (out.width as usize, out.height as usize);
    let line = out.line_size;
    if line < w * channels * bytes || buf.len() < line * h {
        return Err(file_error(path, "unexpected PNG row layout"));
    }
    let sample = |row: &[u8], i: usize| -> f32 {
        if wide {
            f32::from(u16::from_be_bytes([row[2 * i], row[2 * i + 1]])) / 257.0
        } else {
            f32::from(row[i])
        }
    };
    let mut luma = Vec::with_capacity(w * h);
    for y in 0..h {
        let row = &buf[y * line..(y + 1) * line];
        for x in 0..w {
            let i = x * channels;
            let v = if channels >= 3 {
                0.299 * sample(row, i) + 0.587 * sample(row, i + 1) + 0.114 * sample(row, i + 2)
            } else {
                sample(row, i)
            };
            luma.push(v);
        }
    }
    Ok((w, h, luma))
}

/// Writes a mono8 image (row-major, `width * height` bytes) as a grey PNG.
pub fn write_png_mono8(
    path: &Path,
    width: u32,
    height: u32,
    pixels: &[u8],
) -> Result<(), TextureError> {
    if pixels.len() != width as usize * height as usize || width == 0 || height == 0 {
        return Err(file_error(
            path,
            format!("{} bytes for a {width} x {height} image", pixels.len()),
        ));
    }
    let file = File::create(path).map_err(|e| file_error(path, format!("cannot create: {e}")))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), width, height);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc
        .write_header()
        .map_err(|e| file_error(path, format!("cannot write: {e}")))?;
    writer
        .write_image_data(pixels)
        .map_err(|e| file_error(path, format!("cannot write: {e}")))?;
    writer
        .finish()
        .map_err(|e| file_error(path, format!("cannot write: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_path(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("spherevo-texture-{}-{name}", std::process::id()))
    }

    fn write_png(path: &Path, w: u32, h: u32, color: png::ColorType, data: &[u8]) {
        let file = File::create(path).unwrap();
        let mut enc = png::Encoder::new(BufWriter::new(file), w, h);
        enc.set_color(color);
        enc.set_depth(png::BitDepth::Eight);
        let mut wr = enc.write_header().unwrap();
        wr.write_image_data(data).unwrap();
        wr.finish().unwrap();
    }

    #[test]
    fn fast_log2_and_floor() {
        for &x in &[1.0f32, 2.0, 0.5, 1024.0, 1.0 / 64.0] {
            assert_eq!(fast_log2(x), x.log2());
        }
        assert_eq!(round_f32(2.5), 2.0);
        assert_eq!(round_f32(-1.6), -2.0);
        let mut prev = fast_log2(1e-3);
        for k in 1..2000 {
            let x = 1e-3 * 1.01f32.powi(k);
            let v = fast_log2(x);
            assert!(v >= prev && (v - x.log2()).abs() < 0.09, "{x}");
            prev = v;
        }
        for &x in &[
            -2.5f32, -2.0, -0.1, 0.0, 0.3, 0.5, 1.0, 7.0, 7.9, 1999.99, -3000.2,
        ] {
            assert_eq!(round_i32(x), x.round_ties_even() as i32);
        }
        let _ = round_i32(f32::NAN); // arbitrary, no panic
    }

    #[test]
    fn bilinear_hits_texel_centres_and_wraps() {
        let data: Vec<f32> = (0..16).map(|i| i as f32 * 10.0).collect();
        let t = Texture::from_luma(4, 4, 0.5, &data).unwrap();
        assert_eq!(t.size(), (4, 4));
        assert_eq!(t.level_count(), 3);
        // Texel (1, 2) centre at u = 0.75 m, v = 1.25 m.
        assert!((t.sample(0.75, 1.25, 1e-4) - 90.0).abs() < 1e-4);
        // Halfway between texels (1,2) and (2,2).
        assert!((t.sample(1.0, 1.25, 1e-4) - 95.0).abs() < 1e-4);
        // One tile over: same value.
        assert!((t.sample(0.75 + 2.0, 1.25 - 4.0, 1e-4) - 90.0).abs() < 1e-3);
        // Footprint of the whole tile: the mean.
        let mean = data.iter().sum::<f32>() / 16.0;
        assert!((t.sample(0.3, 0.7, 2.0) - mean).abs() < 1e-3);
        assert!((t.texel(2, 5, -3) - mean).abs() < 1e-3);
        // Degenerate footprints do not panic.
        for fp in [0.0, -1.0, f32::NAN, f32::INFINITY] {
            assert!(t.sample(0.75, 1.25, fp).is_finite());
            assert!(t.sample_aniso(0.75, 1.25, fp, fp, 1.0, 0.0, 4).is_finite());
        }
    }

    #[test]
    fn anisotropic_sampling_averages_along_the_major_axis() {
        // Stripes along u (period 2 texels): a footprint long in u averages them out,
        // a footprint long in v does not.
        let n = 64;
        let data: Vec<f32> = (0..n * n)
            .map(|i| if (i % n) % 2 == 0 { 0.0 } else { 200.0 })
            .collect();
        let t = Texture::from_luma(n, n, 0.01, &data).unwrap();
        let along_u = t.sample_aniso(0.115, 0.2, 0.002, 0.08, 1.0, 0.0, 8);
        assert!((along_u - 100.0).abs() < 15.0, "{along_u}");
        // At a bright texel's centre (texel 11), the v-long footprint stays bright.
        let along_v = t.sample_aniso(0.115, 0.2, 0.002, 0.08, 0.0, 1.0, 8);
        assert!(along_v > 180.0, "{along_v}");
    }

    #[test]
    fn lane_sampling_is_bit_identical_to_the_scalar_path() {
        let opts = ProceduralOptions {
            size_log2: 6,
            texel_m: 0.05,
        };
        let a = Texture::procedural(1, &opts);
        let data: Vec<f32> = (0..32 * 16).map(|i| (i * 37 % 251) as f32).collect();
        let b = Texture::from_luma(32, 16, 0.1, &data).unwrap();
        let same = |x: f32, y: f32| x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan());
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (mut blended, mut multi) = (0, 0);
        for round in 0..3000 {
            // Even rounds: one texture, one footprint size (the one-level path).
            let uniform = round % 2 == 0;
            let tex: [&Texture; SAMPLE_LANES] =
                std::array::from_fn(|j| if uniform || j % 3 != 0 { &a } else { &b });
            let minor0: f32 = 10f32.powf(rng.gen_range(-4.0..0.5));
            let ratio0: f32 = rng.gen_range(1.0..12.0);
            let cap = if round % 3 == 0 { 8.0 } else { 4.0 };
            let mut u = [0f32; SAMPLE_LANES];
            let mut v = [0f32; SAMPLE_LANES];
            let mut f = [FootprintFilter::default(); SAMPLE_LANES];
            for j in 0..SAMPLE_LANES {
                u[j] = rng.gen_range(-20.0..20.0);
                v[j] = rng.gen_range(-20.0..20.0);
                let (minor, ratio) = if uniform {
                    (minor0, ratio0)
                } else {
                    (
                        10f32.powf(rng.gen_range(-4.0..0.5)),
                        rng.gen_range(1.0..12.0),
                    )
                };
                let (du, dv) = (rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0));
                let t = tex[j];
                f[j] = footprint_filter(
                    minor,
                    minor * ratio,
                    du,
                    dv,
                    cap,
                    t.log2_texels_per_m(),
                    t.top_level() as f32,
                );
            }
            if round % 7 == 1 {
                f[3].level = -1.0; // misses: 0
                f[5].level = 99.0;
            }
            let lanes = sample_filtered_lanes(&tex, &u, &v, &f);
            for j in 0..SAMPLE_LANES {
                let scalar = tex[j].sample_filtered(u[j], v[j], &f[j]);
                assert!(
                    same(lanes[j], scalar),
                    "round {round} lane {j}: {} vs {scalar}",
                    lanes[j]
                );
                blended += usize::from(f[j].frac > 0.0);
                multi += usize::from(f[j].taps > 1.0);
            }
        }
        // Both filter branches were exercised.
        assert!(blended > 1000 && multi > 1000, "{blended} {multi}");
    }

    #[test]
    fn non_power_of_two_is_resampled_keeping_size() {
        let data = vec![50.0f32; 100 * 60];
        let t = Texture::from_luma(100, 60, 0.02, &data).unwrap();
        assert_eq!(t.size(), (128, 64));
        let (w, h) = t.tile_size_m();
        assert!((w - 2.0).abs() < 1e-12 && (h - 1.2).abs() < 1e-12);
        assert!((t.sample(0.33, 0.91, 0.001) - 50.0).abs() < 1e-3);
        let t = t.with_tile_width_m(4.0);
        assert!((t.tile_size_m().1 - 2.4).abs() < 1e-12);
        assert!(Texture::from_luma(3, 3, 0.1, &[1.0; 8]).is_err());
        assert!(Texture::from_luma(2, 2, 0.0, &[1.0; 4]).is_err());
        assert!(Texture::from_luma(2, 2, 0.1, &[1.0, f32::NAN, 1.0, 1.0]).is_err());
    }

    #[test]
    fn procedural_is_deterministic_textured_and_tileable() {
        let opts = ProceduralOptions {
            size_log2: 8,
            texel_m: 0.02,
        };
        let a = Texture::procedural(3, &opts);
        let b = Texture::procedural(3, &opts);
        let c = Texture::procedural(4, &opts);
        assert_eq!(a, b);
        assert_ne!(a, c);
        let n = 256i64;
        let (mut sum, mut sum2, mut grad) = (0.0f64, 0.0f64, 0.0f64);
        let mut seam = 0.0f64;
        for y in 0..n {
            for x in 0..n {
                let v = f64::from(a.texel(0, x, y));
                sum += v;
                sum2 += v * v;
                grad += (v - f64::from(a.texel(0, x + 1, y))).abs();
                if x == n - 1 {
                    seam += (v - f64::from(a.texel(0, x + 1, y))).abs();
                }
            }
        }
        let cnt = (n * n) as f64;
        let mean = sum / cnt;
        let std = (sum2 / cnt - mean * mean).sqrt();
        assert!((mean - 128.0).abs() < 3.0 && std > 35.0, "{mean} {std}");
        // Texel-to-texel detail, and the wrap seam is no stronger than the rest.
        let mean_grad = grad / cnt;
        assert!(mean_grad > 6.0, "{mean_grad}");
        assert!(seam / n as f64 <= 2.0 * mean_grad, "{}", seam / n as f64);
        // Coarse levels still carry contrast (detail at all scales).
        for level in [2usize, 4] {
            let m = 256 >> level;
            let mut g = 0.0;
            for y in 0..m {
                for x in 0..m {
                    g += f64::from((a.texel(level, x, y) - a.texel(level, x + 1, y)).abs());
                }
            }
            let g = g / (m * m) as f64;
            assert!(g > 4.0, "level {level}: {g}");
        }
    }

    #[test]
    fn png_grey_and_rgb_are_read_as_luma() {
        let p = temp_path("grey.png");
        write_png(&p, 2, 2, png::ColorType::Grayscale, &[0, 100, 200, 255]);
        let (w, h, l) = read_png_luma(&p).unwrap();
        assert_eq!((w, h), (2, 2));
        assert_eq!(l, vec![0.0, 100.0, 200.0, 255.0]);
        let t = Texture::from_png(&p).unwrap();
        assert_eq!(t.size(), (2, 2));
        assert!((t.tile_size_m().0 - PHOTO_TILE_WIDTH_M).abs() < 1e-12);
        let p2 = temp_path("rgb.png");
        write_png(&p2, 1, 2, png::ColorType::Rgb, &[255, 0, 0, 10, 20, 30]);
        let (_, _, l) = read_png_luma(&p2).unwrap();
        assert!((l[0] - 0.299 * 255.0).abs() < 1e-3);
        assert!((l[1] - (2.99 + 11.74 + 3.42)).abs() < 1e-3);
        let p3 = temp_path("out.png");
        write_png_mono8(&p3, 2, 1, &[7, 9]).unwrap();
        assert_eq!(read_png_luma(&p3).unwrap().2, vec![7.0, 9.0]);
        assert!(write_png_mono8(&p3, 3, 1, &[7, 9]).is_err());
        for f in [p, p2, p3] {
            let _ = std::fs::remove_file(f);
        }
    }

    #[test]
    fn missing_or_corrupt_png_names_the_file() {
        let missing = temp_path("does-not-exist.png");
        let e = Texture::from_png(&missing).unwrap_err();
        assert!(e.to_string().contains("does-not-exist.png"), "{e}");
        assert!(matches!(e, TextureError::File { .. }));
        let bad = temp_path("corrupt.png");
        std::fs::write(&bad, b"\x89PNG\r\n\x1a\n this is not really a png").unwrap();
        let e = Texture::from_png(&bad).unwrap_err();
        assert!(e.to_string().contains("corrupt.png"), "{e}");
        // A valid header with truncated image data.
        let good = temp_path("trunc-src.png");
        let data: Vec<u8> = (0..64 * 64).map(|i| (i * 7 % 251) as u8).collect();
        write_png(&good, 64, 64, png::ColorType::Grayscale, &data);
        let bytes = std::fs::read(&good).unwrap();
        let trunc = temp_path("truncated.png");
        std::fs::write(&trunc, &bytes[..bytes.len() / 2]).unwrap();
        let e = Texture::from_png(&trunc).unwrap_err();
        assert!(e.to_string().contains("truncated.png"), "{e}");
        for f in [bad, good, trunc] {
            let _ = std::fs::remove_file(f);
        }
    }
}
