//! Minimal relative pose of a central (spherical) camera from five bearing
//! correspondences: Nister's five-point algorithm (Nister 2004, "An efficient
//! solution to the five-point relative pose problem") with the degree-10
//! polynomial solved by Sturm sequences, as in PoseLib.
//!
//! Hand-written because no maintained Rust crate provides a fast,
//! allocation-free five-point solver that accepts bearings in any direction
//! (the solver runs inside RANSAC, thousands of times per frame). Everything
//! lives in fixed-size arrays on the stack.
//!
//! # Maths (conventions of the `geometry` module doc)
//! `X_2 = R_2_1 X_1 + t_2_1`, `E = [t_2_1]_x R_2_1`, `b_2^T E b_1 = 0`.
//! Bearings are unit vectors anywhere on the sphere; nothing divides by `z`.
//!
//! 1. **Null space.** With `E` stored row-major as `e` (`e[3i + j] = E_ij`),
//!    each correspondence gives the linear equation `kron(b_2, b_1) . e = 0`
//!    (coefficient of `E_ij` is `b_2[i] b_1[j]`). The 4-dimensional null space
//!    of the 5x9 system is read from a Householder QR of its 9x5 transpose
//!    `A^T = Q R`: the last four columns of `Q`, giving
//!    `E = x X + y Y + z Z + W`. A (near) zero diagonal of `R` means
//!    dependent correspondences (coincident points): no solution.
//! 2. **Cubic constraints.** Every essential matrix satisfies `det(E) = 0`
//!    and the nine trace constraints `2 E E^T E - trace(E E^T) E = 0`. With
//!    the entries of `E` linear polynomials in `(x, y, z)`, these are ten
//!    cubics over the 20 monomials of degree <= 3, expanded with small
//!    coefficient-array products (linear: 4 coefficients `x, y, z, 1`;
//!    quadratic: 10; cubic: 20). Each row is `sum_k quad_k * lin_k`; the
//!    products are written out term by term, two rows at a time in
//!    SIMD-friendly lanes, and checked against index tables built at compile
//!    time from the monomial exponents.
//! 3. **Elimination.** Columns ordered as
//!    `x^3, y^3, x^2y, xy^2, x^2z, x^2, y^2z, y^2, xyz, xy |`
//!    `xz^2, xz, x, yz^2, yz, y, z^3, z^2, z, 1`; Gauss-Jordan with partial
//!    pivoting (each step touching only the columns right of its pivot, with
//!    compile-time widths) gives `[I | C]`, i.e. row `i` reads
//!    `m_i + sum_j C_ij n_j = 0`
//!    (`n_j` the ten monomials right of the bar). The differences
//!    `<k> = <4> - z <5>` (rows `x^2z`, `x^2`), `<l> = <6> - z <7>`
//!    (`y^2z`, `y^2`) and `<m> = <8> - z <9>` (`xyz`, `xy`) cancel the leading
//!    monomials and leave `x * (cubic in z) + y * (cubic in z) + (quartic in z)`:
//!    for rows `(e, f)`,
//!    `p_x(z) = -C_f0 z^3 + (C_e0 - C_f1) z^2 + (C_e1 - C_f2) z + C_e2`,
//!    `p_y(z) = -C_f3 z^3 + (C_e3 - C_f4) z^2 + (C_e4 - C_f5) z + C_e5`,
//!    `p_1(z) = -C_f6 z^4 + (C_e6 - C_f7) z^3 + (C_e7 - C_f8) z^2
//!    + (C_e8 - C_f9) z + C_e9`.
//! 4. **Univariate.** `B(z) [x y 1]^T = 0` with `B` the 3x3 matrix of these
//!    polynomials, so `det B(z)` (degree 3 + 3 + 4 = 10) vanishes at every
//!    solution. The rows of `B` are nearly dependent (coefficient norms ~1e3
//!    whose independent parts are ~1e-1), and expanding the determinant
//!    directly cancels away up to 1e-6 of the root accuracy; a Gram-Schmidt
//!    pass over the rows (constant row operations: same determinant, same
//!    null vectors) first removes that. The real roots of `det B` are isolated
//!    by bisection on Sturm sequence sign counts (`p_0 = p`, `p_1 = p'`,
//!    `p_{k+1} = -rem(p_{k-1}, p_k)`, from Fujiwara's root bound), then
//!    polished by Newton's method safeguarded by the bracket. In the generic
//!    case every quotient is linear, so only the recurrence
//!    `p_{k-1} = (q_k z + r_k) p_k - l_k p_{k+1}` is stored and the whole
//!    sequence is evaluated bottom-up from it (about 50 flops per point
//!    instead of 66 multiply-adds). Newton's iterations are latency-bound,
//!    so `p` is evaluated as `E(x^2) + x O(x^2)` (two short Horner chains in
//!    SIMD lanes) and all brackets are polished in lockstep.
//! 5. **Back-substitution.** For each root, `[x y 1] ~ v`, the largest cross
//!    product of two rows of `B(z)`, and `E = v_0 X + v_1 Y + v_2 (z Z + W)`
//!    (homogeneous, so no division by `v_2`). The rare roots whose `E` still
//!    misses the cubic constraints by more than 1e-10 (near-double roots of
//!    `det B`, whose solutions are nevertheless distinct in `(x, y, z)`) get
//!    a few Gauss-Newton steps on those constraints. `E` is returned with
//!    `||E||_F = sqrt(2)`.
//! 6. **Pose.** [`relpose_5pt`] decomposes each `E` into its four motions
//!    (`essential::motion_from_essential`) and keeps the one with positive
//!    triangulated depths on all five correspondences.
//!
//! On noise-free random scenes (points all around the sphere) the best
//! solution is exact to ~1e-12 degree in the median, and within 1e-6 degree
//! in 99.9% of problems (99.88-99.97% over seeds 21-26 of 10,000 with
//! FMA, 99.90-99.97% without, 99.89-99.96% before the FMA dispatch; the
//! rest are ill-conditioned configurations, errors up to ~1e-5 degree).
//!
//! Cost (`benches/relpose_5pt.rs` problems): the solver is latency-bound
//! chains of multiply-adds (Newton, Horner, the Sturm recurrence, row
//! updates), and Rust never fuses `a * b + c` by itself, so every kernel is
//! generic over `FMA` (see `madd`) and the whole body is compiled twice:
//! once for the baseline target and once inside an `avx2,fma`
//! target-feature function, picked at run time (the CPUID check is cached
//! by the standard library). About 17.7k instructions per `essential_5pt`
//! call with FMA, 24.5k on baseline x86-64 SSE2 (Valgrind instruction
//! counts; baseline split: constraint matrix ~5.4k, elimination ~3.5k,
//! Sturm construction and root isolation ~3k, Newton polishing ~3k, null
//! space ~2.4k, back-substitution ~3.4k, about 5 real roots per problem).
// Index arithmetic mirrors the equations.
#![allow(clippy::needless_range_loop)]

use nalgebra::{Matrix3, Matrix4x3, SMatrix, SVector, Vector3, Vector4};

use crate::geometry::essential::motion_from_essential;
use crate::geometry::triangulate::{cheirality_ok, triangulate_depths};
use crate::geometry::{bearing_is_valid, RelPose};

#[path = "relpose_5pt_roots.rs"]
mod roots;
use roots::{horner, real_roots};

/// At most ten essential matrices satisfy five generic correspondences.
pub const MAX_SOLUTIONS: usize = 10;

/// Coefficients of `x, y, z, 1`.
type Lin = [f64; 4];
/// Coefficients of `x^2, y^2, z^2, xy, xz, yz, x, y, z, 1`.
type Quad = [f64; 10];
/// The ten cubic constraints: `m[constraint][c / 2][c % 2]` is the
/// coefficient of cubic monomial `c` (elimination order, module doc step 3);
/// columns are stored in pairs so that row operations vectorise.
/// 16-byte aligned so that each column pair is one aligned SIMD load.
#[derive(Clone, Copy)]
#[repr(C, align(16))]
struct Constraints([[[f64; 2]; 10]; 10]);

/// A 16-byte aligned value (aligned SIMD memory operands).
#[derive(Clone, Copy)]
#[repr(C, align(16))]
struct Aligned<T>(T);

impl std::ops::Deref for Constraints {
    type Target = [[[f64; 2]; 10]; 10];
    #[inline(always)]
    fn deref(&self) -> &Self::Target {
        &self.0
    }
}

impl std::ops::DerefMut for Constraints {
    #[inline(always)]
    fn deref_mut(&mut self) -> &mut Self::Target {
        &mut self.0
    }
}

#[cfg(test)]
/// Exponents `(x, y, z)` of the linear monomials.
const LIN_EXP: [[u8; 3]; 4] = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]];
#[cfg(test)]
/// Exponents of the quadratic monomials `x^2, y^2, z^2, xy, xz, yz, x, y, z, 1`.
const QUAD_EXP: [[u8; 3]; 10] = [
    [2, 0, 0],
    [0, 2, 0],
    [0, 0, 2],
    [1, 1, 0],
    [1, 0, 1],
    [0, 1, 1],
    [1, 0, 0],
    [0, 1, 0],
    [0, 0, 1],
    [0, 0, 0],
];
#[cfg(test)]
/// Exponents of the cubic monomials in elimination order (module doc, step 3).
const CUBIC_EXP: [[u8; 3]; 20] = [
    [3, 0, 0], // x^3
    [0, 3, 0], // y^3
    [2, 1, 0], // x^2 y
    [1, 2, 0], // x y^2
    [2, 0, 1], // x^2 z
    [2, 0, 0], // x^2
    [0, 2, 1], // y^2 z
    [0, 2, 0], // y^2
    [1, 1, 1], // x y z
    [1, 1, 0], // x y
    [1, 0, 2], // x z^2
    [1, 0, 1], // x z
    [1, 0, 0], // x
    [0, 1, 2], // y z^2
    [0, 1, 1], // y z
    [0, 1, 0], // y
    [0, 0, 3], // z^3
    [0, 0, 2], // z^2
    [0, 0, 1], // z
    [0, 0, 0], // 1
];

#[cfg(test)]
const fn index_of(table: &[[u8; 3]], e: [u8; 3]) -> usize {
    let mut i = 0;
    while i < table.len() {
        if table[i][0] == e[0] && table[i][1] == e[1] && table[i][2] == e[2] {
            return i;
        }
        i += 1;
    }
    panic!("monomial missing from table");
}

#[cfg(test)]
const fn product_exp(a: [u8; 3], b: [u8; 3]) -> [u8; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[cfg(test)]
/// `LIN_LIN[i][j]`: index in [`QUAD_EXP`] of `lin_i * lin_j`.
const LIN_LIN: [[usize; 4]; 4] = {
    let mut t = [[0; 4]; 4];
    let mut i = 0;
    while i < 4 {
        let mut j = 0;
        while j < 4 {
            t[i][j] = index_of(&QUAD_EXP, product_exp(LIN_EXP[i], LIN_EXP[j]));
            j += 1;
        }
        i += 1;
    }
    t
};

#[cfg(test)]
/// `QUAD_LIN[i][j]`: index in [`CUBIC_EXP`] of `quad_i * lin_j`.
const QUAD_LIN: [[usize; 4]; 10] = {
    let mut t = [[0; 4]; 10];
    let mut i = 0;
    while i < 10 {
        let mut j = 0;
        while j < 4 {
            t[i][j] = index_of(&CUBIC_EXP, product_exp(QUAD_EXP[i], LIN_EXP[j]));
            j += 1;
        }
        i += 1;
    }
    t
};

/// A column of `A^T` whose component orthogonal to the previous ones is
/// below this (relative to `|b_1| |b_2|`) makes the correspondences dependent.
const RANK_TOL: f64 = 1e-10;
/// Pivot threshold of the 10x10 elimination. Absolute: the null-space basis
/// is orthonormal, so the constraint coefficients are O(1) (also rejects NaN).
const PIVOT_TOL: f64 = 1e-13;
/// Roots whose essential matrix (unit norm) misses the cubic constraints by
/// more than this are refined by Gauss-Newton (a few percent of them).
const REFINE_TOL: f64 = 1e-10;
const REFINE_ITERS: usize = 3;
/// Refinement stops at a residual below this (rounding level for a unit `E`).
const REFINE_FLOOR: f64 = 1e-14;

/// Every real essential matrix consistent with five correspondences (Frobenius norm sqrt(2)). Returns count.
///
/// `b_2[k]^T E b_1[k] = 0` for the returned `E` (see module doc). Invalid
/// bearings (non-finite, zero) or dependent correspondences give 0.
pub fn essential_5pt(
    b_1: &[Vector3<f64>; 5],
    b_2: &[Vector3<f64>; 5],
    out: &mut [Matrix3<f64>; MAX_SOLUTIONS],
) -> usize {
    if crate::simd::portable_forced() {
        return solve::<false>(b_1, b_2, out);
    }
    #[cfg(target_arch = "x86_64")]
    if fma_available() {
        // SAFETY: the CPU has AVX2 and FMA (checked just above), the only
        // requirement of the target-feature function.
        return unsafe { essential_5pt_fma(b_1, b_2, out) };
    }
    solve::<BASELINE_FMA>(b_1, b_2, out)
}

/// Whether the target's baseline has fused multiply-add: aarch64 does
/// (`fmadd`, no run-time check, `mul_add` is one instruction); baseline
/// x86-64 does not.
const BASELINE_FMA: bool = cfg!(target_arch = "aarch64");

/// Whether the CPU has AVX2 and FMA. The standard library caches the CPUID
/// result, so after the first call this is a relaxed atomic load.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn fma_available() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// [`solve`] compiled for AVX2 with fused multiply-adds (module doc, "Cost").
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn essential_5pt_fma(
    b_1: &[Vector3<f64>; 5],
    b_2: &[Vector3<f64>; 5],
    out: &mut [Matrix3<f64>; MAX_SOLUTIONS],
) -> usize {
    solve::<true>(b_1, b_2, out)
}

/// `a * b + c`, fused (one rounding) when `FMA`. Only instantiated with
/// `FMA = true` inside a function compiled with the `fma` target feature,
/// or on aarch64 (where it is baseline): elsewhere `mul_add` would be a
/// library call.
#[inline(always)]
fn madd<const FMA: bool>(a: f64, b: f64, c: f64) -> f64 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// The body of [`essential_5pt`], with fused multiply-adds when `FMA`.
#[inline(always)]
fn solve<const FMA: bool>(
    b_1: &[Vector3<f64>; 5],
    b_2: &[Vector3<f64>; 5],
    out: &mut [Matrix3<f64>; MAX_SOLUTIONS],
) -> usize {
    if !b_1.iter().chain(b_2.iter()).all(bearing_is_valid) {
        return 0;
    }
    let Some(basis) = null_space::<FMA>(b_1, b_2) else {
        return 0;
    };
    let mut m = constraint_matrix::<FMA>(&basis);
    let Some(c) = eliminate::<FMA>(&mut m) else {
        return 0;
    };
    let mut rows = [
        b_row(&c[0], &c[1]),
        b_row(&c[2], &c[3]),
        b_row(&c[4], &c[5]),
    ];
    orthogonalize_rows::<FMA>(&mut rows);
    let poly = det_b::<FMA>(&rows);
    let mut roots = [0.0; 10];
    let n_roots = real_roots::<FMA>(&poly, &mut roots);

    let mut n = 0;
    for &z in &roots[..n_roots] {
        if let Some(e) = essential_from_root::<FMA>(&basis, &rows, z) {
            out[n] = e;
            n += 1;
        }
    }
    n
}

/// The essential matrix (`||E||_F = sqrt(2)`) of a root `z` of `det B`
/// (module doc, step 5).
#[inline(always)]
fn essential_from_root<const FMA: bool>(
    basis: &[[f64; 9]; 4],
    rows: &[BRow; 3],
    z: f64,
) -> Option<Matrix3<f64>> {
    let eval = |(p_x, p_y, p_1): &BRow| {
        Vector3::new(
            horner::<FMA>(p_x, z),
            horner::<FMA>(p_y, z),
            horner::<FMA>(p_1, z),
        )
    };
    let b = [eval(&rows[0]), eval(&rows[1]), eval(&rows[2])];
    let cands = [b[0].cross(&b[1]), b[0].cross(&b[2]), b[1].cross(&b[2])];
    let mut v = cands[0];
    for c in &cands[1..] {
        if c.norm_squared() > v.norm_squared() {
            v = *c;
        }
    }
    // Null-space coefficients (x, y, z, 1) ~ (v_0, v_1, v_2 z, v_2); unit,
    // so that ||E||_F = 1 (orthonormal basis).
    let a = Vector4::new(v[0], v[1], v[2] * z, v[2]);
    let norm = a.norm();
    if !(norm.is_finite() && norm > f64::MIN_POSITIVE) {
        return None;
    }
    let a = a / norm;
    let mut e = combine::<FMA>(basis, &a);
    let r = essential_residual(&e);
    if r.norm_squared() > REFINE_TOL * REFINE_TOL {
        e = refine_coefficients(basis, &a, &e, &r).1;
    }
    Some(e * std::f64::consts::SQRT_2)
}

/// `E = sum_n a_n B_n` for the null-space basis `B_n` (row-major).
#[inline(always)]
fn combine<const FMA: bool>(basis: &[[f64; 9]; 4], a: &Vector4<f64>) -> Matrix3<f64> {
    Matrix3::from_fn(|i, j| {
        let k = 3 * i + j;
        let s = madd::<FMA>(a[1], basis[1][k], a[0] * basis[0][k]);
        madd::<FMA>(a[3], basis[3][k], madd::<FMA>(a[2], basis[2][k], s))
    })
}

/// `[det E, vec(2 E E^T E - trace(E E^T) E)]`: zero for an essential matrix.
///
/// Written out: `S = E E^T` is symmetric (six dot products instead of
/// nine), and `det E` is the triple product of `E`'s rows; this runs for
/// every root, inside RANSAC. Entries in column-major order.
#[inline(always)]
fn essential_residual(e: &Matrix3<f64>) -> SVector<f64, 10> {
    let row = |i: usize| Vector3::new(e[(i, 0)], e[(i, 1)], e[(i, 2)]);
    let (r_0, r_1, r_2) = (row(0), row(1), row(2));
    let (s_00, s_11, s_22) = (r_0.dot(&r_0), r_1.dot(&r_1), r_2.dot(&r_2));
    let (s_01, s_02, s_12) = (r_0.dot(&r_1), r_0.dot(&r_2), r_1.dot(&r_2));
    let trace = s_00 + s_11 + s_22;
    // Row i of 2 S E - trace E: 2 sum_k s_ik row_k - trace row_i.
    let t_0 = 2.0 * (s_00 * r_0 + s_01 * r_1 + s_02 * r_2) - trace * r_0;
    let t_1 = 2.0 * (s_01 * r_0 + s_11 * r_1 + s_12 * r_2) - trace * r_1;
    let t_2 = 2.0 * (s_02 * r_0 + s_12 * r_1 + s_22 * r_2) - trace * r_2;
    SVector::<f64, 10>::from([
        r_0.dot(&r_1.cross(&r_2)),
        t_0[0],
        t_1[0],
        t_2[0],
        t_0[1],
        t_1[1],
        t_2[1],
        t_0[2],
        t_1[2],
        t_2[2],
    ])
}

/// Gauss-Newton on the essential constraints over the unit null-space
/// coefficients `a` (steps tangent to the unit sphere: the constraints are
/// homogeneous). Used for the rare roots that the univariate elimination
/// leaves inaccurate (near-double roots of the degree-10 polynomial, whose
/// solutions are still well separated in `(x, y, z)`). `e` and `r` are the
/// essential matrix of `a` and its residual. Returns the refined
/// coefficients and their essential matrix, `(a, e)` unchanged unless the
/// residual decreases. Stops once the residual is at the rounding floor
/// ([`REFINE_FLOOR`]), usually after one step (the constraints vanish at
/// the solution, so Gauss-Newton converges quadratically).
fn refine_coefficients(
    basis: &[[f64; 9]; 4],
    a: &Vector4<f64>,
    e: &Matrix3<f64>,
    r: &SVector<f64, 10>,
) -> (Vector4<f64>, Matrix3<f64>) {
    let b: [Matrix3<f64>; 4] = basis.map(|m| Matrix3::from_row_slice(&m));
    // Orthonormal basis of the tangent space: columns m' != m of the
    // Householder reflection sending a to -+e_m.
    let tangent = |a: &Vector4<f64>| {
        let m = a.iamax();
        let mut w = *a;
        w[m] += a[m].signum();
        let scale = 2.0 / w.norm_squared();
        let mut u = Matrix4x3::zeros();
        for (col, i) in (0..4).filter(|&i| i != m).enumerate() {
            for r in 0..4 {
                let delta = if r == i { 1.0 } else { 0.0 };
                u[(r, col)] = delta - scale * w[r] * w[i];
            }
        }
        u
    };
    let (mut cur, mut e, mut r) = (*a, *e, *r);
    let mut best_res = r.norm();
    for _ in 0..REFINE_ITERS {
        if best_res <= REFINE_FLOOR {
            break;
        }
        let eet = e * e.transpose();
        let ete = e.transpose() * e;
        let tr = eet.trace();
        // d det(E)[D] = sum_ij cof(E)_ij D_ij; cof(E) has rows r_1 x r_2, ...
        let (r0, r1, r2) = (e.row(0), e.row(1), e.row(2));
        let cof = Matrix3::from_rows(&[r1.cross(&r2), r2.cross(&r0), r0.cross(&r1)]);
        let mut jac = SMatrix::<f64, 10, 4>::zeros();
        for (n, d) in b.iter().enumerate() {
            jac[(0, n)] = cof.dot(d);
            let dt =
                2.0 * (d * ete + e * d.transpose() * e + eet * d) - (2.0 * e.dot(d)) * e - tr * d;
            for (k, v) in dt.iter().enumerate() {
                jac[(k + 1, n)] = *v;
            }
        }
        let u = tangent(&cur);
        let j_t = jac * u;
        let Some(chol) = (j_t.transpose() * j_t).cholesky() else {
            break;
        };
        let step = chol.solve(&(-(j_t.transpose() * r)));
        let next = (cur + u * step).normalize();
        let e_next = combine::<false>(basis, &next);
        let r_next = essential_residual(&e_next);
        let res = r_next.norm();
        if !(res < best_res) {
            break;
        }
        (cur, e, r) = (next, e_next, r_next);
        best_res = res;
    }
    (cur, e)
}

/// Relative poses: each real E decomposed, keeping the candidate whose triangulated depths are positive on
/// all five points (unit translation). Returns count.
pub fn relpose_5pt(
    b_1: &[Vector3<f64>; 5],
    b_2: &[Vector3<f64>; 5],
    out: &mut [RelPose; MAX_SOLUTIONS],
) -> usize {
    let mut essentials = [Matrix3::zeros(); MAX_SOLUTIONS];
    let n_e = essential_5pt(b_1, b_2, &mut essentials);
    poses_from_essentials(&essentials[..n_e], b_1, b_2, out)
}

/// The motions of [`relpose_5pt`] from its essential matrices.
fn poses_from_essentials(
    essentials: &[Matrix3<f64>],
    b_1: &[Vector3<f64>; 5],
    b_2: &[Vector3<f64>; 5],
    out: &mut [RelPose; MAX_SOLUTIONS],
) -> usize {
    let mut cands = [RelPose::identity(); 4];
    let mut n = 0;
    for e in essentials {
        if motion_from_essential(e, &mut cands) != 4 {
            continue;
        }
        if let Some(c) = select_in_front(&cands, b_1, b_2) {
            out[n] = c;
            n += 1;
        }
    }
    n
}

/// The candidate of `motion_from_essential` with all five points in front
/// of both cameras. The depths of point 0 under `(R_a, t)` pick it: negating
/// `t` negates both depths, so `(+, +)` means `(R_a, t)`, `(-, -)` means
/// `(R_a, -t)`, and mixed signs mean the twisted pair `R_b` (same rule). The
/// other points only confirm. All candidates are tried when point 0 has no
/// depth (parallel rays).
fn select_in_front(
    cands: &[RelPose; 4],
    b_1: &[Vector3<f64>; 5],
    b_2: &[Vector3<f64>; 5],
) -> Option<RelPose> {
    let sign_pattern = |c: &RelPose| {
        triangulate_depths(c, &b_1[0], &b_2[0]).map(|(l_1, l_2)| {
            if l_1 > 0.0 && l_2 > 0.0 {
                Some(0)
            } else if l_1 < 0.0 && l_2 < 0.0 {
                Some(1)
            } else {
                None
            }
        })
    };
    let all_in_front = |c: &RelPose| b_1.iter().zip(b_2).all(|(p, q)| cheirality_ok(c, p, q));
    let chosen = match sign_pattern(&cands[0]) {
        Some(Some(i)) => i,
        Some(None) => match sign_pattern(&cands[2]) {
            Some(Some(i)) => 2 + i,
            Some(None) => return None,
            None => return cands.iter().copied().find(all_in_front),
        },
        None => return cands.iter().copied().find(all_in_front),
    };
    let c = &cands[chosen];
    b_1[1..]
        .iter()
        .zip(&b_2[1..])
        .all(|(p, q)| cheirality_ok(c, p, q))
        .then_some(*c)
}

/// Orthonormal basis `X, Y, Z, W` (row-major 3x3 each) of the null space of
/// the 5x9 epipolar system, by Householder QR of its transpose.
#[inline(always)]
fn null_space<const FMA: bool>(
    b_1: &[Vector3<f64>; 5],
    b_2: &[Vector3<f64>; 5],
) -> Option<[[f64; 9]; 4]> {
    // Columns of A^T, each scaled to unit norm.
    let mut a = [[0.0; 9]; 5];
    for k in 0..5 {
        let s = 1.0 / (b_1[k].norm() * b_2[k].norm());
        for i in 0..3 {
            for j in 0..3 {
                a[k][3 * i + j] = b_2[k][i] * b_1[k][j] * s;
            }
        }
    }
    // Householder vectors v_k (zero above k) with H_k = I - beta_k v_k v_k^T.
    // All loops run over the full length 9 (the zeros make that exact), so
    // they unroll and vectorise.
    let mut v = [[0.0; 9]; 5];
    let mut beta = [0.0; 5];
    for k in 0..5 {
        let mut w = a[k];
        for x in w[..k].iter_mut() {
            *x = 0.0;
        }
        let norm = dot9::<FMA>(&w, &w).sqrt();
        if !(norm > RANK_TOL) {
            return None;
        }
        let alpha = if w[k] > 0.0 { -norm } else { norm };
        // v^T v = 2 norm (norm + |a_kk|).
        beta[k] = 1.0 / (norm * (norm + w[k].abs()));
        w[k] -= alpha;
        for j in k + 1..5 {
            let d = beta[k] * dot9::<FMA>(&w, &a[j]);
            for i in 0..9 {
                a[j][i] = madd::<FMA>(-d, w[i], a[j][i]);
            }
        }
        v[k] = w;
    }
    // Q e_j = H_0 H_1 ... H_4 e_j for j = 5..8.
    let mut basis = [[0.0; 9]; 4];
    for (q, col) in basis.iter_mut().zip(5..9) {
        q[col] = 1.0;
        for k in (0..5).rev() {
            let d = beta[k] * dot9::<FMA>(&v[k], q);
            for i in 0..9 {
                q[i] = madd::<FMA>(-d, v[k][i], q[i]);
            }
        }
    }
    Some(basis)
}

/// Dot product of 9-vectors, summed as a tree (short dependency chain).
#[inline(always)]
fn dot9<const FMA: bool>(a: &[f64; 9], b: &[f64; 9]) -> f64 {
    let p = |i: usize| madd::<FMA>(a[i + 1], b[i + 1], a[i] * b[i]);
    madd::<FMA>(a[8], b[8], (p(0) + p(2)) + (p(4) + p(6)))
}

/// Product of linear polynomials (terms from `LIN_LIN`, written out so the
/// compiler keeps everything in registers; checked against the table in the
/// tests).
#[inline(always)]
fn mul_lin_lin<const FMA: bool>(a: &Lin, b: &Lin) -> Quad {
    let m = |i: usize, j: usize| madd::<FMA>(a[i], b[j], a[j] * b[i]);
    [
        a[0] * b[0],
        a[1] * b[1],
        a[2] * b[2],
        m(0, 1),
        m(0, 2),
        m(1, 2),
        m(0, 3),
        m(1, 3),
        m(2, 3),
        a[3] * b[3],
    ]
}

/// Two polynomials side by side: `[coefficient][lane]`.
type Pair<const N: usize> = [[f64; 2]; N];

/// Two quadratic-times-linear products at once, added to `acc` when given
/// (lanes; the compiler vectorises them). Terms from `QUAD_LIN`, written
/// out; checked against the table in the tests. Result
/// `[cubic monomial][lane]`.
#[inline(always)]
fn mul_quad_lin2<const FMA: bool>(acc: Option<&Pair<20>>, a: &Pair<10>, b: &Pair<4>) -> Pair<20> {
    let fma2 = |acc: [f64; 2], x: &[f64; 2], y: &[f64; 2]| {
        [
            madd::<FMA>(x[0], y[0], acc[0]),
            madd::<FMA>(x[1], y[1], acc[1]),
        ]
    };
    // First term of monomial `c`: a product, or a multiply-add onto `acc`.
    let first = |c: usize, x: &[f64; 2], y: &[f64; 2]| match acc {
        Some(acc) => fma2(acc[c], x, y),
        None => [x[0] * y[0], x[1] * y[1]],
    };
    [
        first(0, &a[0], &b[0]),
        first(1, &a[1], &b[1]),
        fma2(first(2, &a[0], &b[1]), &a[3], &b[0]),
        fma2(first(3, &a[1], &b[0]), &a[3], &b[1]),
        fma2(first(4, &a[0], &b[2]), &a[4], &b[0]),
        fma2(first(5, &a[0], &b[3]), &a[6], &b[0]),
        fma2(first(6, &a[1], &b[2]), &a[5], &b[1]),
        fma2(first(7, &a[1], &b[3]), &a[7], &b[1]),
        fma2(fma2(first(8, &a[3], &b[2]), &a[4], &b[1]), &a[5], &b[0]),
        fma2(fma2(first(9, &a[3], &b[3]), &a[6], &b[1]), &a[7], &b[0]),
        fma2(first(10, &a[2], &b[0]), &a[4], &b[2]),
        fma2(fma2(first(11, &a[4], &b[3]), &a[6], &b[2]), &a[8], &b[0]),
        fma2(first(12, &a[6], &b[3]), &a[9], &b[0]),
        fma2(first(13, &a[2], &b[1]), &a[5], &b[2]),
        fma2(fma2(first(14, &a[5], &b[3]), &a[7], &b[2]), &a[8], &b[1]),
        fma2(first(15, &a[7], &b[3]), &a[9], &b[1]),
        first(16, &a[2], &b[2]),
        fma2(first(17, &a[2], &b[3]), &a[8], &b[2]),
        fma2(first(18, &a[8], &b[3]), &a[9], &b[2]),
        first(19, &a[9], &b[3]),
    ]
}

/// The ten cubic constraints (rows: the nine entries of
/// `2 E E^T E - trace(E E^T) E`, then `det E`) over `CUBIC_EXP`.
#[inline(always)]
fn constraint_matrix<const FMA: bool>(basis: &[[f64; 9]; 4]) -> Constraints {
    let mut e = [[[0.0; 4]; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            for n in 0..4 {
                e[i][j][n] = basis[n][3 * i + j];
            }
        }
    }
    // S = E E^T (symmetric).
    let mut s = [[[0.0; 10]; 3]; 3];
    for i in 0..3 {
        for j in i..3 {
            let mut acc = mul_lin_lin::<FMA>(&e[i][0], &e[j][0]);
            for k in 1..3 {
                let p = mul_lin_lin::<FMA>(&e[i][k], &e[j][k]);
                for (a, b) in acc.iter_mut().zip(&p) {
                    *a += b;
                }
            }
            s[i][j] = acc;
            s[j][i] = acc;
        }
    }
    // Q = 2 S - trace(S) I.
    let mut q = s;
    for i in 0..3 {
        for j in 0..3 {
            for c in 0..10 {
                q[i][j][c] *= 2.0;
            }
        }
    }
    for c in 0..10 {
        let trace = s[0][0][c] + s[1][1][c] + s[2][2][c];
        for i in 0..3 {
            q[i][i][c] -= trace;
        }
    }
    // det E = sum_k E_0k cof_0k.
    let mut minors = [[0.0; 10]; 3];
    for k in 0..3 {
        let (k1, k2) = ((k + 1) % 3, (k + 2) % 3);
        let p = mul_lin_lin::<FMA>(&e[1][k1], &e[2][k2]);
        let n = mul_lin_lin::<FMA>(&e[1][k2], &e[2][k1]);
        for c in 0..10 {
            minors[k][c] = p[c] - n[c];
        }
    }
    // Every row is sum_k quad_k * lin_k: row 3i + j of Q E has Q_ik and
    // E_kj, row 9 (det) has cof_0k and E_0k. Rows are computed in pairs, each
    // pair a separate instance (all indices compile-time constants).
    let mut m = Constraints([[[0.0; 2]; 10]; 10]);
    row_pair::<0, FMA>(&q, &minors, &e, &mut m);
    row_pair::<1, FMA>(&q, &minors, &e, &mut m);
    row_pair::<2, FMA>(&q, &minors, &e, &mut m);
    row_pair::<3, FMA>(&q, &minors, &e, &mut m);
    row_pair::<4, FMA>(&q, &minors, &e, &mut m);
    m
}

/// Term `k` of rows `2P`, `2P + 1`: `(quad_k * lin_k)` of both rows.
#[inline(always)]
fn quad_lin_term<const P: usize, const FMA: bool>(
    q: &[[Quad; 3]; 3],
    minors: &[Quad; 3],
    e: &[[Lin; 3]; 3],
    k: usize,
    acc: Option<&Pair<20>>,
) -> Pair<20> {
    let (r0, r1) = (2 * P, 2 * P + 1);
    let quad = |r: usize| if r < 9 { &q[r / 3][k] } else { &minors[k] };
    let lin = |r: usize| if r < 9 { &e[k][r % 3] } else { &e[0][k] };
    let (qa, qb) = (quad(r0), quad(r1));
    let (la, lb) = (lin(r0), lin(r1));
    let a: Aligned<Pair<10>> = Aligned(std::array::from_fn(|n| [qa[n], qb[n]]));
    let b: Aligned<Pair<4>> = Aligned(std::array::from_fn(|n| [la[n], lb[n]]));
    mul_quad_lin2::<FMA>(acc, &a.0, &b.0)
}

/// Rows `2P` and `2P + 1` of the constraint matrix.
#[inline(always)]
fn row_pair<const P: usize, const FMA: bool>(
    q: &[[Quad; 3]; 3],
    minors: &[Quad; 3],
    e: &[[Lin; 3]; 3],
    m: &mut Constraints,
) {
    let (r0, r1) = (2 * P, 2 * P + 1);
    let term = |k: usize, acc: Option<&Pair<20>>| quad_lin_term::<P, FMA>(q, minors, e, k, acc);
    // Terms 1 and 2 multiply-added onto term 0.
    let mut acc = term(0, None);
    acc = term(1, Some(&acc));
    acc = term(2, Some(&acc));
    for c in 0..20 {
        m[r0][c / 2][c % 2] = acc[c][0];
        m[r1][c / 2][c % 2] = acc[c][1];
    }
}

/// Gauss-Jordan with partial pivoting of the left 10x10 block to the
/// identity; returns rows 4..9 of `C` in `[I | C]` (`c[r - 4][j]`).
///
/// Rows are never swapped: the pivot of step `k` is the largest entry of
/// column `k` among the rows not yet used as pivots, and row `order[k]`
/// plays the role of row `k` of `[I | C]`. Only the rows that end up as rows
/// 4..9 of `C` are fully reduced; the pivots of steps 0..3 are reduced
/// forward only (they are needed just as pivots). Step `k` updates only the
/// column pairs right of column `k` (entries left of it are never read
/// again), with compile-time widths. (Gauss-Jordan rather than LU with
/// back-substitution: the same flops here, and measurably more accurate on
/// the ill-conditioned tail.) `None` when the block is (numerically)
/// singular.
#[inline(always)]
fn eliminate<const FMA: bool>(m: &mut Constraints) -> Option<[[f64; 10]; 6]> {
    let mut order = [0; 10];
    let mut used = [false; 10];
    let mut frozen = [false; 10];
    let ok = gj_step::<0, FMA>(m, &mut used, &mut frozen, &mut order)
        && gj_step::<1, FMA>(m, &mut used, &mut frozen, &mut order)
        && gj_step::<2, FMA>(m, &mut used, &mut frozen, &mut order)
        && gj_step::<3, FMA>(m, &mut used, &mut frozen, &mut order)
        && gj_step::<4, FMA>(m, &mut used, &mut frozen, &mut order)
        && gj_step::<5, FMA>(m, &mut used, &mut frozen, &mut order)
        && gj_step::<6, FMA>(m, &mut used, &mut frozen, &mut order)
        && gj_step::<7, FMA>(m, &mut used, &mut frozen, &mut order)
        && gj_step::<8, FMA>(m, &mut used, &mut frozen, &mut order)
        && gj_step::<9, FMA>(m, &mut used, &mut frozen, &mut order);
    if !ok {
        return None;
    }
    let mut c = [[0.0; 10]; 6];
    for (r, out) in c.iter_mut().enumerate() {
        let row = &m[order[r + 4]];
        for j in 0..10 {
            out[j] = row[5 + j / 2][j % 2];
        }
    }
    Some(c)
}

/// Step `K` of [`eliminate`]: pick the pivot row, normalise it, subtract it
/// from the other rows that are not frozen. `false` when no pivot exceeds
/// [`PIVOT_TOL`].
#[inline(always)]
fn gj_step<const K: usize, const FMA: bool>(
    m: &mut Constraints,
    used: &mut [bool; 10],
    frozen: &mut [bool; 10],
    order: &mut [usize; 10],
) -> bool {
    let (kp, kl) = (K / 2, K % 2);
    // First column pair still read after this step.
    let start = K.div_ceil(2);
    let mut p = 10;
    let mut best = PIVOT_TOL;
    for r in 0..10 {
        let v = m[r][kp][kl].abs();
        if !used[r] && v > best {
            best = v;
            p = r;
        }
    }
    if p == 10 {
        return false; // singular (or NaN)
    }
    used[p] = true;
    frozen[p] = K < 4;
    order[K] = p;
    let inv = 1.0 / m[p][kp][kl];
    let mut pivot = m[p];
    for pair in pivot[start..].iter_mut() {
        *pair = [pair[0] * inv, pair[1] * inv];
    }
    m[p] = pivot;
    for (r, row) in m.iter_mut().enumerate() {
        if r == p || frozen[r] {
            continue;
        }
        let f = row[kp][kl];
        for i in start..10 {
            row[i] = [
                madd::<FMA>(-f, pivot[i][0], row[i][0]),
                madd::<FMA>(-f, pivot[i][1], row[i][1]),
            ];
        }
    }
    true
}

/// A row `(p_x, p_y, p_1)` of `B(z)`, coefficients ascending in `z`.
type BRow = ([f64; 4], [f64; 4], [f64; 5]);

#[inline(always)]
fn row_dot<const FMA: bool>(a: &BRow, b: &BRow) -> f64 {
    let mut d = [0.0; 3];
    for i in 0..4 {
        d[0] = madd::<FMA>(a.0[i], b.0[i], d[0]);
        d[1] = madd::<FMA>(a.1[i], b.1[i], d[1]);
        d[2] = madd::<FMA>(a.2[i], b.2[i], d[2]);
    }
    madd::<FMA>(a.2[4], b.2[4], d[2]) + (d[0] + d[1])
}

/// `a -= s b`.
#[inline(always)]
fn row_sub_scaled<const FMA: bool>(a: &mut BRow, s: f64, b: &BRow) {
    for i in 0..4 {
        a.0[i] = madd::<FMA>(-s, b.0[i], a.0[i]);
        a.1[i] = madd::<FMA>(-s, b.1[i], a.1[i]);
    }
    for i in 0..5 {
        a.2[i] = madd::<FMA>(-s, b.2[i], a.2[i]);
    }
}

/// Gram-Schmidt of the rows of `B` as coefficient vectors (constant row
/// operations, so `det B(z)` and the null vectors are unchanged). The rows
/// are typically nearly dependent (norms ~1e3 shrinking to ~1e-1), and the
/// determinant expansion of the orthogonalised rows avoids the cancellation
/// that otherwise costs up to 1e-6 in the roots.
#[inline(always)]
fn orthogonalize_rows<const FMA: bool>(rows: &mut [BRow; 3]) {
    let mut n2 = [
        row_dot::<FMA>(&rows[0], &rows[0]),
        row_dot::<FMA>(&rows[1], &rows[1]),
        row_dot::<FMA>(&rows[2], &rows[2]),
    ];
    // Largest row first.
    let first = if n2[0] >= n2[1] && n2[0] >= n2[2] {
        0
    } else if n2[1] >= n2[2] {
        1
    } else {
        2
    };
    rows.swap(0, first);
    n2.swap(0, first);
    if !(n2[0] > 0.0) {
        return;
    }
    for pass in 0..GS_PASSES {
        let _ = pass;
        for i in 1..3 {
            for j in 0..i {
                let nj = row_dot::<FMA>(&rows[j], &rows[j]);
                if nj > 0.0 {
                    let (head, tail) = rows.split_at_mut(i);
                    let s = row_dot::<FMA>(&tail[0], &head[j]) / nj;
                    row_sub_scaled::<FMA>(&mut tail[0], s, &head[j]);
                }
            }
        }
    }
}
const GS_PASSES: usize = 1;

/// Row of `B(z)` from the rows `e` and `f = e + 1` of `C` (module doc,
/// step 3): `(p_x, p_y, p_1)`, coefficients ascending in `z`.
fn b_row(e: &[f64; 10], f: &[f64; 10]) -> BRow {
    let ce = |j: usize| e[j];
    let cf = |j: usize| f[j];
    (
        [ce(2), ce(1) - cf(2), ce(0) - cf(1), -cf(0)],
        [ce(5), ce(4) - cf(5), ce(3) - cf(4), -cf(3)],
        [ce(9), ce(8) - cf(9), ce(7) - cf(8), ce(6) - cf(7), -cf(6)],
    )
}

/// `acc + s a b` for polynomials (ascending coefficients), `s = +-1`;
/// `C >= A + B - 1`.
#[inline(always)]
fn poly_mul_add<const A: usize, const B: usize, const C: usize, const FMA: bool>(
    mut acc: [f64; C],
    s: f64,
    a: &[f64; A],
    b: &[f64; B],
) -> [f64; C] {
    debug_assert!(A + B - 1 <= C);
    for i in 0..A {
        let sa = s * a[i];
        for j in 0..B {
            acc[i + j] = madd::<FMA>(sa, b[j], acc[i + j]);
        }
    }
    acc
}

/// `det B(z)` by cofactor expansion along the first row; degree 10.
#[inline(always)]
fn det_b<const FMA: bool>(rows: &[BRow; 3]) -> [f64; 11] {
    let (k_x, k_y, k_1) = &rows[0];
    let (l_x, l_y, l_1) = &rows[1];
    let (m_x, m_y, m_1) = &rows[2];
    let pm = |acc, s, a, b| poly_mul_add::<4, 5, 8, FMA>(acc, s, a, b);
    let c_x = pm(pm([0.0; 8], 1.0, l_y, m_1), -1.0, m_y, l_1);
    let c_y = pm(pm([0.0; 8], 1.0, m_x, l_1), -1.0, l_x, m_1);
    let c_1 = poly_mul_add::<4, 4, 7, FMA>([0.0; 7], 1.0, l_x, m_y);
    let c_1 = poly_mul_add::<4, 4, 7, FMA>(c_1, -1.0, l_y, m_x);
    let out = poly_mul_add::<4, 8, 11, FMA>([0.0; 11], 1.0, k_x, &c_x);
    let out = poly_mul_add::<4, 8, 11, FMA>(out, 1.0, k_y, &c_y);
    poly_mul_add::<5, 7, 11, FMA>(out, 1.0, k_1, &c_1)
}

#[cfg(test)]
#[path = "relpose_5pt_tests.rs"]
mod tests;
