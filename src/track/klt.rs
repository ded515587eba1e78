//! Pyramidal Lucas-Kanade feature tracking, inverse compositional, translation only.
//!
//! For a feature at `p` in the previous image `T` we look for the position `q` in the current
//! image `I` that aligns the `n x n` window `x in {-h..=h}^2` (`n = 2h + 1`, 21 by default):
//! `min_q sum_x (I(q + x) - T(c + x))^2`, where the template is centred on the integer pixel
//! `c = round(p)` and the result is shifted back by `p - c` (exact for a translation, and it saves
//! interpolating the template). The inverse compositional form (Baker & Matthews) linearises the
//! template instead of the image:
//!
//! ```text
//! e(x)  = I(q + x) - T(c + x)                    (bilinear sample of I, plain pixels of T)
//! g(x)  = grad T(c + x),  H = sum_x g g^T        (central differences; fixed per feature+level)
//! delta = H^-1 sum_x g(x) e(x),   q <- q - delta (compose with the inverse increment)
//! ```
//!
//! so `g` and `H` are computed once per feature and level and an iteration costs one bilinear
//! resampling of the window plus two dot products. With a pure translation the bilinear weights
//! are the same for the whole window, so a window row is
//! `w00 r0[j] + w01 r0[j+1] + w10 r1[j] + w11 r1[j+1]` over two contiguous image rows. Rows are
//! padded to `W`, the window side rounded up to a multiple of 8 (gradients are zero in the
//! padding), and `W` is a const generic chosen by a `match`, so the inner loops have fixed trip
//! counts over `&[f32; W]` rows: the compiler unrolls and vectorises them with no bounds checks,
//! remainders or aliasing tests (checked with `objdump`/callgrind: about 19 SSE instructions per
//! 4 pixels in an iteration). Per-column partial sums keep the loops element-wise (a float
//! reduction would not vectorise without reassociation).
//!
//! Coarse to fine: on level `l` of the pyramids (see [`super::Pyramid::to_level`]) the search
//! starts at `p_l + d_l`, with `d_top = (guess - p) / 2^top` (the guess is a prediction, for
//! example from a gyro rotation, or `p`), and after convergence `d_{l-1} = 2 (q_l - p_l)`.
//! Iterations stop when `|delta| < epsilon_px` (0.01 px; `coarse_epsilon_px`, 0.1 px, on the
//! coarse levels whose result the next level refines), when the step reverses
//! (`|delta_k + delta_{k-1}| < epsilon`, then the midpoint is taken), or after `max_iterations`.
//! On coarse levels a window without texture or leaving the padded image just passes the current
//! estimate down; on level 0 these end the track with a status. The optional forward-backward
//! check tracks the result back into the previous image, starting from `p`, and requires the
//! round trip to land within `fb_threshold_px` of `p`.
//!
//! Hand-written: no maintained Rust crate offers an allocation-free pyramidal KLT fast enough for
//! 3 x 300 features per frame set on a small CPU (`image`/`imageproc` allocate per call and are
//! several times slower). All buffers are sized in [`Klt::new`].

use super::pyramid::{Downsample, Level, Pyramid};
use super::{TrackError, TrackStatus};

/// Largest supported window side (pixels).
pub const MAX_WINDOW: usize = 63;

/// Parameters of the pyramidal KLT.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KltOptions {
    /// Window side in pixels, odd, `3..=MAX_WINDOW` (21).
    pub window: usize,
    /// Pyramid levels including full resolution (3: scales 1, 1/2, 1/4).
    pub levels: usize,
    /// Iteration cap per level (30).
    pub max_iterations: u32,
    /// Stop on level 0 when the update is below this many pixels (0.01).
    pub epsilon_px: f32,
    /// Stop on the coarser levels when the update is below this many pixels of that level
    /// (0.1; their result is refined on the next level anyway). Never below `epsilon_px`.
    pub coarse_epsilon_px: f32,
    /// Smallest eigenvalue of `H / n^2` (squared grey levels per pixel) accepted on level 0.
    pub min_eigen: f32,
    /// Largest mean absolute grey-level residual over the window accepted on level 0.
    pub max_residual: f32,
    /// Forward-backward check: largest round-trip error in pixels, or `None` to skip it.
    pub fb_threshold_px: Option<f32>,
    /// Pyramid filter (used by [`KltOptions::pyramid`]).
    pub downsample: Downsample,
}

impl Default for KltOptions {
    fn default() -> Self {
        Self {
            window: 21,
            levels: 3,
            max_iterations: 30,
            epsilon_px: 0.01,
            coarse_epsilon_px: 0.1,
            min_eigen: 1e-2,
            max_residual: 25.0,
            fb_threshold_px: Some(0.5),
            downsample: Downsample::Gaussian5,
        }
    }
}

impl KltOptions {
    /// Checks the options.
    pub fn validate(&self) -> Result<(), TrackError> {
        if self.window < 3 || self.window > MAX_WINDOW || self.window.is_multiple_of(2) {
            return Err(TrackError::InvalidOptions(
                "window must be odd and in 3..=63",
            ));
        }
        if self.levels == 0 || self.levels > 12 {
            return Err(TrackError::InvalidOptions("levels must be in 1..=12"));
        }
        if self.max_iterations == 0 {
            return Err(TrackError::InvalidOptions("max_iterations must be >= 1"));
        }
        if !(self.epsilon_px.is_finite() && self.epsilon_px > 0.0) {
            return Err(TrackError::InvalidOptions("epsilon_px must be > 0"));
        }
        if !(self.coarse_epsilon_px.is_finite() && self.coarse_epsilon_px > 0.0) {
            return Err(TrackError::InvalidOptions("coarse_epsilon_px must be > 0"));
        }
        if !(self.min_eigen.is_finite() && self.min_eigen >= 0.0) {
            return Err(TrackError::InvalidOptions("min_eigen must be >= 0"));
        }
        if self.max_residual.is_nan() || self.max_residual <= 0.0 {
            return Err(TrackError::InvalidOptions("max_residual must be > 0"));
        }
        if let Some(t) = self.fb_threshold_px {
            if t.is_nan() || t <= 0.0 {
                return Err(TrackError::InvalidOptions("fb_threshold_px must be > 0"));
            }
        }
        Ok(())
    }

    /// Window row length rounded up to a multiple of 8.
    fn padded_window(&self) -> usize {
        self.window.div_ceil(8) * 8
    }

    /// Border the pyramids need so that every window around a point of the image (and a few
    /// pixels beyond) can be read without bounds logic.
    pub fn pyramid_margin(&self) -> usize {
        let h = self.window / 2;
        (h + 3).max(self.padded_window() - h + 3) + 4
    }

    /// A pyramid suited to these options for `width x height` images.
    pub fn pyramid(&self, width: usize, height: usize) -> Result<Pyramid, TrackError> {
        self.validate()?;
        Pyramid::new(
            width,
            height,
            self.levels,
            self.pyramid_margin(),
            self.downsample,
        )
    }
}

/// Result of tracking one feature.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KltResult {
    /// Position in the current image (level 0 pixels); the last estimate if not tracked.
    pub pos: [f32; 2],
    /// Outcome.
    pub status: TrackStatus,
    /// Mean absolute grey-level residual over the window at `pos` (level 0), if computed.
    pub residual: f32,
    /// Forward-backward round-trip error in pixels, if the check ran.
    pub fb_error_px: Option<f32>,
}

impl Default for KltResult {
    fn default() -> Self {
        Self {
            pos: [0.0; 2],
            status: TrackStatus::OutOfImage,
            residual: 0.0,
            fb_error_px: None,
        }
    }
}

/// Inverse Hessian and conditioning of one template.
#[derive(Clone, Copy, Debug)]
struct Template {
    inv: [f32; 3],
    min_eig_per_px: f32,
    /// Index of the window's top-left pixel in the template level's data.
    base: usize,
    /// Feature position minus the integer pixel the window is centred on.
    offset: [f32; 2],
}

enum Outcome {
    Converged,
    MaxIterations,
    OutOfBounds,
}

/// Pyramidal inverse-compositional KLT with preallocated scratch buffers.
#[derive(Clone, Debug)]
pub struct Klt {
    opts: KltOptions,
    wpad: usize,
    /// Template x and y gradients: `n x wpad` each, zero in the padding columns.
    grad_x: Vec<f32>,
    grad_y: Vec<f32>,
}

impl Klt {
    /// A tracker for the given options.
    pub fn new(opts: KltOptions) -> Result<Self, TrackError> {
        opts.validate()?;
        let n = opts.window;
        let wpad = opts.padded_window();
        Ok(Self {
            opts,
            wpad,
            grad_x: vec![0.0; n * wpad],
            grad_y: vec![0.0; n * wpad],
        })
    }

    /// The options in use.
    pub fn options(&self) -> &KltOptions {
        &self.opts
    }

    /// Tracks `prev_pts` (level-0 pixels in the image of `prev`) into the image of `curr`,
    /// starting from `guesses` (same length, e.g. rotation predictions) or from the previous
    /// positions. Writes one result per point into `out`.
    pub fn track(
        &mut self,
        prev: &Pyramid,
        curr: &Pyramid,
        prev_pts: &[[f32; 2]],
        guesses: Option<&[[f32; 2]]>,
        out: &mut [KltResult],
    ) -> Result<(), TrackError> {
        self.check_pyramids(prev, curr)?;
        if out.len() != prev_pts.len() || guesses.is_some_and(|g| g.len() != prev_pts.len()) {
            return Err(TrackError::LengthMismatch);
        }
        for (i, (&p, o)) in prev_pts.iter().zip(out.iter_mut()).enumerate() {
            let guess = guesses.map_or(p, |g| g[i]);
            *o = self.track_checked(prev, curr, p, guess);
        }
        Ok(())
    }

    /// Tracks a single point (see [`Klt::track`]).
    pub fn track_point(
        &mut self,
        prev: &Pyramid,
        curr: &Pyramid,
        p: [f32; 2],
        guess: [f32; 2],
    ) -> Result<KltResult, TrackError> {
        self.check_pyramids(prev, curr)?;
        Ok(self.track_checked(prev, curr, p, guess))
    }

    fn check_pyramids(&self, prev: &Pyramid, curr: &Pyramid) -> Result<(), TrackError> {
        if prev.size() != curr.size() {
            return Err(TrackError::SizeMismatch {
                expected: prev.size(),
                got: curr.size(),
            });
        }
        if prev.margin() < self.opts.pyramid_margin() || curr.margin() < self.opts.pyramid_margin()
        {
            return Err(TrackError::InvalidOptions(
                "pyramid margin too small for the window (use KltOptions::pyramid)",
            ));
        }
        if prev.downsample() != curr.downsample() {
            return Err(TrackError::InvalidOptions("pyramids use different filters"));
        }
        if !prev.is_built() || !curr.is_built() {
            return Err(TrackError::InvalidOptions("pyramid not built"));
        }
        Ok(())
    }

    fn track_checked(
        &mut self,
        prev: &Pyramid,
        curr: &Pyramid,
        p: [f32; 2],
        guess: [f32; 2],
    ) -> KltResult {
        let mut res = self.track_one(prev, curr, p, guess);
        if res.status != TrackStatus::Tracked {
            return res;
        }
        if let Some(threshold) = self.opts.fb_threshold_px {
            let back = self.track_one(curr, prev, res.pos, p);
            let err = ((back.pos[0] - p[0]).powi(2) + (back.pos[1] - p[1]).powi(2)).sqrt();
            if back.status == TrackStatus::Tracked {
                res.fb_error_px = Some(err);
            }
            if back.status != TrackStatus::Tracked || err.is_nan() || err > threshold {
                res.status = TrackStatus::ForwardBackwardFailure;
            }
        }
        res
    }

    /// Forward tracking of one point through the pyramid.
    fn track_one(
        &mut self,
        from: &Pyramid,
        to: &Pyramid,
        p: [f32; 2],
        guess: [f32; 2],
    ) -> KltResult {
        let (w, h) = from.size();
        let mut res = KltResult {
            pos: p,
            ..KltResult::default()
        };
        let inside = |q: [f32; 2]| {
            q[0] >= 0.0 && q[1] >= 0.0 && q[0] <= (w - 1) as f32 && q[1] <= (h - 1) as f32
        };
        if !inside(p) {
            return res;
        }
        let guess = if guess[0].is_finite() && guess[1].is_finite() {
            guess
        } else {
            p
        };
        let levels = self.opts.levels.min(from.num_levels()).min(to.num_levels());
        let top = levels - 1;
        let s = 1.0 / (1u32 << top) as f32;
        let mut d = [(guess[0] - p[0]) * s, (guess[1] - p[1]) * s];
        let mut final_tpl = None;
        for l in (0..levels).rev() {
            let (Some(lf), Some(lt)) = (from.level(l), to.level(l)) else {
                return res;
            };
            let pl = from.to_level(p, l);
            let mut q = [pl[0] + d[0], pl[1] + d[1]];
            let tpl = self.build_template(lf, pl);
            let usable = tpl.filter(|t| t.min_eig_per_px >= self.opts.min_eigen.max(1e-12));
            match (usable, l) {
                (Some(t), _) => {
                    // The template sits on the integer pixel nearest to p_l; track that point
                    // and carry the sub-pixel offset over (exact for a translation).
                    let start = [q[0] - t.offset[0], q[1] - t.offset[1]];
                    let eps = if l == 0 {
                        self.opts.epsilon_px
                    } else {
                        self.opts.epsilon_px.max(self.opts.coarse_epsilon_px)
                    };
                    let (qn, outcome) = self.iterate(lt, lf, start, &t, eps);
                    q = [qn[0] + t.offset[0], qn[1] + t.offset[1]];
                    if l == 0 {
                        res.pos = q;
                        res.status = match outcome {
                            Outcome::OutOfBounds => TrackStatus::OutOfImage,
                            Outcome::MaxIterations => TrackStatus::NotConverged,
                            Outcome::Converged => TrackStatus::Tracked,
                        };
                        final_tpl = Some((t, qn));
                    }
                }
                (None, 0) => {
                    res.pos = q;
                    res.status = if tpl.is_some() {
                        TrackStatus::LowTexture
                    } else {
                        TrackStatus::OutOfImage
                    };
                    return res;
                }
                (None, _) => {}
            }
            if l > 0 {
                d = [2.0 * (q[0] - pl[0]), 2.0 * (q[1] - pl[1])];
            }
        }
        if !(res.pos[0].is_finite() && res.pos[1].is_finite() && inside(res.pos)) {
            res.status = TrackStatus::OutOfImage;
            return res;
        }
        let (Some(lf), Some(lt)) = (from.level(0), to.level(0)) else {
            return res;
        };
        if let Some(r) = final_tpl.and_then(|(t, qn)| self.residual(lt, lf, &t, qn)) {
            res.residual = r;
            if res.status == TrackStatus::Tracked && (r.is_nan() || r > self.opts.max_residual) {
                res.status = TrackStatus::LargeResidual;
            }
        }
        res
    }

    /// Template gradients and inverse Hessian for the window centred on the integer pixel
    /// nearest to `p` on `level`; `None` if the window leaves the padded level.
    fn build_template(&mut self, level: &Level, p: [f32; 2]) -> Option<Template> {
        let n = self.opts.window;
        let h = (n / 2) as isize;
        let (cx, cy) = (floor(p[0] + 0.5), floor(p[1] + 0.5));
        let offset = [p[0] - cx, p[1] - cy];
        // Window plus a one-pixel ring for the central differences.
        let ring = window_base(
            level,
            cx as isize - h - 1,
            cy as isize - h - 1,
            self.wpad + 2,
            n + 2,
        )?;
        let base = ring + level.stride() + 1;
        let rows = TemplateRows {
            data: level.data(),
            stride: level.stride(),
            base,
            n,
        };
        let (gx, gy) = (&mut self.grad_x[..], &mut self.grad_y[..]);
        let [hxx, hxy, hyy] = by_width!(self.wpad, template_rows, &rows, gx, gy)?.map(f64::from);
        let half_diff = 0.5 * (hxx - hyy);
        let min_eig = 0.5 * (hxx + hyy) - (half_diff * half_diff + hxy * hxy).sqrt();
        let det = hxx * hyy - hxy * hxy;
        let min_eig_per_px = (min_eig / (n * n) as f64) as f32;
        let (inv, min_eig_per_px) = if det > 0.0 && min_eig_per_px.is_finite() {
            (
                [(hyy / det) as f32, (-hxy / det) as f32, (hxx / det) as f32],
                min_eig_per_px,
            )
        } else {
            ([0.0; 3], 0.0)
        };
        Some(Template {
            inv,
            min_eig_per_px,
            base,
            offset,
        })
    }

    /// Gauss-Newton iterations on one level from `q` (position of the template centre).
    fn iterate(
        &self,
        level: &Level,
        tmpl_level: &Level,
        mut q: [f32; 2],
        tpl: &Template,
        eps: f32,
    ) -> ([f32; 2], Outcome) {
        let eps2 = eps * eps;
        let mut prev_delta = [0.0f32; 2];
        for it in 0..self.opts.max_iterations {
            let Some(b) = self.error_gradient(level, tmpl_level, tpl, q) else {
                return (q, Outcome::OutOfBounds);
            };
            let delta = [
                tpl.inv[0] * b[0] + tpl.inv[1] * b[1],
                tpl.inv[1] * b[0] + tpl.inv[2] * b[1],
            ];
            q = [q[0] - delta[0], q[1] - delta[1]];
            if !(delta[0].is_finite() && delta[1].is_finite()) {
                return (q, Outcome::OutOfBounds);
            }
            if delta[0] * delta[0] + delta[1] * delta[1] < eps2 {
                return (q, Outcome::Converged);
            }
            let (sx, sy) = (delta[0] + prev_delta[0], delta[1] + prev_delta[1]);
            if it > 0 && sx * sx + sy * sy < eps2 {
                // The step reversed: the optimum lies halfway.
                q = [q[0] + 0.5 * delta[0], q[1] + 0.5 * delta[1]];
                return (q, Outcome::Converged);
            }
            prev_delta = delta;
        }
        (q, Outcome::MaxIterations)
    }

    /// Rows of the current window centred at `q` against the template; `None` if the window
    /// (read `wpad + 1` columns wide) leaves the padded level.
    fn window_rows<'a>(
        &'a self,
        level: &'a Level,
        tmpl_level: &'a Level,
        tpl: &Template,
        q: [f32; 2],
    ) -> Option<WindowRows<'a>> {
        if !(q[0].is_finite() && q[1].is_finite()) {
            return None;
        }
        let n = self.opts.window;
        let h = (n / 2) as isize;
        let (fx, fy) = (floor(q[0]), floor(q[1]));
        let base = window_base(
            level,
            fx as isize - h,
            fy as isize - h,
            self.wpad + 1,
            n + 1,
        )?;
        Some(WindowRows {
            data: level.data(),
            stride: level.stride(),
            base,
            tdata: tmpl_level.data(),
            tstride: tmpl_level.stride(),
            tbase: tpl.base,
            n,
            wts: weights(q[0] - fx, q[1] - fy),
            grad_x: &self.grad_x,
            grad_y: &self.grad_y,
        })
    }

    /// `b = sum_x g(x) (I(q + x) - T(x))` over the window; `None` outside the padded level.
    fn error_gradient(
        &self,
        level: &Level,
        tmpl_level: &Level,
        tpl: &Template,
        q: [f32; 2],
    ) -> Option<[f32; 2]> {
        let rows = self.window_rows(level, tmpl_level, tpl, q)?;
        by_width!(self.wpad, error_rows, &rows)
    }

    /// Mean absolute residual `|I(q + x) - T(x)|` over the window at `q`.
    fn residual(
        &self,
        level: &Level,
        tmpl_level: &Level,
        tpl: &Template,
        q: [f32; 2],
    ) -> Option<f32> {
        let rows = self.window_rows(level, tmpl_level, tpl, q)?;
        let n = rows.n;
        by_width!(self.wpad, residual_rows, &rows).map(|s| s / (n * n) as f32)
    }
}

/// Calls `$f::<W>` with the padded window width `W` known at compile time, so the row loops
/// have fixed trip counts (no remainders, no bounds checks, no aliasing tests).
macro_rules! by_width {
    ($wpad:expr, $f:ident, $($arg:expr),*) => {
        match $wpad {
            8 => $f::<8>($($arg),*),
            16 => $f::<16>($($arg),*),
            24 => $f::<24>($($arg),*),
            32 => $f::<32>($($arg),*),
            40 => $f::<40>($($arg),*),
            48 => $f::<48>($($arg),*),
            56 => $f::<56>($($arg),*),
            _ => $f::<64>($($arg),*),
        }
    };
}
use by_width;

/// Where a template window lies in its level.
struct TemplateRows<'a> {
    data: &'a [f32],
    stride: usize,
    /// Index of the window's top-left pixel.
    base: usize,
    /// Window side.
    n: usize,
}

/// A current-image window (top-left at `base`, bilinear weights `wts`) and its template.
struct WindowRows<'a> {
    data: &'a [f32],
    stride: usize,
    base: usize,
    tdata: &'a [f32],
    tstride: usize,
    tbase: usize,
    n: usize,
    wts: [f32; 4],
    grad_x: &'a [f32],
    grad_y: &'a [f32],
}

/// The first `W` values of `s` (and the `W` after a one-element shift) as array references.
#[inline(always)]
fn pair<const W: usize>(s: &[f32]) -> Option<(&[f32; W], &[f32; W])> {
    Some((
        s.get(..W)?.try_into().ok()?,
        s.get(1..W + 1)?.try_into().ok()?,
    ))
}

// The row kernels below are `#[inline(never)]` on purpose: compiled as separate functions they
// get better register allocation (callgrind: 15% fewer instructions, 20% less time than inlined).

/// Central-difference gradients of the template rows into `grad_x`/`grad_y` (rows `W` apart,
/// zero beyond column `n`) and the Hessian sums `[sum gx^2, sum gx gy, sum gy^2]`.
///
/// Rows are walked with slice iterators so that each row costs one length test; the
/// per-column partial sums stay an element-wise map that the compiler vectorises.
#[inline(never)]
fn template_rows<const W: usize>(
    rows: &TemplateRows<'_>,
    grad_x: &mut [f32],
    grad_y: &mut [f32],
) -> Option<[f32; 3]> {
    let (stride, n) = (rows.stride, rows.n.min(W));
    // 1/2 of the central difference inside the window, 0 in the padding columns.
    let half: [f32; W] = std::array::from_fn(|j| if j < n { 0.5 } else { 0.0 });
    let mut sxx = [0f32; W];
    let mut sxy = [0f32; W];
    let mut syy = [0f32; W];
    // Rows start one pixel left of the window: `[left, centre, right]` are offsets 0, 1, 2.
    let ring = rows.data.get(rows.base.checked_sub(stride + 1)?..)?;
    let up = ring.chunks(stride);
    let mid = ring.get(stride..)?.chunks(stride);
    let down = ring.get(2 * stride..)?.chunks(stride);
    let grads = grad_x.chunks_exact_mut(W).zip(grad_y.chunks_exact_mut(W));
    for (((u, m), d), (gx, gy)) in up.zip(mid).zip(down).zip(grads).take(n) {
        let u: &[f32; W] = u.get(1..W + 1)?.try_into().ok()?;
        let d: &[f32; W] = d.get(1..W + 1)?.try_into().ok()?;
        let l: &[f32; W] = m.get(..W)?.try_into().ok()?;
        let r: &[f32; W] = m.get(2..W + 2)?.try_into().ok()?;
        let gx: &mut [f32; W] = gx.try_into().ok()?;
        let gy: &mut [f32; W] = gy.try_into().ok()?;
        for j in 0..W {
            let x = half[j] * (r[j] - l[j]);
            let y = half[j] * (d[j] - u[j]);
            gx[j] = x;
            gy[j] = y;
            sxx[j] += x * x;
            sxy[j] += x * y;
            syy[j] += y * y;
        }
    }
    Some([sum8(&sxx), sum8(&sxy), sum8(&syy)])
}

/// `[sum gx e, sum gy e]`, `e = bilinear(I) - T`, over the window rows.
#[inline(never)]
fn error_rows<const W: usize>(r: &WindowRows<'_>) -> Option<[f32; 2]> {
    let [w0, w1, w2, w3] = r.wts;
    let mut ax = [0f32; W];
    let mut ay = [0f32; W];
    let img = r.data.get(r.base..)?;
    let top = img.chunks(r.stride);
    let bottom = img.get(r.stride..)?.chunks(r.stride);
    let tmpl = r.tdata.get(r.tbase..)?.chunks(r.tstride);
    let grads = r.grad_x.chunks_exact(W).zip(r.grad_y.chunks_exact(W));
    for (((ra, rb), t), (gx, gy)) in top.zip(bottom).zip(tmpl).zip(grads).take(r.n) {
        let (a0, a1) = pair::<W>(ra)?;
        let (b0, b1) = pair::<W>(rb)?;
        let t: &[f32; W] = t.get(..W)?.try_into().ok()?;
        let gx: &[f32; W] = gx.try_into().ok()?;
        let gy: &[f32; W] = gy.try_into().ok()?;
        for j in 0..W {
            let e = w0 * a0[j] + w1 * a1[j] + w2 * b0[j] + w3 * b1[j] - t[j];
            ax[j] += gx[j] * e;
            ay[j] += gy[j] * e;
        }
    }
    Some([sum8(&ax), sum8(&ay)])
}

/// `sum |bilinear(I) - T|` over the `n x n` window.
#[inline(never)]
fn residual_rows<const W: usize>(r: &WindowRows<'_>) -> Option<f32> {
    let [w0, w1, w2, w3] = r.wts;
    let mask: [f32; W] = std::array::from_fn(|j| if j < r.n { 1.0 } else { 0.0 });
    let mut acc = [0f32; W];
    let img = r.data.get(r.base..)?;
    let top = img.chunks(r.stride);
    let bottom = img.get(r.stride..)?.chunks(r.stride);
    let tmpl = r.tdata.get(r.tbase..)?.chunks(r.tstride);
    for ((ra, rb), t) in top.zip(bottom).zip(tmpl).take(r.n) {
        let (a0, a1) = pair::<W>(ra)?;
        let (b0, b1) = pair::<W>(rb)?;
        let t: &[f32; W] = t.get(..W)?.try_into().ok()?;
        for j in 0..W {
            let e = w0 * a0[j] + w1 * a1[j] + w2 * b0[j] + w3 * b1[j] - t[j];
            acc[j] += e.abs() * mask[j];
        }
    }
    Some(sum8(&acc))
}

/// Sum of a slice whose length is a multiple of 8, in eight lanes.
fn sum8(v: &[f32]) -> f32 {
    let mut lanes = [0f32; 8];
    for c in v.chunks_exact(8) {
        for (l, &x) in lanes.iter_mut().zip(c) {
            *l += x;
        }
    }
    lanes.iter().sum()
}

/// `floor` for finite values of moderate size (no libm call on baseline x86-64).
fn floor(x: f32) -> f32 {
    let t = (x as i32) as f32;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

/// Bilinear weights `[w00, w01, w10, w11]` for fractional offsets `(ax, ay)`.
fn weights(ax: f32, ay: f32) -> [f32; 4] {
    [
        (1.0 - ax) * (1.0 - ay),
        ax * (1.0 - ay),
        (1.0 - ax) * ay,
        ax * ay,
    ]
}

/// Index in `level.data()` of pixel `(x0, y0)` if the `cols x rows` block starting there lies in
/// the padded level.
fn window_base(level: &Level, x0: isize, y0: isize, cols: usize, rows: usize) -> Option<usize> {
    let m = level.margin() as isize;
    let (px, py) = (x0.checked_add(m)?, y0.checked_add(m)?);
    if px < 0 || py < 0 {
        return None;
    }
    let (px, py) = (px as usize, py as usize);
    if px + cols > level.padded_width() || py + rows > level.padded_height() {
        return None;
    }
    Some(py * level.stride() + px)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::synth::{BlobTexture, RigidMotion};
    use crate::track::{CornerDetector, CornerOptions, GrayImage};

    struct Case {
        prev: Pyramid,
        curr: Pyramid,
        pts: Vec<[f32; 2]>,
        truth: Vec<[f32; 2]>,
    }

    fn case(seed: u64, w: usize, h: usize, motion: RigidMotion, opts: &KltOptions) -> Case {
        let tex = BlobTexture::new(seed, w, h, 60.0);
        let (a, b) = tex.render_pair(w, h, &motion);
        let mut prev = opts.pyramid(w, h).unwrap();
        let mut curr = opts.pyramid(w, h).unwrap();
        prev.build(a.view()).unwrap();
        curr.build(b.view()).unwrap();
        let mut det = CornerDetector::new(w, h, CornerOptions::default()).unwrap();
        let pts: Vec<[f32; 2]> = det
            .detect(a.view(), &[], 300)
            .unwrap()
            .iter()
            .map(|c| c.pos)
            .collect();
        let truth = pts
            .iter()
            .map(|p| {
                let q = motion.apply([f64::from(p[0]), f64::from(p[1])]);
                [q[0] as f32, q[1] as f32]
            })
            .collect();
        Case {
            prev,
            curr,
            pts,
            truth,
        }
    }

    /// Median endpoint error over features whose truth stays 12 px inside the image, and the
    /// fraction of those tracked.
    fn run(c: &Case, opts: KltOptions, guesses: Option<&[[f32; 2]]>) -> (f32, f32, Vec<KltResult>) {
        let mut klt = Klt::new(opts).unwrap();
        let mut out = vec![KltResult::default(); c.pts.len()];
        klt.track(&c.prev, &c.curr, &c.pts, guesses, &mut out)
            .unwrap();
        let (w, h) = c.prev.size();
        let mut errs = Vec::new();
        let mut inside = 0;
        for (r, t) in out.iter().zip(&c.truth) {
            if t[0] < 12.0 || t[1] < 12.0 || t[0] > w as f32 - 13.0 || t[1] > h as f32 - 13.0 {
                continue;
            }
            inside += 1;
            if r.status == TrackStatus::Tracked {
                errs.push(((r.pos[0] - t[0]).powi(2) + (r.pos[1] - t[1]).powi(2)).sqrt());
            }
            if r.status != TrackStatus::OutOfImage {
                assert!(r.pos[0] >= 0.0 && r.pos[0] <= (w - 1) as f32);
                assert!(r.pos[1] >= 0.0 && r.pos[1] <= (h - 1) as f32);
            }
        }
        errs.sort_by(f32::total_cmp);
        let median = errs.get(errs.len() / 2).copied().unwrap_or(f32::INFINITY);
        (median, errs.len() as f32 / inside.max(1) as f32, out)
    }

    fn forward_only() -> KltOptions {
        KltOptions {
            fb_threshold_px: None,
            ..KltOptions::default()
        }
    }

    #[test]
    fn subpixel_translation() {
        let m = RigidMotion::translation(1.37, -0.62);
        let c = case(1, 640, 480, m, &forward_only());
        assert!(c.pts.len() >= 250);
        let (epe, frac, _) = run(&c, forward_only(), None);
        assert!(epe < 0.05, "median EPE {epe}");
        assert!(frac > 0.95, "tracked {frac}");
        let (epe_fb, frac_fb, out) = run(&c, KltOptions::default(), None);
        assert!(epe_fb < 0.05 && frac_fb > 0.9, "{epe_fb} {frac_fb}");
        assert!(out
            .iter()
            .all(|r| r.status != TrackStatus::Tracked || r.fb_error_px.is_some_and(|e| e <= 0.5)));
    }

    #[test]
    fn large_translation_and_rotation() {
        let m = RigidMotion::translation(12.3, 8.6);
        let c = case(2, 640, 480, m, &forward_only());
        let (epe, frac, _) = run(&c, forward_only(), None);
        assert!(epe < 0.06 && frac > 0.9, "translation: {epe} {frac}");
        let m = RigidMotion {
            angle_rad: 1.5f64.to_radians(),
            center: [320.0, 240.0],
            translation: [2.0, 1.0],
        };
        let c = case(3, 640, 480, m, &forward_only());
        let (epe, frac, _) = run(&c, forward_only(), None);
        // A translation-only window cannot follow rotation exactly: at 1.5 deg the window edge
        // moves 0.26 px relative to its centre.
        assert!(epe < 0.1 && frac > 0.85, "rotation: {epe} {frac}");
    }

    #[test]
    fn rotation_prediction_recovers_large_rotation() {
        let m = RigidMotion {
            angle_rad: 3f64.to_radians(),
            center: [320.0, 240.0],
            translation: [15.0, 0.0],
        };
        let c = case(4, 640, 480, m, &forward_only());
        let mut rot_only = m;
        rot_only.translation = [14.0, 0.5];
        let guesses: Vec<[f32; 2]> = c
            .pts
            .iter()
            .map(|p| {
                let q = rot_only.apply([f64::from(p[0]), f64::from(p[1])]);
                [q[0] as f32, q[1] as f32]
            })
            .collect();
        let (epe, frac, _) = run(&c, forward_only(), Some(&guesses));
        assert!(epe < 0.15 && frac > 0.85, "{epe} {frac}");
    }

    #[test]
    fn wrong_match_fails_forward_backward_or_residual() {
        // Current image unrelated to the previous one: nothing may come back as tracked with a
        // small error by accident in most windows.
        let (w, h) = (320, 240);
        let a = BlobTexture::new(21, w, h, 0.0).render(w, h, |p| p);
        let b = BlobTexture::new(22, w, h, 0.0).render(w, h, |p| p);
        let opts = KltOptions::default();
        let (mut pa, mut pb) = (opts.pyramid(w, h).unwrap(), opts.pyramid(w, h).unwrap());
        pa.build(a.view()).unwrap();
        pb.build(b.view()).unwrap();
        let pts: Vec<[f32; 2]> = (0..100)
            .map(|i| [20.0 + (i % 10) as f32 * 28.0, 20.0 + (i / 10) as f32 * 20.0])
            .collect();
        let mut out = vec![KltResult::default(); pts.len()];
        Klt::new(opts)
            .unwrap()
            .track(&pa, &pb, &pts, None, &mut out)
            .unwrap();
        let tracked = out
            .iter()
            .filter(|r| r.status == TrackStatus::Tracked)
            .count();
        assert!(tracked < 20, "{tracked}");
        assert!(out
            .iter()
            .any(|r| r.status == TrackStatus::ForwardBackwardFailure));
    }

    #[test]
    fn degenerate_inputs_give_statuses() {
        let opts = KltOptions::default();
        let mut klt = Klt::new(opts).unwrap();
        // Constant image: no texture.
        let flat = GrayImage::from_fn(64, 48, |_, _| 90);
        let mut p = opts.pyramid(64, 48).unwrap();
        p.build(flat.view()).unwrap();
        let r = klt.track_point(&p, &p, [30.0, 20.0], [30.0, 20.0]).unwrap();
        assert_eq!(r.status, TrackStatus::LowTexture);
        // Points and guesses outside or not finite.
        let tex = BlobTexture::new(8, 64, 48, 10.0);
        let img = tex.render(64, 48, |p| p);
        let mut q = opts.pyramid(64, 48).unwrap();
        q.build(img.view()).unwrap();
        for (pt, g) in [
            ([-1.0, 5.0], [0.0, 5.0]),
            ([64.0, 5.0], [60.0, 5.0]),
            ([f32::NAN, 5.0], [1.0, 5.0]),
            ([10.0, 10.0], [f32::INFINITY, 0.0]),
            ([10.0, 10.0], [1e30, -1e30]),
            ([0.0, 0.0], [-30.0, -30.0]),
        ] {
            let r = klt.track_point(&q, &q, pt, g).unwrap();
            if r.status == TrackStatus::Tracked {
                assert!(r.pos[0] >= 0.0 && r.pos[0] <= 63.0 && r.pos[1] >= 0.0 && r.pos[1] <= 47.0);
            }
        }
        // Features on the border of a textured image: statuses, positions in range if tracked.
        for pt in [[0.0, 0.0], [63.0, 47.0], [0.0, 24.0], [31.5, 47.0]] {
            let r = klt.track_point(&q, &q, pt, pt).unwrap();
            if r.status == TrackStatus::Tracked {
                assert!((r.pos[0] - pt[0]).abs() < 0.05 && (r.pos[1] - pt[1]).abs() < 0.05);
            }
        }
        // Tiny image, smaller than the window, and pyramid levels of 1 px.
        for (w, h) in [(1, 1), (5, 3), (12, 9)] {
            let img = BlobTexture::new(3, w, h, 5.0).render(w, h, |p| p);
            let mut t = opts.pyramid(w, h).unwrap();
            t.build(img.view()).unwrap();
            let r = klt.track_point(&t, &t, [0.0, 0.0], [0.3, 0.2]).unwrap();
            assert!(r.pos[0].is_finite() || r.status != TrackStatus::Tracked);
        }
        // Mismatched inputs are errors.
        let mut out = vec![KltResult::default(); 2];
        assert_eq!(
            klt.track(&q, &q, &[[1.0, 1.0]], None, &mut out),
            Err(TrackError::LengthMismatch)
        );
        assert!(klt.track(&p, &q, &[], None, &mut []).is_err() == (p.size() != q.size()));
        let small = Pyramid::new(64, 48, 3, 2, Downsample::Gaussian5).unwrap();
        assert!(klt
            .track_point(&small, &small, [1.0, 1.0], [1.0, 1.0])
            .is_err());
        assert!(Klt::new(KltOptions { window: 20, ..opts }).is_err());
    }
}
