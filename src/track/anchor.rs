//! Anchored affine refinement: every tracked position is re-aligned against the feature's
//! *first* appearance (Shi & Tomasi 1994, "Good features to track": translation from frame to
//! frame, an affine warp against the first frame to monitor and correct the track).
//!
//! # Why
//! Frame-to-frame KLT ([`super::Klt`]) re-extracts its template at every frame at the position
//! it just estimated, so each frame's small error (0.03 px median on the built-in flight)
//! becomes the next frame's reference: the tracks slide over the wall texture. Measured on the
//! built-in flight (`examples/track_drift.rs`, ground-truth wall points), the median distance
//! between a track and its point's true projection grows to 0.2 px after 10 frames, 0.4 px
//! after 30 and 1 px after 90 - while the estimator and the bundle adjustment treat a track as
//! one fixed point. Aligning against the template stored when the feature was detected makes
//! the error of every frame independent of the others: it no longer accumulates (same example,
//! default options: 0.031 px after 10 frames, 0.046 px after 50, 0.085 px after 100).
//!
//! Cost: one 15x15 affine alignment, about 2 iterations from the KLT start, every second frame
//! per feature (`every`, the features take turns): 3.1 ms for a 300-feature 640x480 tracker
//! frame against 2.2 ms without (criterion `frontend/tracker_frame_300_*`).
//!
//! # Maths
//! The template `T(x) = I_0(p_0 + x)` is sampled (bilinearly) on the `n x n` grid
//! `x in {-h..=h}^2` around the detection `p_0` in the full-resolution image `I_0`. In a later
//! image `I` the warp `W(x; A, d) = A x + d` (`A` 2x2, `d` the feature position) minimises
//! `sum_x (I(W(x)) - T(x))^2`, in the inverse compositional form (Baker & Matthews 2004):
//! ```text
//! g(x)    = grad T(x)                                   (central differences, fixed)
//! SD(x)   = [g_x x_1, g_y x_1, g_x x_2, g_y x_2, g_x, g_y]    (dW/dp, p = (A - I, d))
//! H       = sum_x SD^T SD                               (6x6, inverted once at detection)
//! e(x)    = I(W(x)) - T(x)
//! dp      = H^-1 sum_x SD^T e
//! W      <- W o W(dp)^-1
//! ```
//! (`x` in pixels; inside `SD` the window offsets are scaled to `u = x / h`, `h = n / 2`, so
//! that `H` is well conditioned in `f32`, and the `A` increments are scaled back by `1 / h`.)
//! The search starts from the frame-to-frame KLT position and the previous frame's `A`, so it
//! converges in 2-4 iterations. Stops at `|d step| < epsilon_px`.
//!
//! # When the anchor is dropped
//! A refinement is accepted only if it converges, stays inside the image, moves the KLT
//! position by at most `max_shift_px`, keeps `A` close to a similarity of scale 0.5-2 and its
//! mean absolute residual is at most `max_residual`. Otherwise the feature keeps the KLT
//! position and is re-anchored there (a new template from the current image): the track lives
//! on and never gets worse than frame-to-frame tracking.
//!
//! Hand-written for the same reasons as the KLT (no allocation-free affine tracker exists in
//! Rust); all templates live in one slab sized in [`Anchors::new`].

use super::pyramid::Level;

/// Parameters of the anchored refinement.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AnchorOptions {
    /// Refine at all (off: plain frame-to-frame KLT).
    pub enabled: bool,
    /// Template side in pixels, odd, 5..=31 (15).
    pub window: usize,
    /// Iteration cap (10).
    pub max_iterations: u32,
    /// Stop when the position update is below this many pixels (0.01).
    pub epsilon_px: f32,
    /// Largest accepted distance from the frame-to-frame position, pixels (2).
    pub max_shift_px: f32,
    /// Largest accepted mean absolute grey-level residual (20).
    pub max_residual: f32,
    /// Refine each feature every `every`-th frame (1: every frame). In between a track moves
    /// by frame-to-frame KLT alone, from a refined position (2).
    pub every: u32,
}

impl Default for AnchorOptions {
    fn default() -> Self {
        Self {
            enabled: true,
            window: 15,
            max_iterations: 10,
            epsilon_px: 0.01,
            max_shift_px: 2.0,
            max_residual: 20.0,
            every: 2,
        }
    }
}

impl AnchorOptions {
    /// Checks the ranges; the message names the option.
    pub fn validate(&self) -> Result<(), &'static str> {
        if self.window.is_multiple_of(2) || !(5..=MAX_WINDOW).contains(&self.window) {
            return Err("anchor window must be odd, 5..=31");
        }
        if self.max_iterations == 0 {
            return Err("anchor max_iterations must be >= 1");
        }
        if self.every == 0 {
            return Err("anchor every must be >= 1");
        }
        let positive = |v: f32| v.is_finite() && v > 0.0;
        if !(positive(self.epsilon_px)
            && positive(self.max_shift_px)
            && positive(self.max_residual))
        {
            return Err("anchor epsilon_px, max_shift_px and max_residual must be positive");
        }
        Ok(())
    }
}

/// Why a refinement was not accepted (the caller re-anchors).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AnchorMiss {
    /// The warped window left the image (or its padding).
    OutOfImage,
    /// No convergence within `max_iterations`, or a non-finite step.
    NotConverged,
    /// Converged farther than `max_shift_px` from the start.
    Shifted,
    /// The warp degenerated (scale outside 0.5..2 or strong shear).
    Deformed,
    /// Mean absolute residual above `max_residual`.
    LargeResidual,
}

/// One template per slot; slots are handed out and returned by the tracker.
#[derive(Clone, Debug)]
pub struct Anchors {
    opts: AnchorOptions,
    /// Pixels per template (`window^2`).
    n: usize,
    /// Stored row length: `window` rounded up to a multiple of 8 (zero gradients in the
    /// padding), so that the accumulation runs on whole 8-lane chunks.
    row_len: usize,
    /// `T(x)`, `g_x(x)`, `g_y(x)`, slot-major.
    tmpl: Vec<f32>,
    grad_x: Vec<f32>,
    grad_y: Vec<f32>,
    /// `H^-1` per slot (row-major 6x6).
    h_inv: Vec<[f32; 36]>,
    /// The current `A` per slot (row-major 2x2).
    affine: Vec<[f32; 4]>,
    /// Whether the slot holds a valid template.
    valid: Vec<bool>,
    /// Scratch: samples of the `(n + 2)^2` grid around a new anchor.
    grid: Vec<f32>,
    /// `u` (scaled column offset) of each template column (zero in the padding).
    u: [f32; ROW_MAX],
}

/// Largest template side.
pub const MAX_WINDOW: usize = 31;
/// Longest stored row (`MAX_WINDOW` rounded up to 8 lanes).
const ROW_MAX: usize = 32;

impl Anchors {
    /// Room for `slots` templates.
    pub fn new(opts: AnchorOptions, slots: usize) -> Result<Self, &'static str> {
        opts.validate()?;
        let n = opts.window * opts.window;
        let row_len = opts.window.next_multiple_of(8);
        let per_slot = row_len * opts.window;
        let side = opts.window + 2;
        Ok(Self {
            opts,
            n,
            row_len,
            tmpl: vec![0.0; per_slot * slots],
            grad_x: vec![0.0; per_slot * slots],
            grad_y: vec![0.0; per_slot * slots],
            h_inv: vec![[0.0; 36]; slots],
            affine: vec![[1.0, 0.0, 0.0, 1.0]; slots],
            valid: vec![false; slots],
            grid: vec![0.0; side * side],
            u: std::array::from_fn(|i| {
                let h = opts.window / 2;
                if i < opts.window {
                    (i as f32 - h as f32) / h as f32
                } else {
                    0.0
                }
            }),
        })
    }

    /// The options in use.
    pub fn options(&self) -> &AnchorOptions {
        &self.opts
    }

    /// Stores the template of slot `slot` at `p` (full-resolution pixels) of `level`. Returns
    /// `false` (slot left invalid: the feature is then tracked frame to frame only) when the
    /// window leaves the image or has too little texture for the affine fit.
    pub fn anchor(&mut self, slot: usize, level: &Level, p: [f32; 2]) -> bool {
        self.valid[slot] = false;
        self.affine[slot] = [1.0, 0.0, 0.0, 1.0];
        let w = self.opts.window;
        let h = (w / 2) as isize;
        let side = w + 2;
        // Samples on the (n + 2)^2 grid: the template plus a one-pixel ring for the gradients.
        for gy in 0..side {
            for gx in 0..side {
                let x = p[0] + (gx as isize - h - 1) as f32;
                let y = p[1] + (gy as isize - h - 1) as f32;
                match sample(level, x, y) {
                    Some(v) => self.grid[gy * side + gx] = v,
                    None => return false,
                }
            }
        }
        let base = slot * self.row_len * w;
        let inv_h = 1.0 / h as f32;
        let mut hess = [0.0_f64; 36];
        for ty in 0..w {
            for tx in 0..w {
                let (gx, gy) = (tx + 1, ty + 1);
                let g = |x: usize, y: usize| self.grid[y * side + x];
                let dx = 0.5 * (g(gx + 1, gy) - g(gx - 1, gy));
                let dy = 0.5 * (g(gx, gy + 1) - g(gx, gy - 1));
                let i = base + ty * self.row_len + tx;
                self.tmpl[i] = g(gx, gy);
                self.grad_x[i] = dx;
                self.grad_y[i] = dy;
                let (u, v) = (
                    (tx as isize - h) as f32 * inv_h,
                    (ty as isize - h) as f32 * inv_h,
                );
                let sd = [dx * u, dy * u, dx * v, dy * v, dx, dy].map(f64::from);
                for r in 0..6 {
                    for c in r..6 {
                        hess[r * 6 + c] += sd[r] * sd[c];
                    }
                }
            }
        }
        for r in 0..6 {
            for c in 0..r {
                hess[r * 6 + c] = hess[c * 6 + r];
            }
        }
        let Some(inv) = invert_spd6(&hess) else {
            return false;
        };
        self.h_inv[slot] = inv.map(|v| v as f32);
        self.valid[slot] = true;
        true
    }

    /// Whether slot `slot` holds a template.
    pub fn is_anchored(&self, slot: usize) -> bool {
        self.valid[slot]
    }

    /// Aligns slot `slot`'s template with `level` (the full-resolution image), starting at
    /// `start`: the refined position, or why it was not accepted (the slot's warp is then left
    /// as it was).
    pub fn refine(
        &mut self,
        slot: usize,
        level: &Level,
        start: [f32; 2],
    ) -> Result<[f32; 2], AnchorMiss> {
        if !self.valid[slot] {
            return Err(AnchorMiss::NotConverged);
        }
        let w = self.opts.window;
        let h = (w / 2) as isize;
        let hf = h as f32;
        let rl = self.row_len;
        let base = slot * rl * w;
        let tmpl = &self.tmpl[base..base + rl * w];
        let gxs = &self.grad_x[base..base + rl * w];
        let gys = &self.grad_y[base..base + rl * w];
        let h_inv = &self.h_inv[slot];
        // Warp in scaled template coordinates u = x / h: W(u) = M u + d with M = A h.
        let [a00, a01, a10, a11] = self.affine[slot];
        let mut m = [a00 * hf, a01 * hf, a10 * hf, a11 * hf];
        let mut d = start;
        let mut converged = false;
        let inv_h = 1.0 / hf;
        // Mean absolute residual at the last iterate (the final step is below epsilon_px).
        let mut abs_sum = 0.0_f32;
        for _ in 0..self.opts.max_iterations {
            if !window_inside(level, &m, d) {
                return Err(AnchorMiss::OutOfImage);
            }
            // Per-column partial sums (element-wise loops vectorise; a float reduction would
            // not): the six entries of sum SD^T e and sum |e|.
            let mut acc = [[0.0_f32; 8]; 7];
            let (sx, sy) = (m[0] * inv_h, m[2] * inv_h);
            for ty in 0..w {
                let v = (ty as isize - h) as f32 * inv_h;
                let row = ty * rl;
                // Pass 1 (gathers): the warped row, zero in the padding. Along a row the
                // warped point advances by the first column of M / h.
                let mut e = [0.0_f32; ROW_MAX];
                let (mut x, mut y) = (d[0] - m[0] + m[1] * v, d[1] - m[2] + m[3] * v);
                for (e, t) in e[..w].iter_mut().zip(&tmpl[row..row + w]) {
                    *e = sample_unchecked(level, x, y) - t;
                    x += sx;
                    y += sy;
                }
                // Pass 2 (element-wise over 8-lane chunks; vectorises).
                for c in 0..rl / 8 {
                    let k = 8 * c;
                    let e8: &[f32; 8] = e[k..k + 8].try_into().unwrap_or(&[0.0; 8]);
                    let gx: &[f32; 8] = gxs[row + k..row + k + 8].try_into().unwrap_or(&[0.0; 8]);
                    let gy: &[f32; 8] = gys[row + k..row + k + 8].try_into().unwrap_or(&[0.0; 8]);
                    let u: &[f32; 8] = self.u[k..k + 8].try_into().unwrap_or(&[0.0; 8]);
                    let [a0, a1, a2, a3, a4, a5, a6] = &mut acc;
                    for i in 0..8 {
                        let (ex, ey) = (gx[i] * e8[i], gy[i] * e8[i]);
                        a0[i] += ex * u[i];
                        a1[i] += ey * u[i];
                        a2[i] += ex * v;
                        a3[i] += ey * v;
                        a4[i] += ex;
                        a5[i] += ey;
                        a6[i] += e8[i].abs();
                    }
                }
            }
            let mut b = [0.0_f32; 6];
            for (b, a) in b.iter_mut().zip(&acc) {
                *b = a.iter().sum();
            }
            abs_sum = acc[6].iter().sum();
            let mut dp = [0.0_f32; 6];
            for r in 0..6 {
                dp[r] = (0..6).map(|c| h_inv[r * 6 + c] * b[c]).sum();
            }
            if !dp.iter().all(|v| v.is_finite()) {
                return Err(AnchorMiss::NotConverged);
            }
            // The increment in pixels: W(x; dp) = (I + P) x + t with P = [[dp0, dp2], [dp1,
            // dp3]] / h (SD took u = x / h) and t = (dp4, dp5). Compose W <- W o W(dp)^-1:
            // A' = A (I + P)^-1, d' = d - A' t (and M' = M (I + P)^-1 as M = A h).
            let (p00, p01) = (1.0 + dp[0] * inv_h, dp[2] * inv_h);
            let (p10, p11) = (dp[1] * inv_h, 1.0 + dp[3] * inv_h);
            let det = p00 * p11 - p01 * p10;
            if !(det.abs() > 1e-6) {
                return Err(AnchorMiss::NotConverged);
            }
            let (q00, q01, q10, q11) = (p11 / det, -p01 / det, -p10 / det, p00 / det);
            let m_new = [
                m[0] * q00 + m[1] * q10,
                m[0] * q01 + m[1] * q11,
                m[2] * q00 + m[3] * q10,
                m[2] * q01 + m[3] * q11,
            ];
            let step = [
                (m_new[0] * dp[4] + m_new[1] * dp[5]) * inv_h,
                (m_new[2] * dp[4] + m_new[3] * dp[5]) * inv_h,
            ];
            m = m_new;
            d = [d[0] - step[0], d[1] - step[1]];
            if step[0].hypot(step[1]) < self.opts.epsilon_px {
                converged = true;
                break;
            }
        }
        if !converged {
            return Err(AnchorMiss::NotConverged);
        }
        if (d[0] - start[0]).hypot(d[1] - start[1]) > self.opts.max_shift_px {
            return Err(AnchorMiss::Shifted);
        }
        let a = [m[0] * inv_h, m[1] * inv_h, m[2] * inv_h, m[3] * inv_h];
        if !plausible_affine(&a) {
            return Err(AnchorMiss::Deformed);
        }
        if !window_inside(level, &m, d) {
            return Err(AnchorMiss::OutOfImage);
        }
        if !(abs_sum / self.n as f32 <= self.opts.max_residual) {
            return Err(AnchorMiss::LargeResidual);
        }
        self.affine[slot] = a;
        Ok(d)
    }
}

/// `A` within a similarity of scale 0.5..2 and shear below 30 %.
fn plausible_affine(a: &[f32; 4]) -> bool {
    let det = a[0] * a[3] - a[1] * a[2];
    if !(det > 0.25 && det < 4.0) {
        return false;
    }
    // Singular values from the Frobenius norm and the determinant.
    let f2 = a.iter().map(|v| v * v).sum::<f32>();
    let disc = (f2 * f2 - 4.0 * det * det).max(0.0).sqrt();
    let s_max = ((f2 + disc) * 0.5).sqrt();
    let s_min = ((f2 - disc) * 0.5).max(0.0).sqrt();
    s_min > 0.0 && s_max / s_min < 1.3
}

/// Whether the warped window (its four corners, the warp is affine) stays where
/// [`sample_unchecked`] may read: inside the interior plus one pixel of padding.
fn window_inside(level: &Level, m: &[f32; 4], d: [f32; 2]) -> bool {
    let lim_x = level.width() as f32;
    let lim_y = level.height() as f32;
    [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)]
        .iter()
        .all(|&(u, v)| {
            let x = m[0] * u + m[1] * v + d[0];
            let y = m[2] * u + m[3] * v + d[1];
            x >= -1.0 && y >= -1.0 && x <= lim_x && y <= lim_y
        })
}

/// Bilinear sample at `(x, y)` known (by [`window_inside`]) to lie within the interior plus
/// one pixel, i.e. inside the padded buffer (the pyramid's margin is several pixels).
#[inline(always)]
fn sample_unchecked(level: &Level, x: f32, y: f32) -> f32 {
    let m = level.margin() as f32;
    let (px, py) = (x + m, y + m);
    // Both are positive (at least margin - 1): truncation is the floor, without a libm call
    // on baseline x86-64.
    let (ix, iy) = (px as i32 as usize, py as i32 as usize);
    let (ax, ay) = (px - ix as f32, py - iy as f32);
    let stride = level.stride();
    let i = iy * stride + ix;
    // One bounds check for the 2x2 neighbourhood.
    let q = &level.data()[i..i + stride + 2];
    let (v00, v01) = (q[0], q[1]);
    let (v10, v11) = (q[stride], q[stride + 1]);
    let top = v00 + ax * (v01 - v00);
    let bottom = v10 + ax * (v11 - v10);
    top + ay * (bottom - top)
}

/// Bilinear sample inside the image (not its replicated border), `None` outside.
fn sample(level: &Level, x: f32, y: f32) -> Option<f32> {
    let inside = x.is_finite()
        && y.is_finite()
        && x >= 0.0
        && y >= 0.0
        && x <= (level.width() - 1) as f32
        && y <= (level.height() - 1) as f32;
    inside.then(|| sample_unchecked(level, x, y))
}

/// Inverse of a symmetric positive definite 6x6 matrix (Cholesky); `None` when it is not
/// (numerically) positive definite, i.e. the window lacks texture for an affine fit.
fn invert_spd6(a: &[f64; 36]) -> Option<[f64; 36]> {
    let m = nalgebra::Matrix6::from_row_slice(a);
    let scale = m.diagonal().max();
    if !(scale > 0.0) {
        return None;
    }
    let chol = (m / scale).cholesky()?;
    // Reject near-singular fits: the smallest pivot relative to the largest.
    let l = chol.l();
    let diag = l.diagonal();
    if !(diag.min() > 1e-3 * diag.max()) {
        return None;
    }
    let inv = chol.inverse() / scale;
    let mut out = [0.0; 36];
    for r in 0..6 {
        for c in 0..6 {
            out[r * 6 + c] = inv[(r, c)];
        }
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::synth::{BlobTexture, RigidMotion};
    use crate::track::{
        CornerDetector, CornerOptions, GrayImage, KltOptions, Pyramid, TrackStatus, Tracker,
        TrackerOptions,
    };

    const W: usize = 320;
    const H: usize = 240;

    fn pyramid(img: &GrayImage) -> Pyramid {
        let mut p = KltOptions::default().pyramid(W, H).unwrap();
        p.build(img.view()).unwrap();
        p
    }

    fn interior_corners(img: &GrayImage, n: usize) -> Vec<[f32; 2]> {
        let mut det = CornerDetector::new(W, H, CornerOptions::default()).unwrap();
        det.detect(img.view(), &[], 200)
            .unwrap()
            .iter()
            .map(|c| c.pos)
            .filter(|p| {
                p[0] > 40.0 && p[1] > 40.0 && p[0] < W as f32 - 40.0 && p[1] < H as f32 - 40.0
            })
            .take(n)
            .collect()
    }

    fn dist(a: [f32; 2], b: [f64; 2]) -> f64 {
        (f64::from(a[0]) - b[0]).hypot(f64::from(a[1]) - b[1])
    }

    #[test]
    fn refine_recovers_a_rotated_and_shifted_window() {
        let tex = BlobTexture::new(3, W, H, 60.0);
        let img0 = tex.render(W, H, |p| p);
        let m = RigidMotion {
            angle_rad: 4f64.to_radians(),
            center: [160.0, 120.0],
            translation: [3.3, -2.1],
        };
        let img1 = tex.render(W, H, |q| m.inverse(q));
        let (p0, p1) = (pyramid(&img0), pyramid(&img1));
        let pts = interior_corners(&img0, 20);
        assert!(pts.len() >= 10, "{}", pts.len());
        let mut anchors = Anchors::new(AnchorOptions::default(), pts.len()).unwrap();
        let mut errs = Vec::new();
        for (slot, p) in pts.iter().enumerate() {
            assert!(anchors.anchor(slot, p0.level(0).unwrap(), *p));
            let truth = m.apply([f64::from(p[0]), f64::from(p[1])]);
            // Started 0.6 px away, as a frame-to-frame track might be.
            let start = [truth[0] as f32 + 0.4, truth[1] as f32 - 0.45];
            let q = anchors.refine(slot, p1.level(0).unwrap(), start).unwrap();
            errs.push(dist(q, truth));
        }
        errs.sort_by(f64::total_cmp);
        assert!(errs[errs.len() / 2] < 0.03, "{errs:?}");
        assert!(errs[errs.len() * 9 / 10] < 0.1, "{errs:?}");
    }

    /// Features tracked through 40 frames of a slow turn and drift: anchored,
    /// their error stays at the single-frame level; frame to frame it grows.
    #[test]
    fn anchored_tracks_do_not_drift() {
        let tex = BlobTexture::new(8, W, H, 90.0);
        let motion = |k: usize| RigidMotion {
            angle_rad: (0.25 * k as f64).to_radians(),
            center: [160.0, 120.0],
            translation: [0.55 * k as f64, -0.35 * k as f64],
        };
        let frames: Vec<GrayImage> = (0..40)
            .map(|k| {
                let m = motion(k);
                tex.render(W, H, |q| m.inverse(q))
            })
            .collect();
        let run = |anchored: bool| {
            let mut opts = TrackerOptions::default();
            opts.anchor.enabled = anchored;
            let mut tracker = Tracker::new(W, H, opts).unwrap();
            tracker.process(frames[0].view()).unwrap();
            let start: Vec<(u64, [f32; 2])> =
                tracker.features().iter().map(|f| (f.id, f.pos)).collect();
            for f in &frames[1..] {
                tracker.process(f.view()).unwrap();
            }
            let last = motion(frames.len() - 1);
            let mut errs: Vec<f64> = tracker
                .results()
                .iter()
                .filter(|r| r.status == TrackStatus::Tracked)
                .filter_map(|r| {
                    let p0 = start.iter().find(|s| s.0 == r.id)?.1;
                    let inside = p0[0] > 30.0 && p0[1] > 30.0;
                    inside.then(|| dist(r.curr, last.apply([f64::from(p0[0]), f64::from(p0[1])])))
                })
                .collect();
            errs.sort_by(f64::total_cmp);
            assert!(errs.len() > 50, "{}", errs.len());
            errs[errs.len() / 2]
        };
        let (anchored, plain) = (run(true), run(false));
        assert!(
            anchored < 0.03,
            "anchored {anchored} px, frame to frame {plain} px"
        );
        assert!(
            anchored < 0.5 * plain,
            "anchored {anchored} px, frame to frame {plain} px"
        );
    }

    #[test]
    fn bad_input_is_refused_without_panicking() {
        let flat = pyramid(&GrayImage::from_fn(W, H, |_, _| 128));
        let tex = BlobTexture::new(4, W, H, 60.0);
        let img = tex.render(W, H, |p| p);
        let textured = pyramid(&img);
        let other = pyramid(&BlobTexture::new(99, W, H, 60.0).render(W, H, |p| p));
        let mut a = Anchors::new(AnchorOptions::default(), 2).unwrap();
        // No texture, or a window leaving the image: no anchor.
        assert!(!a.anchor(0, flat.level(0).unwrap(), [160.0, 120.0]));
        assert!(!a.anchor(0, textured.level(0).unwrap(), [2.0, 120.0]));
        assert!(!a.anchor(0, textured.level(0).unwrap(), [f32::NAN, 120.0]));
        assert!(!a.is_anchored(0));
        assert_eq!(
            a.refine(0, textured.level(0).unwrap(), [160.0, 120.0]),
            Err(AnchorMiss::NotConverged)
        );
        let p = interior_corners(&img, 1)[0];
        assert!(a.anchor(1, textured.level(0).unwrap(), p));
        let l = textured.level(0).unwrap();
        for start in [
            [f32::NAN, 0.0],
            [f32::INFINITY, 5.0],
            [-50.0, 10.0],
            [1e9, 1e9],
        ] {
            assert_eq!(
                a.refine(1, l, start),
                Err(AnchorMiss::OutOfImage),
                "{start:?}"
            );
        }
        // Another scene: refused (whatever the reason), never a wrong "success" far away.
        if let Ok(q) = a.refine(1, other.level(0).unwrap(), p) {
            assert!((q[0] - p[0]).hypot(q[1] - p[1]) <= 2.0);
        }
        // The anchor itself still aligns.
        let q = a.refine(1, l, [p[0] + 0.3, p[1]]).unwrap();
        assert!((q[0] - p[0]).hypot(q[1] - p[1]) < 0.02, "{q:?} {p:?}");
    }

    #[test]
    fn options_are_checked() {
        let ok = AnchorOptions::default();
        assert!(ok.validate().is_ok());
        for bad in [
            AnchorOptions { window: 10, ..ok },
            AnchorOptions { window: 3, ..ok },
            AnchorOptions { window: 33, ..ok },
            AnchorOptions {
                max_iterations: 0,
                ..ok
            },
            AnchorOptions { every: 0, ..ok },
            AnchorOptions {
                epsilon_px: f32::NAN,
                ..ok
            },
            AnchorOptions {
                max_shift_px: 0.0,
                ..ok
            },
        ] {
            assert!(Anchors::new(bad, 4).is_err(), "{bad:?}");
        }
    }
}
