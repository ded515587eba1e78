//! Levenberg-Marquardt refinement of a central (spherical) relative pose
//! `(R_2_1, t_2_1 on the unit sphere)` on bearing correspondences (the
//! paper's Sec. IV-A step 3, on the angular error by default), plus the
//! rotation-only fit used to flag pure rotations.
//!
//! # Parameterisation (5 dof)
//! - Rotation, **left** perturbation in frame 2: `R <- exp([d_rot]_x) R`.
//! - Translation on the unit sphere: `t <- normalize(t + B d_t)` with the
//!   orthonormal tangent basis `B = [u v]` of [`tangent_basis`]`(t)` (3x2,
//!   `u, v` orthogonal to `t`, `v = t x u`).
//!
//! The information matrix returned uses this order: `(d_rot, d_t)`.
//!
//! # Residuals and analytic Jacobians
//! With `p = R b_1`, `m = b_2 x t`, `n_1 = t x p` (`= E b_1`),
//! `n_2 = R^T m` (`= E^T b_2`) and `e = b_2 . n_1 = p . m`:
//! - `de/d_rot = (p x m)^T`, `de/d t = (p x b_2)^T` (then times `B`),
//! - `dn_1/d_rot = (t.p) I - p t^T`, `dn_1/d t = -[p]_x`,
//! - `dn_2/d_rot = R^T [m]_x`, `dn_2/d t = R^T [b_2]_x`.
//!
//! **Angular** error, one residual per correspondence:
//! `r = e w`, `w = sqrt(1/q_1 + 1/q_2)`, `q_1 = |n_1|^2`, `q_2 = |m|^2`
//! (`|n_2| = |m|`), so `r^2` is [`angular_error_sq`]. Then
//! `dr = w de - e / (2 w) (dq_1 / q_1^2 + dq_2 / q_2^2)` with
//! `dq_1/d_rot = 2 (t.p) n_1^T` (since `n_1 . p = 0`),
//! `dq_1/d t = 2 (p x n_1)^T`, `dq_2/d_rot = 0`, `dq_2/d t = -2 (b_2 x m)^T`.
//!
//! **Paper** error, two residuals per correspondence: `r_k = e / s_k`,
//! `s_k = |P n_k|`, `P = diag(1, 1, 0)`, so `r_1^2 + r_2^2` is
//! [`paper_geometric_error_sq`]; `dr_k = de / s_k - e / s_k^3 (P n_k)^T dn_k`.
//!
//! # Robust loss and Levenberg-Marquardt
//! The loss acts on the squared error `s` of a correspondence (`rho(s)`,
//! [`RobustLoss`]); iteratively reweighted Gauss-Newton with weights
//! `rho'(s)`: `H = sum rho' J^T J`, `g = sum rho' J^T r`, step
//! `(H + lambda diag(H)) delta = -g`, accepted when the robust cost
//! decreases (the shared engine `lm`, settings [`lm_settings`]; the loss is
//! `robust_loss`). The information matrix is `H / sigma^2` at the optimum, with
//! `sigma^2 = sum s / (N - 5)` the residual variance (`N` residuals).
//!
//! Hand-written: a 5x5 problem with analytic Jacobians, run several times
//! per frame inside RANSAC; a general solver crate would allocate and use
//! numeric derivatives.
use nalgebra::{Matrix3, Matrix3x2, Rotation3, SMatrix, SVector, Vector2, Vector3};

use crate::geometry::epipolar_error::EpipolarError;
#[cfg(doc)]
use crate::geometry::epipolar_error::{angular_error_sq, paper_geometric_error_sq};
use crate::geometry::lm::{self, LmProblem, LmSettings, NonFiniteStep, StepSolve, StepTrial};
use crate::geometry::robust_loss::RobustLoss;
use crate::geometry::{EstimateError, RelPose};

/// Options of [`refine_central`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CentralRefineOptions {
    pub error: EpipolarError,
    pub loss: RobustLoss,
    pub max_iterations: usize,
    /// Stop when the relative cost decrease of an accepted step is below this.
    pub function_tolerance: f64,
    /// Stop when the step norm (radians) is below this.
    pub step_tolerance: f64,
}

impl Default for CentralRefineOptions {
    fn default() -> Self {
        Self {
            error: EpipolarError::Angular,
            loss: RobustLoss::Trivial,
            max_iterations: 20,
            function_tolerance: 1e-10,
            step_tolerance: 1e-10,
        }
    }
}

/// Result of [`refine_central`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CentralRefinement {
    /// Refined pose, unit translation.
    pub pose: RelPose,
    /// Robust cost `sum rho(s)` at the result (radians^2).
    pub cost: f64,
    pub initial_cost: f64,
    /// Accepted plus rejected LM steps.
    pub iterations: usize,
    /// Correspondences that contributed (masked in, finite residual).
    pub num_used: usize,
    /// `J^T W J` at the result over `(d_rot, d_t)` (module doc).
    pub jtj: SMatrix<f64, 5, 5>,
    /// Residual variance `sum s / (N - 5)` (radians^2).
    pub residual_variance: f64,
}

impl CentralRefinement {
    /// `J^T W J / sigma^2`; zero when the variance is not positive.
    pub fn information(&self) -> SMatrix<f64, 5, 5> {
        if self.residual_variance > 0.0 && self.residual_variance.is_finite() {
            self.jtj / self.residual_variance
        } else {
            SMatrix::zeros()
        }
    }
}

/// Orthonormal tangent basis `[u v]` of the unit sphere at `t` (`v = t x u`),
/// deterministic in `t`. `t` must be unit.
pub fn tangent_basis(t: &Vector3<f64>) -> Matrix3x2<f64> {
    // Axis least aligned with t.
    let a = t.abs();
    let axis = if a.x <= a.y && a.x <= a.z {
        Vector3::x()
    } else if a.y <= a.z {
        Vector3::y()
    } else {
        Vector3::z()
    };
    let u = t.cross(&axis).normalize();
    let v = t.cross(&u);
    Matrix3x2::from_columns(&[u, v])
}

/// The information `I` over `(d_rot, d_t)` of a pose with unit translation
/// `t`, expressed at the same rotation with the reversed translation `-t`.
///
/// Both poses have the same cost (every epipolar residual only changes
/// sign), and a step `d` at `t` moves `-t` by `-B(t) d = B(-t) M d` with
/// `M = -B(-t)^T B(t)` (2x2 orthogonal: both bases span the plane normal to
/// `t`; for [`tangent_basis`] `M = diag(1, -1)`). With `T = diag(I_3, M)`
/// the information at `-t` is `T I T^T`: the cross terms between the
/// rotation and the second direction component, and between the two
/// direction components, change sign.
pub fn information_at_reversed_translation(
    information: &SMatrix<f64, 5, 5>,
    t: &Vector3<f64>,
) -> SMatrix<f64, 5, 5> {
    let m = -tangent_basis(&-t).transpose() * tangent_basis(t);
    let mut tr = SMatrix::<f64, 5, 5>::identity();
    tr.fixed_view_mut::<2, 2>(3, 3).copy_from(&m);
    tr * information * tr.transpose()
}

/// Accumulated normal equations at one pose.
struct Normal {
    cost: f64,
    sum_sq: f64,
    num_used: usize,
    num_residuals: usize,
    h: SMatrix<f64, 5, 5>,
    g: SVector<f64, 5>,
}

/// Jacobian row and residual of the angular error (see module doc).
/// Returns `None` at an epipole. Unit bearings; `basis` orthogonal to `t`.
///
/// Uses `p x n_1 = t - p (p.t)` and `b_2 x m = b_2 (b_2.t) - t` (unit `p`,
/// `b_2`) and `u.t = v.t = 0` to shorten the translation part:
/// `u.(p x n_1) = -(p.t)(u.p)`, `u.(b_2 x m) = (b_2.t)(u.b_2)`.
#[inline(always)]
pub(crate) fn angular_residual(
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
    basis: &Matrix3x2<f64>,
    b_1: &Vector3<f64>,
    b_2: &Vector3<f64>,
) -> Option<(f64, SVector<f64, 5>)> {
    let p = r * b_1;
    let m = b_2.cross(t);
    let n_1 = t.cross(&p);
    let e = p.dot(&m);
    let q_1 = n_1.norm_squared();
    let q_2 = m.norm_squared();
    if !(q_1 > 1e-300 && q_2 > 1e-300) {
        return None;
    }
    let iq_1 = 1.0 / q_1;
    let iq_2 = 1.0 / q_2;
    let w2 = iq_1 + iq_2;
    let w = w2.sqrt();
    let res = e * w;
    // k = -e / w; the dq terms carry k / q^2.
    let k = -res / w2;
    let k_1 = k * iq_1 * iq_1;
    let k_2 = k * iq_2 * iq_2;
    let pt = p.dot(t);
    let j_rot = p.cross(&m) * w + n_1 * (k_1 * pt);
    let pxb = p.cross(b_2);
    let bt = b_2.dot(t);
    let u = basis.column(0);
    let v = basis.column(1);
    let j_u = w * u.dot(&pxb) - k_1 * pt * u.dot(&p) - k_2 * bt * u.dot(b_2);
    let j_v = w * v.dot(&pxb) - k_1 * pt * v.dot(&p) - k_2 * bt * v.dot(b_2);
    let j = SVector::<f64, 5>::new(j_rot.x, j_rot.y, j_rot.z, j_u, j_v);
    res.is_finite().then_some((res, j))
}

/// The two residuals and Jacobian rows of the paper's error.
#[inline]
pub(crate) fn paper_residuals(
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
    basis: &Matrix3x2<f64>,
    b_1: &Vector3<f64>,
    b_2: &Vector3<f64>,
) -> Option<[(f64, SVector<f64, 5>); 2]> {
    let p = r * b_1;
    let m = b_2.cross(t);
    let n_1 = t.cross(&p);
    let n_2 = r.tr_mul(&m);
    let e = p.dot(&m);
    let pn_1 = Vector3::new(n_1.x, n_1.y, 0.0);
    let pn_2 = Vector3::new(n_2.x, n_2.y, 0.0);
    let s1_sq = pn_1.norm_squared();
    let s2_sq = pn_2.norm_squared();
    if !(s1_sq > 1e-300 && s2_sq > 1e-300) {
        return None;
    }
    let de_rot = p.cross(&m);
    let de_t3 = p.cross(b_2);
    // Row 1: (P n_1)^T dn_1.
    let s_1 = s1_sq.sqrt();
    let k_1 = e / (s1_sq * s_1);
    let dn1_rot = pn_1 * t.dot(&p) - t * pn_1.dot(&p);
    let dn1_t3 = p.cross(&pn_1);
    let j1_rot = de_rot / s_1 - dn1_rot * k_1;
    let j1_t3 = de_t3 / s_1 - dn1_t3 * k_1;
    // Row 2: (P n_2)^T dn_2 = -(m x R P n_2)^T d_rot - (b_2 x R P n_2)^T d_t.
    let s_2 = s2_sq.sqrt();
    let k_2 = e / (s2_sq * s_2);
    let rpn_2 = r * pn_2;
    let dn2_rot = -m.cross(&rpn_2);
    let dn2_t3 = -b_2.cross(&rpn_2);
    let j2_rot = de_rot / s_2 - dn2_rot * k_2;
    let j2_t3 = de_t3 / s_2 - dn2_t3 * k_2;
    let j1_t = basis.tr_mul(&j1_t3);
    let j2_t = basis.tr_mul(&j2_t3);
    let r_1 = e / s_1;
    let r_2 = e / s_2;
    if !(r_1.is_finite() && r_2.is_finite()) {
        return None;
    }
    Some([
        (
            r_1,
            SVector::<f64, 5>::new(j1_rot.x, j1_rot.y, j1_rot.z, j1_t.x, j1_t.y),
        ),
        (
            r_2,
            SVector::<f64, 5>::new(j2_rot.x, j2_rot.y, j2_rot.z, j2_t.x, j2_t.y),
        ),
    ])
}

#[inline]
fn add_outer(
    h: &mut SMatrix<f64, 5, 5>,
    g: &mut SVector<f64, 5>,
    j: &SVector<f64, 5>,
    res: f64,
    w: f64,
) {
    for c in 0..5 {
        let wj = w * j[c];
        g[c] += wj * res;
        for r in c..5 {
            h[(r, c)] += wj * j[r];
        }
    }
}

fn accumulate(
    pose: &RelPose,
    basis: &Matrix3x2<f64>,
    b_1: &[Vector3<f64>],
    b_2: &[Vector3<f64>],
    mask: Option<&[bool]>,
    opts: &CentralRefineOptions,
) -> Normal {
    match opts.error {
        EpipolarError::Angular => accumulate_angular(pose, basis, b_1, b_2, mask, &opts.loss),
        EpipolarError::PaperGeometric => accumulate_generic(pose, basis, b_1, b_2, mask, opts),
    }
}

/// Correspondences per block of the angular accumulation.
const BLOCK: usize = 64;

/// Pairs `(row, col)` of the upper triangle of the 5x5 normal matrix.
const PAIRS: [(usize, usize); 15] = [
    (0, 0),
    (0, 1),
    (0, 2),
    (0, 3),
    (0, 4),
    (1, 1),
    (1, 2),
    (1, 3),
    (1, 4),
    (2, 2),
    (2, 3),
    (2, 4),
    (3, 3),
    (3, 4),
    (4, 4),
];

/// Block of gathered (masked-in) bearings, structure of arrays.
struct Block {
    len: usize,
    a: [[f64; BLOCK]; 3],
    b: [[f64; BLOCK]; 3],
}

/// Loop-invariant data of one pass.
struct PassParams {
    r: [f64; 9],
    t: [f64; 3],
    u: [f64; 3],
    v: [f64; 3],
}

/// Running sums of a pass.
struct Sums {
    cost: f64,
    sum_sq: f64,
    num_used: usize,
    h: [f64; 15],
    g: [f64; 5],
}

/// Per-block lane buffers (allocated once per pass, on the stack).
struct Lanes {
    res: [f64; BLOCK],
    jac: [[f64; BLOCK]; 5],
    ok: [f64; BLOCK],
}

/// The angular normal equations (same maths as [`angular_residual`], which
/// the tests compare it with), blocked for speed: bearings are gathered
/// into fixed-size stack blocks, residuals and Jacobian rows are computed
/// lane-wise (branch-free, so the compiler vectorises), then the 15
/// entries of `J^T W J` are block dot products. No allocation.
fn accumulate_angular(
    pose: &RelPose,
    basis: &Matrix3x2<f64>,
    b_1: &[Vector3<f64>],
    b_2: &[Vector3<f64>],
    mask: Option<&[bool]>,
    loss: &RobustLoss,
) -> Normal {
    let r = pose.rotation.matrix();
    let pp = PassParams {
        r: [
            r[(0, 0)],
            r[(0, 1)],
            r[(0, 2)],
            r[(1, 0)],
            r[(1, 1)],
            r[(1, 2)],
            r[(2, 0)],
            r[(2, 1)],
            r[(2, 2)],
        ],
        t: [pose.translation.x, pose.translation.y, pose.translation.z],
        u: [basis[(0, 0)], basis[(1, 0)], basis[(2, 0)]],
        v: [basis[(0, 1)], basis[(1, 1)], basis[(2, 1)]],
    };
    let mut sums = Sums {
        cost: 0.0,
        sum_sq: 0.0,
        num_used: 0,
        h: [0.0; 15],
        g: [0.0; 5],
    };
    let mut block = Block {
        len: 0,
        a: [[0.0; BLOCK]; 3],
        b: [[0.0; BLOCK]; 3],
    };
    let mut lanes = Lanes {
        res: [0.0; BLOCK],
        jac: [[0.0; BLOCK]; 5],
        ok: [0.0; BLOCK],
    };
    for (i, (b1, b2)) in b_1.iter().zip(b_2).enumerate() {
        if let Some(m) = mask {
            if !m.get(i).copied().unwrap_or(false) {
                continue;
            }
        }
        let k = block.len;
        for c in 0..3 {
            block.a[c][k] = b1[c];
            block.b[c][k] = b2[c];
        }
        block.len += 1;
        if block.len == BLOCK {
            angular_block(&block, &pp, loss, &mut lanes, &mut sums);
            block.len = 0;
        }
    }
    if block.len > 0 {
        angular_block(&block, &pp, loss, &mut lanes, &mut sums);
    }
    let mut hm = SMatrix::<f64, 5, 5>::zeros();
    for (k, &(row, col)) in PAIRS.iter().enumerate() {
        hm[(row, col)] = sums.h[k];
        hm[(col, row)] = sums.h[k];
    }
    Normal {
        cost: sums.cost,
        sum_sq: sums.sum_sq,
        num_used: sums.num_used,
        num_residuals: sums.num_used,
        h: hm,
        g: SVector::<f64, 5>::from_column_slice(&sums.g),
    }
}

/// One block of [`accumulate_angular`]; lanes `>= block.len` get weight 0.
#[inline(never)]
fn angular_block(
    block: &Block,
    pp: &PassParams,
    loss: &RobustLoss,
    lanes: &mut Lanes,
    sums: &mut Sums,
) {
    let [r00, r01, r02, r10, r11, r12, r20, r21, r22] = pp.r;
    let [tx, ty, tz] = pp.t;
    let [ux, uy, uz] = pp.u;
    let [vx, vy, vz] = pp.v;
    let Lanes { res, jac, ok } = lanes;
    let [ax_, ay_, az_] = &block.a;
    let [bx_, by_, bz_] = &block.b;
    for i in 0..BLOCK {
        let (ax, ay, az) = (ax_[i], ay_[i], az_[i]);
        let (bx, by, bz) = (bx_[i], by_[i], bz_[i]);
        // p = R b_1, m = b_2 x t, n_1 = t x p.
        let px = r00 * ax + r01 * ay + r02 * az;
        let py = r10 * ax + r11 * ay + r12 * az;
        let pz = r20 * ax + r21 * ay + r22 * az;
        let mx = by * tz - bz * ty;
        let my = bz * tx - bx * tz;
        let mz = bx * ty - by * tx;
        let nx = ty * pz - tz * py;
        let ny = tz * px - tx * pz;
        let nz = tx * py - ty * px;
        let e = px * mx + py * my + pz * mz;
        let q_1 = nx * nx + ny * ny + nz * nz;
        let q_2 = mx * mx + my * my + mz * mz;
        let iq_1 = 1.0 / q_1;
        let iq_2 = 1.0 / q_2;
        let w2 = iq_1 + iq_2;
        let w = w2.sqrt();
        let rr = e * w;
        let k = -rr / w2;
        let a = k * iq_1 * iq_1 * (px * tx + py * ty + pz * tz);
        let c = k * iq_2 * iq_2 * (bx * tx + by * ty + bz * tz);
        let dx = py * bz - pz * by;
        let dy = pz * bx - px * bz;
        let dz = px * by - py * bx;
        let valid = i < block.len && q_1 > 1e-300 && q_2 > 1e-300 && rr.is_finite();
        let sel = |x: f64| if valid { x } else { 0.0 };
        res[i] = sel(rr);
        ok[i] = sel(1.0);
        // j_rot = w (p x m) + a n_1; translation part projected on u, v.
        jac[0][i] = sel(w * (py * mz - pz * my) + a * nx);
        jac[1][i] = sel(w * (pz * mx - px * mz) + a * ny);
        jac[2][i] = sel(w * (px * my - py * mx) + a * nz);
        jac[3][i] = sel(w * (ux * dx + uy * dy + uz * dz)
            - a * (ux * px + uy * py + uz * pz)
            - c * (ux * bx + uy * by + uz * bz));
        jac[4][i] = sel(w * (vx * dx + vy * dy + vz * dz)
            - a * (vx * px + vy * py + vz * pz)
            - c * (vx * bx + vy * by + vz * bz));
    }
    sums.num_used += ok.iter().filter(|&&o| o > 0.0).count();
    let sum_sq = dot4(res, res);
    sums.sum_sq += sum_sq;
    if let RobustLoss::Trivial = loss {
        sums.cost += sum_sq;
    } else {
        // IRLS: scale rows by sqrt(rho'), so the dot products below give
        // J^T W J and J^T W r.
        for i in 0..BLOCK {
            let (rho, d) = loss.evaluate(res[i] * res[i]);
            sums.cost += rho * ok[i];
            let sw = d.sqrt();
            res[i] *= sw;
            for jr in jac.iter_mut() {
                jr[i] *= sw;
            }
        }
    }
    for (k, &(row, col)) in PAIRS.iter().enumerate() {
        sums.h[k] += dot4(&jac[row], &jac[col]);
    }
    for (g, jr) in sums.g.iter_mut().zip(jac.iter()) {
        *g += dot4(jr, res);
    }
}

/// Dot product with four partial sums (vectorisable).
#[inline(always)]
fn dot4(a: &[f64; BLOCK], b: &[f64; BLOCK]) -> f64 {
    let mut s = [0.0f64; 4];
    for (ca, cb) in a.chunks_exact(4).zip(b.chunks_exact(4)) {
        for l in 0..4 {
            s[l] += ca[l] * cb[l];
        }
    }
    (s[0] + s[1]) + (s[2] + s[3])
}

fn accumulate_generic(
    pose: &RelPose,
    basis: &Matrix3x2<f64>,
    b_1: &[Vector3<f64>],
    b_2: &[Vector3<f64>],
    mask: Option<&[bool]>,
    opts: &CentralRefineOptions,
) -> Normal {
    let r = pose.rotation.matrix();
    let t = &pose.translation;
    let mut out = Normal {
        cost: 0.0,
        sum_sq: 0.0,
        num_used: 0,
        num_residuals: 0,
        h: SMatrix::zeros(),
        g: SVector::zeros(),
    };
    for (i, (p, q)) in b_1.iter().zip(b_2).enumerate() {
        if let Some(m) = mask {
            if !m.get(i).copied().unwrap_or(false) {
                continue;
            }
        }
        match opts.error {
            EpipolarError::Angular => {
                let Some((res, j)) = angular_residual(r, t, basis, p, q) else {
                    continue;
                };
                let s = res * res;
                let (rho, w) = opts.loss.evaluate(s);
                out.cost += rho;
                out.sum_sq += s;
                out.num_used += 1;
                out.num_residuals += 1;
                add_outer(&mut out.h, &mut out.g, &j, res, w);
            }
            EpipolarError::PaperGeometric => {
                let Some(rows) = paper_residuals(r, t, basis, p, q) else {
                    continue;
                };
                let s = rows[0].0 * rows[0].0 + rows[1].0 * rows[1].0;
                let (rho, w) = opts.loss.evaluate(s);
                out.cost += rho;
                out.sum_sq += s;
                out.num_used += 1;
                out.num_residuals += 2;
                for (res, j) in &rows {
                    add_outer(&mut out.h, &mut out.g, j, *res, w);
                }
            }
        }
    }
    // Mirror the lower triangle.
    for c in 0..5 {
        for r in 0..c {
            out.h[(r, c)] = out.h[(c, r)];
        }
    }
    out
}

/// Applies the step `(d_rot, d_t)` (module doc).
fn retract(pose: &RelPose, basis: &Matrix3x2<f64>, delta: &SVector<f64, 5>) -> RelPose {
    let d_rot = Vector3::new(delta[0], delta[1], delta[2]);
    let d_t = Vector2::new(delta[3], delta[4]);
    RelPose {
        rotation: Rotation3::from_scaled_axis(d_rot) * pose.rotation,
        translation: (pose.translation + basis * d_t).normalize(),
    }
}

/// The LM engine's settings of the relative-pose refinements (central and
/// generalized): up to `max_iterations` tries, `lambda` from 1e-4 within
/// `[1e-12, 1e12]`, a singular system counts against the limit and a
/// non-finite step ends the run.
pub(crate) fn lm_settings(max_iterations: usize) -> LmSettings {
    LmSettings {
        max_tries: u32::try_from(max_iterations).unwrap_or(u32::MAX),
        initial_lambda: 1e-4,
        min_lambda: 1e-12,
        max_lambda: 1e12,
        stop_on_singular: true,
        non_finite: NonFiniteStep::Stop,
    }
}

/// The central refinement as an [`LmProblem`]: the estimate, its tangent
/// basis and normal equations, and the last solved step.
struct CentralLm<'a> {
    b_1: &'a [Vector3<f64>],
    b_2: &'a [Vector3<f64>],
    mask: Option<&'a [bool]>,
    opts: &'a CentralRefineOptions,
    pose: RelPose,
    basis: Matrix3x2<f64>,
    cur: Normal,
    delta: SVector<f64, 5>,
}

impl LmProblem for CentralLm<'_> {
    /// Marquardt damping `lambda max(H_kk, 1e-12) + 1e-18` on the diagonal.
    fn solve_damped(&mut self, lambda: f64) -> StepSolve {
        match lm::dense_damped_step(&self.cur.h, &self.cur.g, lambda, 1e-12, 1e-18) {
            Ok(delta) => {
                self.delta = delta;
                StepSolve::Solved
            }
            Err(e) => e,
        }
    }

    /// Accepted when the robust cost falls with at least 5 correspondences
    /// left; converged when the relative decrease or the step is below the
    /// options' tolerances.
    fn try_step(&mut self) -> StepTrial {
        let cand = retract(&self.pose, &self.basis, &self.delta);
        let cand_basis = tangent_basis(&cand.translation);
        let next = accumulate(&cand, &cand_basis, self.b_1, self.b_2, self.mask, self.opts);
        if !(next.num_used >= 5 && next.cost < self.cur.cost) {
            return StepTrial::Rejected;
        }
        let decrease = self.cur.cost - next.cost;
        let converged = decrease <= self.opts.function_tolerance * self.cur.cost
            || self.delta.norm() <= self.opts.step_tolerance;
        self.pose = cand;
        self.basis = cand_basis;
        self.cur = next;
        StepTrial::Accepted { converged }
    }
}

/// Refines `pose0` (translation normalised first) by Levenberg-Marquardt on
/// the masked correspondences (`mask[i]` true = use; `None` = all).
///
/// Errors: length mismatch, zero/non-finite initial translation, fewer than
/// 5 usable correspondences, invalid loss scale.
pub fn refine_central(
    pose0: &RelPose,
    b_1: &[Vector3<f64>],
    b_2: &[Vector3<f64>],
    mask: Option<&[bool]>,
    opts: &CentralRefineOptions,
) -> Result<CentralRefinement, EstimateError> {
    if b_1.len() != b_2.len() {
        return Err(EstimateError::LengthMismatch {
            len_1: b_1.len(),
            len_2: b_2.len(),
        });
    }
    if !opts.loss.is_valid() {
        return Err(EstimateError::Degenerate(
            "robust loss scale must be positive",
        ));
    }
    let tn = pose0.translation.norm();
    if !(tn.is_finite() && tn > 1e-300) {
        return Err(EstimateError::Degenerate(
            "initial translation is zero or not finite",
        ));
    }
    let pose = RelPose {
        rotation: pose0.rotation,
        translation: pose0.translation / tn,
    };
    let basis = tangent_basis(&pose.translation);
    let cur = accumulate(&pose, &basis, b_1, b_2, mask, opts);
    if cur.num_used < 5 {
        return Err(EstimateError::TooFewPoints {
            got: cur.num_used,
            need: 5,
        });
    }
    let initial_cost = cur.cost;
    let mut lm = CentralLm {
        b_1,
        b_2,
        mask,
        opts,
        pose,
        basis,
        cur,
        delta: SVector::zeros(),
    };
    let report = lm::minimize(&mut lm, &lm_settings(opts.max_iterations));
    let (pose, cur, iterations) = (lm.pose, lm.cur, report.tries as usize);
    let dof = cur.num_residuals.saturating_sub(5).max(1) as f64;
    Ok(CentralRefinement {
        pose,
        cost: cur.cost,
        initial_cost,
        iterations,
        num_used: cur.num_used,
        jtj: cur.h,
        residual_variance: cur.sum_sq / dof,
    })
}

/// Rotation-only fit: the `R` minimising `sum |b_2 - R b_1|^2` over the
/// masked correspondences (Kabsch / orthogonal Procrustes via SVD of
/// `sum b_2 b_1^T`, determinant fixed to +1). `None` with fewer than two
/// usable, non-parallel correspondences.
pub fn fit_rotation_only(
    b_1: &[Vector3<f64>],
    b_2: &[Vector3<f64>],
    mask: Option<&[bool]>,
) -> Option<Rotation3<f64>> {
    let mut m = Matrix3::zeros();
    let mut n = 0usize;
    for (i, (p, q)) in b_1.iter().zip(b_2).enumerate() {
        if let Some(mk) = mask {
            if !mk.get(i).copied().unwrap_or(false) {
                continue;
            }
        }
        if !(p.iter().chain(q.iter()).all(|v| v.is_finite())) {
            continue;
        }
        m += q * p.transpose();
        n += 1;
    }
    if n < 2 {
        return None;
    }
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let sv = svd.singular_values;
    let (k_min, k_max) = (sv.imin(), sv.imax());
    // Two independent directions are needed: the middle singular value
    // (sum minus extremes) must not vanish.
    let mid = sv.sum() - sv[k_min] - sv[k_max];
    if !(mid > 1e-12 * sv[k_max].max(1e-300)) {
        return None;
    }
    // det(U V^T) = -1: flip the direction of the smallest singular value.
    let mut s_fix = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        s_fix[(k_min, k_min)] = -1.0;
    }
    let r = u * s_fix * v_t;
    r.iter()
        .all(|v| v.is_finite())
        .then(|| Rotation3::from_matrix_unchecked(r))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::epipolar_error::{angular_error_sq, paper_geometric_error_sq};
    use crate::geometry::refine_generalized::tests::rot_err_deg;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    use crate::geometry::test_support::unit;

    /// Tangent-plane noise of `sigma` radians per axis.
    fn perturb(rng: &mut ChaCha8Rng, b: &Vector3<f64>, sigma: f64) -> Vector3<f64> {
        let basis = tangent_basis(b);
        let d = Vector2::new(
            rng.sample::<f64, _>(StandardNormal),
            rng.sample(StandardNormal),
        );
        (b + basis * d * sigma).normalize()
    }

    fn scene(
        rng: &mut ChaCha8Rng,
        n: usize,
        sigma: f64,
    ) -> (RelPose, Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
        let pose = RelPose {
            rotation: Rotation3::from_scaled_axis(unit(rng) * 0.15),
            translation: unit(rng) * 0.3,
        };
        let mut b_1 = Vec::new();
        let mut b_2 = Vec::new();
        for _ in 0..n {
            let x = unit(rng) * rng.gen_range(2.0..20.0);
            b_1.push(perturb(rng, &x.normalize(), sigma));
            b_2.push(perturb(rng, &pose.transform(&x).normalize(), sigma));
        }
        let pose = RelPose {
            rotation: pose.rotation,
            translation: pose.translation.normalize(),
        };
        (pose, b_1, b_2)
    }

    fn perturbed(pose: &RelPose, rng: &mut ChaCha8Rng, s: f64) -> RelPose {
        RelPose {
            rotation: Rotation3::from_scaled_axis(unit(rng) * s) * pose.rotation,
            translation: (pose.translation + unit(rng) * s).normalize(),
        }
    }

    /// The information of a pose carried over to the reversed translation
    /// equals the information computed at the reversed pose, for both
    /// errors; the one of the unreversed pose does not (the rotation /
    /// direction cross terms change sign).
    #[test]
    fn information_follows_a_reversed_translation() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let (pose, b_1, b_2) = scene(&mut rng, 80, 2e-3);
        let flipped = RelPose {
            translation: -pose.translation,
            ..pose
        };
        for error in [EpipolarError::Angular, EpipolarError::PaperGeometric] {
            let opts = CentralRefineOptions {
                error,
                max_iterations: 0,
                ..Default::default()
            };
            let at = |p: &RelPose| {
                refine_central(p, &b_1, &b_2, None, &opts)
                    .unwrap()
                    .information()
            };
            let (info, info_flipped) = (at(&pose), at(&flipped));
            let carried = information_at_reversed_translation(&info, &pose.translation);
            let scale = info_flipped.amax();
            assert!(
                (carried - info_flipped).amax() < 1e-9 * scale,
                "{error:?}: {carried} vs {info_flipped}"
            );
            // The unconverted information is measurably wrong.
            assert!((info - info_flipped).amax() > 1e-3 * scale, "{error:?}");
            // Only the cross terms of the second direction component move.
            for (i, j) in [(0, 4), (1, 4), (2, 4), (3, 4)] {
                assert!((info[(i, j)] + info_flipped[(i, j)]).abs() < 1e-9 * scale);
            }
        }
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(10);
        let (pose, b_1, b_2) = scene(&mut rng, 20, 3e-3);
        let pose = perturbed(&pose, &mut rng, 0.02);
        let basis = tangent_basis(&pose.translation);
        let r = *pose.rotation.matrix();
        let h = 1e-7;
        for (p, q) in b_1.iter().zip(&b_2) {
            let (res, j) = angular_residual(&r, &pose.translation, &basis, p, q).unwrap();
            let rows = paper_residuals(&r, &pose.translation, &basis, p, q).unwrap();
            for k in 0..5 {
                let mut d = SVector::<f64, 5>::zeros();
                d[k] = h;
                let plus = retract(&pose, &basis, &d);
                let minus = retract(&pose, &basis, &(-d));
                // Residuals are evaluated with the basis of the base point.
                let f = |pp: &RelPose| {
                    let rm = *pp.rotation.matrix();
                    (
                        angular_residual(&rm, &pp.translation, &basis, p, q)
                            .unwrap()
                            .0,
                        paper_residuals(&rm, &pp.translation, &basis, p, q).unwrap(),
                    )
                };
                let (ap, pp) = f(&plus);
                let (am, pm) = f(&minus);
                let num = (ap - am) / (2.0 * h);
                assert!(
                    (num - j[k]).abs() < 1e-5 * (1.0 + j[k].abs()),
                    "angular k={k} {num} {}",
                    j[k]
                );
                for row in 0..2 {
                    let num = (pp[row].0 - pm[row].0) / (2.0 * h);
                    let an = rows[row].1[k];
                    assert!(
                        (num - an).abs() < 1e-5 * (1.0 + an.abs()),
                        "paper row={row} k={k} {num} {an}"
                    );
                }
            }
            // Residuals square to the error functions.
            let e = pose.translation.cross_matrix() * r;
            assert!((res * res - angular_error_sq(&e, p, q)).abs() < 1e-12 * res * res + 1e-20);
            let s = rows[0].0.powi(2) + rows[1].0.powi(2);
            assert!((s - paper_geometric_error_sq(&e, p, q)).abs() < 1e-9 * s + 1e-20);
        }
    }

    #[test]
    fn fast_angular_normal_equations_match_generic() {
        let mut rng = ChaCha8Rng::seed_from_u64(16);
        let (pose, b_1, b_2) = scene(&mut rng, 100, 3e-3);
        let pose = perturbed(&pose, &mut rng, 0.01);
        let basis = tangent_basis(&pose.translation);
        let mask: Vec<bool> = (0..100).map(|i| i % 4 != 0).collect();
        for loss in [RobustLoss::Trivial, RobustLoss::Cauchy { scale: 2e-3 }] {
            let opts = CentralRefineOptions {
                loss,
                ..Default::default()
            };
            let fast = accumulate(&pose, &basis, &b_1, &b_2, Some(&mask), &opts);
            let slow = accumulate_generic(&pose, &basis, &b_1, &b_2, Some(&mask), &opts);
            assert_eq!(fast.num_used, 75);
            assert_eq!(fast.num_used, slow.num_used);
            assert!((fast.cost - slow.cost).abs() < 1e-12 * slow.cost);
            assert!((fast.h - slow.h).norm() < 1e-9 * slow.h.norm());
            assert!((fast.g - slow.g).norm() < 1e-9 * slow.g.norm());
        }
    }

    #[test]
    fn noise_free_converges_to_truth() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..5 {
            let (truth, b_1, b_2) = scene(&mut rng, 50, 0.0);
            let init = perturbed(&truth, &mut rng, 0.03);
            for error in [EpipolarError::Angular, EpipolarError::PaperGeometric] {
                let opts = CentralRefineOptions {
                    error,
                    max_iterations: 50,
                    ..Default::default()
                };
                let out = refine_central(&init, &b_1, &b_2, None, &opts).unwrap();
                assert!(
                    rot_err_deg(&out.pose.rotation, &truth.rotation) < 1e-6,
                    "{error:?} {out:?}"
                );
                assert!(out.pose.translation_dir_error_deg(&truth) < 1e-5);
                assert!(out.cost < 1e-20 && out.cost < out.initial_cost);
            }
        }
    }

    #[test]
    fn noisy_accuracy_and_information() {
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let sigma = 1.0 / 380.0;
        let mut errs = Vec::new();
        for _ in 0..10 {
            let (truth, b_1, b_2) = scene(&mut rng, 300, sigma);
            let init = perturbed(&truth, &mut rng, 0.02);
            let out = refine_central(&init, &b_1, &b_2, None, &Default::default()).unwrap();
            errs.push(out.pose.rotation_error_deg(&truth));
            // Residual variance near the symmetric error's expectation
            // (~4 sigma^2 for near-equal |n_1|, |n_2|): between 1 and 8.
            let ratio = out.residual_variance / (sigma * sigma);
            assert!(ratio > 1.0 && ratio < 8.0, "{ratio}");
            let info = out.information();
            assert!(info.cholesky().is_some());
        }
        errs.sort_by(f64::total_cmp);
        assert!(errs[5] < 0.05, "median rotation error {}", errs[5]);
    }

    #[test]
    fn robust_losses_resist_outliers() {
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let sigma = 1.0 / 380.0;
        let (truth, b_1, mut b_2) = scene(&mut rng, 200, sigma);
        for b in b_2.iter_mut().take(20) {
            *b = perturb(&mut rng, b, 0.02);
        }
        let init = perturbed(&truth, &mut rng, 0.01);
        let ls = refine_central(&init, &b_1, &b_2, None, &Default::default()).unwrap();
        for loss in [
            RobustLoss::Huber { scale: 2.0 * sigma },
            RobustLoss::Cauchy { scale: 2.0 * sigma },
        ] {
            let opts = CentralRefineOptions {
                loss,
                max_iterations: 50,
                ..Default::default()
            };
            let rob = refine_central(&init, &b_1, &b_2, None, &opts).unwrap();
            assert!(
                rob.pose.rotation_error_deg(&truth) < ls.pose.rotation_error_deg(&truth),
                "{loss:?}: {} vs ls {}",
                rob.pose.rotation_error_deg(&truth),
                ls.pose.rotation_error_deg(&truth)
            );
        }
    }

    #[test]
    fn degenerate_inputs() {
        let mut rng = ChaCha8Rng::seed_from_u64(14);
        let (truth, b_1, b_2) = scene(&mut rng, 20, 0.0);
        let o = CentralRefineOptions::default();
        assert!(matches!(
            refine_central(&truth, &b_1, &b_2[..19], None, &o),
            Err(EstimateError::LengthMismatch { .. })
        ));
        let zero_t = RelPose {
            translation: Vector3::zeros(),
            ..truth
        };
        assert!(refine_central(&zero_t, &b_1, &b_2, None, &o).is_err());
        let mask = [true, true, true, true, false, false];
        assert!(matches!(
            refine_central(&truth, &b_1, &b_2, Some(&mask), &o),
            Err(EstimateError::TooFewPoints { got: 4, need: 5 })
        ));
        let nan = vec![Vector3::new(f64::NAN, 0.0, 1.0); 20];
        assert!(refine_central(&truth, &nan, &b_2, None, &o).is_err());
        let bad = CentralRefineOptions {
            loss: RobustLoss::Cauchy { scale: -1.0 },
            ..o
        };
        assert!(refine_central(&truth, &b_1, &b_2, None, &bad).is_err());
        assert!(fit_rotation_only(&b_1[..1], &b_2[..1], None).is_none());
        assert!(fit_rotation_only(&nan, &nan, None).is_none());
    }

    #[test]
    fn rotation_only_fit_exact() {
        let mut rng = ChaCha8Rng::seed_from_u64(15);
        for _ in 0..20 {
            let r = Rotation3::from_scaled_axis(unit(&mut rng) * rng.gen_range(0.0..3.0));
            let b_1: Vec<_> = (0..10).map(|_| unit(&mut rng)).collect();
            let b_2: Vec<_> = b_1.iter().map(|b| r * b).collect();
            let est = fit_rotation_only(&b_1, &b_2, None).unwrap();
            assert!(rot_err_deg(&est, &r) < 1e-9);
            assert!((est.matrix().determinant() - 1.0).abs() < 1e-12);
        }
    }
}
