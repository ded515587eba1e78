//! Real roots of the five-point solver's degree-10 polynomial (step 4 of
//! the `relpose_5pt` module doc): Sturm sequences (the generic recurrence
//! with linear quotients, [`Sturm10`], and a general fallback,
//! [`SturmGeneric`]), bisection on their sign counts from Fujiwara's root
//! bound, and Newton polishing safeguarded by the bracket, with the
//! polynomial split into even and odd parts for two short Horner chains.
//!
//! A module of its own because root isolation is a job separate from the
//! algebra of the essential matrix; it is a child of `relpose_5pt` so that
//! it shares that solver's `madd` (fused multiply-add when `FMA`) and is
//! compiled inside the same target-feature function. All kernels are
//! generic over `const FMA: bool` for that reason.

use super::madd;

/// Leading coefficients of the degree-10 polynomial below this (relative to
/// the largest) are dropped. It must be tiny: a leading coefficient 1e-17
/// times the constant one still puts roots at |z| ~ 50.
pub(super) const LEAD_TOL: f64 = 1e-50;
/// Sturm sequence: a remainder below this (relative) is zero (common factor).
pub(super) const STURM_ZERO_TOL: f64 = 1e-14;
/// Roots are searched in `|z| <= ROOT_LIMIT`.
pub(super) const ROOT_LIMIT: f64 = 1e25;
/// Cap on Sturm evaluations while isolating roots (guarantees termination on
/// numerically inconsistent sign counts).
pub(super) const MAX_STURM_EVALS: usize = 400;
pub(super) const MAX_NEWTON_ITERS: usize = 100;
/// Newton stops after a relative step below this (the error after that
/// step is about its square).
pub(super) const NEWTON_TOL: f64 = 1e-8;

/// Polynomial value, coefficients ascending.
#[inline(always)]
pub(super) fn horner<const FMA: bool>(c: &[f64], x: f64) -> f64 {
    c.iter().rev().fold(0.0, |acc, &a| madd::<FMA>(acc, x, a))
}

/// Number of sign changes in a sequence of (at most 32) values, zeros
/// skipped.
#[inline(always)]
pub(super) fn count_sign_changes(values: &[f64]) -> i32 {
    let mut neg = 0_u32;
    let mut any_zero = false;
    for (k, &v) in values.iter().enumerate() {
        neg |= ((v < 0.0) as u32) << k;
        any_zero |= v == 0.0;
    }
    if !any_zero {
        // Adjacent sign bits that differ.
        let mask = (1_u32 << (values.len() - 1)) - 1;
        return ((neg ^ (neg >> 1)) & mask).count_ones() as i32;
    }
    let mut count = 0;
    let mut prev = 0.0_f64;
    for &v in values {
        if v != 0.0 {
            if prev != 0.0 && (v < 0.0) != (prev < 0.0) {
                count += 1;
            }
            prev = v;
        }
    }
    count
}

/// A Sturm sequence `p_0 = p, p_1 = p', p_{k+1} = -rem(p_{k-1}, p_k)`, each
/// member scaled to a leading coefficient of +-1 (positive scaling keeps the
/// sign counts).
pub(super) trait SturmSequence {
    /// `p_0` (zero-padded, `|leading coefficient| = 1`).
    fn p0(&self) -> &[f64; 11];
    fn degree(&self) -> usize;
    /// Number of sign changes of the sequence at `x`; the number of distinct
    /// real roots in `(a, b]` is `sign_changes(a) - sign_changes(b)`.
    fn sign_changes<const FMA: bool>(&self, x: f64) -> i32;
}

/// The generic case: `p` of degree 10 and every remainder of degree exactly
/// one less, so that `p_k` has degree `10 - k` and each division has a
/// linear quotient `q_1 z + q_0`.
pub(super) struct Sturm10 {
    /// `p_0`, zero-padded.
    p0: [f64; 11],
    /// `rec[k] = [q1, q0, l]` with `p_{k-1} = (q1 z + q0) p_k - l p_{k+1}`
    /// (`k = 1..9`, the division that produced `p_{k+1}`); index 0 unused.
    rec: [[f64; 3]; 10],
    /// `p_9 = c_0 + c_1 z` and `p_10 = d` (constants).
    p9: [f64; 2],
    p10: f64,
}

impl Sturm10 {
    /// `None` when a remainder loses more than one degree (then use
    /// [`SturmGeneric`]).
    #[inline(always)]
    pub(super) fn new<const FMA: bool>(p: &[f64; 11]) -> Option<Self> {
        let inv = 1.0 / p[10].abs();
        let p0: [f64; 11] = std::array::from_fn(|i| p[i] * inv);
        let p1: [f64; 11] = std::array::from_fn(|i| {
            if i < 10 {
                p0[i + 1] * ((i + 1) as f64 / 10.0)
            } else {
                0.0
            }
        });
        // Only the recurrence coefficients and the last two members are
        // kept; each division has compile-time lengths.
        let mut rec = [[0.0; 3]; 10];
        let (a, b) = (p0, p1);
        let (a, b) = (b, sturm_division::<9, FMA>(&a, &b, &mut rec[1])?);
        let (a, b) = (b, sturm_division::<8, FMA>(&a, &b, &mut rec[2])?);
        let (a, b) = (b, sturm_division::<7, FMA>(&a, &b, &mut rec[3])?);
        let (a, b) = (b, sturm_division::<6, FMA>(&a, &b, &mut rec[4])?);
        let (a, b) = (b, sturm_division::<5, FMA>(&a, &b, &mut rec[5])?);
        let (a, b) = (b, sturm_division::<4, FMA>(&a, &b, &mut rec[6])?);
        let (a, b) = (b, sturm_division::<3, FMA>(&a, &b, &mut rec[7])?);
        let (a, b) = (b, sturm_division::<2, FMA>(&a, &b, &mut rec[8])?);
        let (p9, p10) = (b, sturm_division::<1, FMA>(&a, &b, &mut rec[9])?);
        Some(Self {
            p0,
            rec,
            p9: [p9[0], p9[1]],
            p10: p10[0],
        })
    }
}

/// One division of the Sturm sequence: `a` of degree `D + 1` and `b` of
/// degree `D` (leading coefficients +-1, so dividing by `b[D]` is
/// multiplying by it), `r = a - (q1 z + q0) b` of degree `D - 1`
/// (`r[D]`, `r[D + 1]` cancel by construction). Returns `-r / |lead(r)|`
/// and stores `[q1, q0, |lead(r)|]`, so that
/// `a = (q1 z + q0) b - |lead(r)| p_next`. `None` when `r` loses a degree.
#[inline(always)]
pub(super) fn sturm_division<const D: usize, const FMA: bool>(
    a: &[f64; 11],
    b: &[f64; 11],
    rec: &mut [f64; 3],
) -> Option<[f64; 11]> {
    let lb = b[D];
    let q1 = a[D + 1] * lb;
    let q0 = madd::<FMA>(-q1, b[D - 1], a[D]) * lb;
    let mut r = [0.0; 11];
    r[0] = madd::<FMA>(-q0, b[0], a[0]);
    for i in 1..D {
        r[i] = madd::<FMA>(-q0, b[i], madd::<FMA>(-q1, b[i - 1], a[i]));
    }
    let lead = r[D - 1].abs();
    if !(lead > STURM_ZERO_TOL * r_max(&r[..D]) && lead.is_finite()) {
        return None;
    }
    let inv = -1.0 / lead;
    for v in r[..D].iter_mut() {
        *v *= inv;
    }
    *rec = [q1, q0, lead];
    Some(r)
}

impl SturmSequence for Sturm10 {
    fn p0(&self) -> &[f64; 11] {
        &self.p0
    }

    fn degree(&self) -> usize {
        10
    }

    #[inline(always)]
    fn sign_changes<const FMA: bool>(&self, x: f64) -> i32 {
        // The sequence from the bottom up by its three-term recurrence
        // (about 50 flops instead of 66 multiply-adds of direct evaluation).
        let mut v = [0.0; 11];
        v[10] = self.p10;
        v[9] = madd::<FMA>(self.p9[1], x, self.p9[0]);
        for k in (1..10).rev() {
            let [q1, q0, l] = self.rec[k];
            v[k - 1] = madd::<FMA>(madd::<FMA>(q1, x, q0), v[k], -(l * v[k + 1]));
        }
        count_sign_changes(&v)
    }
}

/// Any degree <= 10, with degree drops and early termination (common
/// factors) handled; used when [`Sturm10`] does not apply.
pub(super) struct SturmGeneric {
    poly: [[f64; 11]; 11],
    deg: [usize; 11],
    len: usize,
}

impl SturmGeneric {
    /// `p` ascending with `p[n] != 0`, `1 <= n <= 10`.
    fn new(p: &[f64; 11], n: usize) -> Self {
        let mut s = SturmGeneric {
            poly: [[0.0; 11]; 11],
            deg: [0; 11],
            len: 2,
        };
        let inv = 1.0 / p[n].abs();
        for i in 0..=n {
            s.poly[0][i] = p[i] * inv;
        }
        s.deg[0] = n;
        let inv_d = 1.0 / (n as f64);
        for i in 1..=n {
            s.poly[1][i - 1] = s.poly[0][i] * (i as f64) * inv_d;
        }
        s.deg[1] = n - 1;
        while s.len < 11 && s.deg[s.len - 1] > 0 {
            let k = s.len - 1;
            let (da, db) = (s.deg[k - 1], s.deg[k]);
            let b = s.poly[k];
            let mut r = s.poly[k - 1];
            for i in (db..=da).rev() {
                let q = r[i] / b[db];
                for j in 0..=db {
                    r[i - db + j] -= q * b[j];
                }
            }
            let scale_a = r_max(&s.poly[k - 1][..=da]);
            let scale_r = r_max(&r[..db]);
            if !(scale_r > STURM_ZERO_TOL * scale_a) {
                break; // p_{k-1} and p_k share a factor: the sequence ends.
            }
            let mut dr = db - 1;
            while dr > 0 && r[dr].abs() <= STURM_ZERO_TOL * scale_r {
                dr -= 1;
            }
            let inv = -1.0 / r[dr].abs();
            let next = &mut s.poly[k + 1];
            for i in 0..=dr {
                next[i] = r[i] * inv;
            }
            s.deg[k + 1] = dr;
            s.len += 1;
        }
        s
    }
}

impl SturmSequence for SturmGeneric {
    fn p0(&self) -> &[f64; 11] {
        &self.poly[0]
    }

    fn degree(&self) -> usize {
        self.deg[0]
    }

    fn sign_changes<const FMA: bool>(&self, x: f64) -> i32 {
        let mut values = [0.0; 11];
        for k in 0..self.len {
            values[k] = horner::<FMA>(&self.poly[k][..=self.deg[k]], x);
        }
        count_sign_changes(&values[..self.len])
    }
}

/// `floor(log2(x))` for finite `x > 0` (normal numbers; subnormals give
/// -1023, an under-estimate that only loosens the bound).
pub(super) fn binary_exponent(x: f64) -> i32 {
    ((x.to_bits() >> 52) & 0x7ff) as i32 - 1023
}

pub(super) fn r_max(c: &[f64]) -> f64 {
    c.iter().fold(0.0_f64, |a, v| a.max(v.abs()))
}

/// Real roots of `p` (ascending, degree <= 10), unordered. Returns count.
#[inline(always)]
pub(super) fn real_roots<const FMA: bool>(p: &[f64; 11], roots: &mut [f64; 10]) -> usize {
    let max_c = r_max(p);
    if !(max_c.is_finite() && max_c > 0.0) {
        return 0;
    }
    let mut n = 10;
    while n > 0 && p[n].abs() <= LEAD_TOL * max_c {
        n -= 1;
    }
    if n == 0 {
        return 0;
    }
    if n == 10 {
        if let Some(sturm) = Sturm10::new::<FMA>(p) {
            return isolate_roots::<FMA, _>(&sturm, roots);
        }
    }
    real_roots_generic(p, n, roots)
}

/// [`real_roots`] with [`SturmGeneric`] (rare: degree drops), out of line
/// and without fused multiply-adds.
#[inline(never)]
pub(super) fn real_roots_generic(p: &[f64; 11], n: usize, roots: &mut [f64; 10]) -> usize {
    isolate_roots::<false, _>(&SturmGeneric::new(p, n), roots)
}

/// Bisection on Sturm counts until each interval holds one root, then
/// [`polish_root`].
#[inline(always)]
pub(super) fn isolate_roots<const FMA: bool, S: SturmSequence>(
    sturm: &S,
    roots: &mut [f64; 10],
) -> usize {
    let q = sturm.p0();
    let n = sturm.degree();
    let split = SplitPoly::new(q);
    // Fujiwara's bound |z| <= 2 max_k |q_{n-k}|^(1/k) (q monic up to sign),
    // rounded up to a power of two from the binary exponents (no powf):
    // |q_{n-k}| < 2^(e + 1) gives |q_{n-k}|^(1/k) < 2^ceil((e + 1) / k).
    let mut exp_max = i32::MIN;
    for k in 1..=n {
        let c = q[n - k].abs();
        if c > 0.0 {
            let e = binary_exponent(c) + 1;
            exp_max = exp_max.max(e.div_euclid(k as i32) + i32::from(e.rem_euclid(k as i32) != 0));
        }
    }
    let bound = if exp_max == i32::MIN {
        1.0 // q = z^n: all roots at 0
    } else {
        2.0_f64.powi(exp_max.clamp(-1000, 1000) + 1).min(ROOT_LIMIT)
    };

    // Depth-first bisection. Each stacked interval holds at least one root,
    // and they are disjoint, so ten slots suffice. Isolated simple roots are
    // collected as brackets and polished together afterwards.
    let mut stack = [(0.0, 0.0, 0, 0); 10];
    let mut top = 0;
    let (v_lo, v_hi) = (
        sturm.sign_changes::<FMA>(-bound),
        sturm.sign_changes::<FMA>(bound),
    );
    if v_lo - v_hi > 0 {
        stack[0] = (-bound, bound, v_lo, v_hi);
        top = 1;
    }
    let mut brackets = [Bracket::default(); 10];
    let (mut n_brackets, mut n_direct) = (0, 0);
    let mut evals = 0;
    while top > 0 && n_brackets + n_direct < 10 {
        top -= 1;
        let (a, b, va, vb) = stack[top];
        if va - vb == 1 {
            let (fa, fb) = (split.eval::<FMA>(a), split.eval::<FMA>(b));
            if fb == 0.0 {
                roots[n_direct] = b;
                n_direct += 1;
                continue;
            }
            if (fa < 0.0) != (fb < 0.0) && fa != 0.0 {
                brackets[n_brackets] = Bracket::new::<FMA>(&split, a, b, fa, fb);
                n_brackets += 1;
                continue;
            }
        }
        // Several roots, or one without a sign change (even multiplicity).
        let mid = 0.5 * (a + b);
        if evals >= MAX_STURM_EVALS || !(mid > a && mid < b) || b - a <= 1e-14 * mid.abs() {
            roots[n_direct] = mid;
            n_direct += 1;
            continue;
        }
        evals += 1;
        let vm = sturm.sign_changes::<FMA>(mid);
        // Intervals are (lo, hi]; inconsistent (negative) counts are dropped.
        if vm - vb > 0 && top < 10 {
            stack[top] = (mid, b, vm, vb);
            top += 1;
        }
        if va - vm > 0 && top < 10 {
            stack[top] = (a, mid, va, vm);
            top += 1;
        }
    }
    // Newton on all brackets in lockstep: the iterations of different roots
    // are independent, so their latencies overlap.
    let brackets = &mut brackets[..n_brackets];
    for _ in 0..MAX_NEWTON_ITERS {
        let mut active = false;
        for br in brackets.iter_mut().filter(|br| !br.done) {
            br.step::<FMA>(&split);
            active = true;
        }
        if !active {
            break;
        }
    }
    for (root, br) in roots[n_direct..].iter_mut().zip(brackets.iter()) {
        *root = br.x;
    }
    n_direct + n_brackets
}

/// `q` (degree <= 10) and `q'` split into even and odd parts in `y = x^2`,
/// `q(x) = E(y) + x O(y)`: two short independent Horner chains per
/// polynomial (in SIMD lanes) instead of one of length 11, which roughly
/// halves the latency of each Newton iteration.
pub(super) struct SplitPoly {
    /// `[q_2j, q_2j+1]`.
    q: [[f64; 2]; 6],
    /// `[d_2j, d_2j+1]` with `d_i = (i + 1) q_(i+1)`, the coefficients of `q'`.
    dq: [[f64; 2]; 5],
}

impl SplitPoly {
    pub(super) fn new(q: &[f64; 11]) -> Self {
        let mut d = [0.0; 10];
        for i in 0..10 {
            d[i] = (i + 1) as f64 * q[i + 1];
        }
        Self {
            q: std::array::from_fn(|j| [q[2 * j], if j < 5 { q[2 * j + 1] } else { 0.0 }]),
            dq: std::array::from_fn(|j| [d[2 * j], d[2 * j + 1]]),
        }
    }

    #[inline(always)]
    pub(super) fn eval<const FMA: bool>(&self, x: f64) -> f64 {
        let y = x * x;
        let mut v = [0.0; 2];
        for c in self.q.iter().rev() {
            v = [madd::<FMA>(v[0], y, c[0]), madd::<FMA>(v[1], y, c[1])];
        }
        madd::<FMA>(x, v[1], v[0])
    }

    /// `(q(x), q'(x))`.
    #[inline(always)]
    pub(super) fn eval_with_derivative<const FMA: bool>(&self, x: f64) -> (f64, f64) {
        let y = x * x;
        let mut v = [0.0; 2];
        let mut w = [0.0; 2];
        for c in self.q.iter().rev() {
            v = [madd::<FMA>(v[0], y, c[0]), madd::<FMA>(v[1], y, c[1])];
        }
        for c in self.dq.iter().rev() {
            w = [madd::<FMA>(w[0], y, c[0]), madd::<FMA>(w[1], y, c[1])];
        }
        (madd::<FMA>(x, v[1], v[0]), madd::<FMA>(x, w[1], w[0]))
    }
}

/// Newton's method for the root of `q` in a bracket `(a, b]` where `q`
/// changes sign, safeguarded by bisection of the bracket.
#[derive(Clone, Copy, Default)]
pub(super) struct Bracket {
    /// `q(lo) < 0 < q(hi)` (either order).
    lo: f64,
    hi: f64,
    x: f64,
    f: f64,
    df: f64,
    dx: f64,
    dx_old: f64,
    done: bool,
}

impl Bracket {
    #[inline(always)]
    fn new<const FMA: bool>(q: &SplitPoly, a: f64, b: f64, fa: f64, fb: f64) -> Self {
        let (lo, hi) = if fa < 0.0 { (a, b) } else { (b, a) };
        // Start at the regula falsi point, kept away from the ends.
        let w = (fa / (fa - fb)).clamp(0.05, 0.95);
        let x = a + w * (b - a);
        let (f, df) = q.eval_with_derivative::<FMA>(x);
        Self {
            lo,
            hi,
            x,
            f,
            df,
            dx: (b - a).abs(),
            dx_old: (b - a).abs(),
            done: false,
        }
    }

    /// One iteration; sets `done` on convergence.
    #[inline(always)]
    fn step<const FMA: bool>(&mut self, q: &SplitPoly) {
        let (x, f, df) = (self.x, self.f, self.df);
        if f == 0.0 {
            self.done = true;
            return;
        }
        if f < 0.0 {
            self.lo = x;
        } else {
            self.hi = x;
        }
        // Bisect when Newton would leave the bracket or is not halving the
        // step (slow convergence far from the root).
        let out_of_bracket = ((x - self.hi) * df - f) * ((x - self.lo) * df - f) > 0.0;
        if out_of_bracket || (2.0 * f).abs() > (self.dx_old * df).abs() || !df.is_finite() {
            self.dx_old = self.dx;
            self.dx = 0.5 * (self.hi - self.lo);
            self.x = self.lo + self.dx;
            if self.x == x {
                self.done = true;
                return;
            }
        } else {
            self.dx_old = self.dx;
            self.dx = f / df;
            self.x = x - self.dx;
            // After a small Newton step the error is about its square.
            if self.x == x || self.dx.abs() <= NEWTON_TOL * self.x.abs() {
                self.done = true;
                return;
            }
        }
        (self.f, self.df) = q.eval_with_derivative::<FMA>(self.x);
    }
}
