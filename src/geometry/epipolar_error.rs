//! Epipolar error functions for bearing correspondences, and the batched
//! (structure-of-arrays) scoring kernels used by RANSAC.
//!
//! Conventions (see the `geometry` module doc): `X_2 = R_2_1 X_1 + t_2_1`,
//! `E = [t_2_1]_x R_2_1`, a correspondence of unit bearings `(b_1, b_2)`
//! satisfies `e = b_2^T E b_1 = 0`. Write `n_1 = E b_1` (normal of the
//! epipolar plane of `b_1`, frame 2) and `n_2 = E^T b_2` (normal of the
//! epipolar plane of `b_2`, frame 1).
//!
//! # The two errors
//! - **Paper (Kim, Hwangbo, Kanade, Sec. IV-A)**, `PaperGeometric`:
//!   `d = |e| / sqrt(a^2 + b^2) + |e| / sqrt(d^2 + e^2)` with
//!   `(a, b, c) = n_1`, `(d, e, f) = n_2`: the point-to-epipolar-line
//!   distance of the pin-hole camera, defined for image-plane points
//!   (`z = 1`). Applied to unit bearings, its first term equals
//!   `|b_2z|` times the distance on the plane `z = 1` between `b_2 / b_2z` and
//!   the epipolar line, and also `sin(angle of b_2 to the epipolar plane) *
//!   |n_1| / |n_1,xy|`. The factor `|n| / |n_xy| >= 1` depends only on the
//!   orientation of the epipolar plane, not on the measurement: it is 1 when
//!   the plane contains the z axis and grows without bound when the plane's
//!   normal approaches the z axis, i.e. for epipolar planes close to `z = 0`,
//!   exactly where the side camera's bearings (`z ~ 0`) live. There the error
//!   is inflated arbitrarily, so good correspondences are rejected and the
//!   least-squares refinement is weighted by the scene geometry instead of
//!   the noise. For `z < 0` (the rear camera) the image-plane reading is that
//!   of the antipodal point `-b` projected onto the front plane: the formula
//!   is still homogeneous, but "distance on the image plane" no longer means
//!   anything for that camera. In squared form we use `d_1^2 + d_2^2`
//!   ([`paper_geometric_error_sq`]), which equals the angular error below
//!   whenever both epipolar planes contain the z axis (`c = f = 0`).
//! - **Angular (tangent-plane) error on the sphere**, `Angular` (default):
//!   `s_1 = |b_2 . n_1| / |n_1|` is the sine of the angle between `b_2` and
//!   the epipolar plane of `b_1`, `s_2 = |b_1 . n_2| / |n_2|` likewise, and
//!   `err = s_1^2 + s_2^2 = e^2 (1 / |n_1|^2 + 1 / |n_2|^2)` (radians^2 for
//!   small angles). It is invariant to rotations of the rig frame, so every
//!   bearing direction is treated alike.
//!
//! # Measured (1 px noise, focal 380 px, 20% outliers, threshold 2.5 px)
//! Median rotation errors of the full central estimator (`ransac`) on the
//! hallway bench (`benches/estimator.rs`, 200 frames):
//!
//! | data | angular | paper |
//! |---|---|---|
//! | three cameras, 900 corr. | 0.056 deg, 0.48 ms | 0.073 deg, 0.85 ms |
//! | side camera alone (z ~ 0), 300 | 0.205 deg | 0.404 deg |
//! | front camera alone, 300 | 0.401 deg | 0.404 deg |
//! | rear camera alone (z < 0), 300 | 0.400 deg | 0.375 deg |
//!
//! The angular error wins at every threshold tried (1.5 / 2 / 3 px on the
//! rig: 0.084 / 0.069 / 0.059 deg against 0.113 / 0.076 / 0.071 deg) and is
//! faster, because the paper's inflated errors on sideways bearings reject
//! good correspondences (fewer inliers, more RANSAC iterations). Front and
//! rear cameras alone behave alike with both errors: their epipolar planes
//! nearly contain the z axis, where the two coincide; and fed unit bearings
//! (never `b / b_z`) the formula is homogeneous, so `z < 0` does not change
//! the numbers, only the (lost) image-plane meaning. The damage is the side
//! camera's, as predicted above. Test
//! `ransac_central::tests::angular_error_beats_paper_error_on_sideways_bearings`
//! checks it on random scenes.
//!
//! # Threshold convention
//! Both squared errors are compared to [`threshold_sq`]`(tau) = (2 tau)^2`
//! where `tau` (radians, e.g. `1.5 px / focal`) is a Sampson-like distance:
//! with `|n_1| ~ |n_2|` (small motions) the symmetric sum `s_1^2 + s_2^2` is
//! four times the Sampson error `e^2 / (|n_1|^2 + |n_2|^2)`, which is the
//! first-order tangent-plane distance of the correspondence to the epipolar
//! constraint, i.e. the quantity pixel thresholds (divided by the focal
//! length) refer to in OpenCV and PoseLib.
//!
//! # Scoring from (R, t)
//! `|E^T b_2| = |R^T (b_2 x t)| = |b_2 x t|`, so with `p = R b_1`:
//! `n_1 = t x p`, `e = b_2 . n_1`, `|n_2| = |b_2 x t|`
//! ([`angular_error_sq_rt`]). It needs no essential matrix and reuses `R b_1`
//! (the refinement computes it anyway); the RANSAC kernels use `E` (fewer
//! multiplications when `R b_1` is not needed otherwise).
//!
//! # Generalized (offset cameras)
//! [`generalized_error_sq`] is the same symmetric angular error for the
//! generalized epipolar constraint (Pless 2003) of rays with origins `c_1`,
//! `c_2` (rig frame): with `p = R b_1`, Plücker moments `m_k = c_k x b_k`,
//! `g = b_2 . (t x p) + b_2 . R m_1 + m_2 . p` and
//! `err = g^2 (1 / |dg/db_1|^2 + 1 / |dg/db_2|^2)`, where
//! `dg/db_2 = t x p + R m_1 + p x c_2` and
//! `|dg/db_1| = |b_2 x (t + R c_1) + m_2|`. For `c_1 = c_2 = 0` it is
//! exactly [`angular_error_sq`].
//!
//! Hand-written: these are a handful of multiply-adds per correspondence,
//! run on every correspondence for every hypothesis; the kernels loop over
//! contiguous `f64` arrays in chunks so the compiler can vectorise them.
use nalgebra::{Matrix3, Rotation3, Vector3};

use crate::geometry::RelPose;

/// Which epipolar error scores and refines a central (spherical) model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum EpipolarError {
    /// The paper's image-plane geometric error, squared per term
    /// ([`paper_geometric_error_sq`]).
    PaperGeometric,
    /// Symmetric squared sine of the angle of each bearing to the other's
    /// epipolar plane ([`angular_error_sq`]).
    #[default]
    Angular,
}

/// Squared-error threshold for an angular (Sampson-like) threshold `tau` in
/// radians: `(2 tau)^2` (see the module doc).
#[inline]
pub fn threshold_sq(threshold_rad: f64) -> f64 {
    4.0 * threshold_rad * threshold_rad
}

/// The paper's geometric error `d(E, x_1, x_2)` exactly as printed (sum of
/// the two distances, not squared). `f64::INFINITY` when an epipolar line
/// has no `(a, b)` part.
#[inline]
pub fn paper_geometric_error(e: &Matrix3<f64>, x_1: &Vector3<f64>, x_2: &Vector3<f64>) -> f64 {
    let n_1 = e * x_1;
    let n_2 = e.tr_mul(x_2);
    let r = x_2.dot(&n_1).abs();
    let d_1 = r / (n_1.x * n_1.x + n_1.y * n_1.y).sqrt();
    let d_2 = r / (n_2.x * n_2.x + n_2.y * n_2.y).sqrt();
    let d = d_1 + d_2;
    if d.is_nan() {
        f64::INFINITY
    } else {
        d
    }
}

/// The paper's two distances squared and summed, `d_1^2 + d_2^2`
/// (radians^2-equivalent on the normalised image plane; module doc).
/// `inf`/NaN when an epipolar line has no `(a, b)` part.
#[inline]
pub fn paper_geometric_error_sq(e: &Matrix3<f64>, b_1: &Vector3<f64>, b_2: &Vector3<f64>) -> f64 {
    let n_1 = e * b_1;
    let n_2 = e.tr_mul(b_2);
    let r = b_2.dot(&n_1);
    let q_1 = n_1.x * n_1.x + n_1.y * n_1.y;
    let q_2 = n_2.x * n_2.x + n_2.y * n_2.y;
    r * r * (q_1 + q_2) / (q_1 * q_2)
}

/// Symmetric angular error `e^2 (1/|E b_1|^2 + 1/|E^T b_2|^2)` (radians^2;
/// unit bearings). `inf`/NaN when a bearing is at an epipole.
#[inline]
pub fn angular_error_sq(e: &Matrix3<f64>, b_1: &Vector3<f64>, b_2: &Vector3<f64>) -> f64 {
    let n_1 = e * b_1;
    let n_2 = e.tr_mul(b_2);
    let r = b_2.dot(&n_1);
    let q_1 = n_1.norm_squared();
    let q_2 = n_2.norm_squared();
    r * r * (q_1 + q_2) / (q_1 * q_2)
}

/// [`angular_error_sq`] from `(R, t)` with `rb_1 = R b_1` precomputed
/// (`|E^T b_2| = |b_2 x t|`).
#[inline]
pub fn angular_error_sq_rt(rb_1: &Vector3<f64>, b_2: &Vector3<f64>, t: &Vector3<f64>) -> f64 {
    let n_1 = t.cross(rb_1);
    let r = b_2.dot(&n_1);
    let q_1 = n_1.norm_squared();
    let q_2 = b_2.cross(t).norm_squared();
    r * r * (q_1 + q_2) / (q_1 * q_2)
}

/// Either central error by kind.
#[inline]
pub fn epipolar_error_sq(
    kind: EpipolarError,
    e: &Matrix3<f64>,
    b_1: &Vector3<f64>,
    b_2: &Vector3<f64>,
) -> f64 {
    match kind {
        EpipolarError::Angular => angular_error_sq(e, b_1, b_2),
        EpipolarError::PaperGeometric => paper_geometric_error_sq(e, b_1, b_2),
    }
}

/// Symmetric angular error of the generalized epipolar constraint for rays
/// `(c_1, b_1)` (frame 1) and `(c_2, b_2)` (frame 2), metric `t`; see the
/// module doc. Equals [`angular_error_sq`] when `c_1 = c_2 = 0`.
#[inline]
pub fn generalized_error_sq(
    pose: &RelPose,
    b_1: &Vector3<f64>,
    c_1: &Vector3<f64>,
    b_2: &Vector3<f64>,
    c_2: &Vector3<f64>,
) -> f64 {
    let r: &Rotation3<f64> = &pose.rotation;
    let t = &pose.translation;
    let p = r * b_1;
    let rc_1 = r * c_1;
    // R m_1 = R (c_1 x b_1) = (R c_1) x p.
    let rm_1 = rc_1.cross(&p);
    let m_2 = c_2.cross(b_2);
    let grad_2 = t.cross(&p) + rm_1 + p.cross(c_2);
    let g = b_2.dot(&grad_2);
    let grad_1 = b_2.cross(&(t + rc_1)) + m_2;
    let q_1 = grad_1.norm_squared();
    let q_2 = grad_2.norm_squared();
    g * g * (q_1 + q_2) / (q_1 * q_2)
}

/// Chunk length of the scoring kernels (early bail-out granularity).
const CHUNK: usize = 32;

/// Bearing correspondences stored both as vectors (for solvers and
/// refinement) and as structure-of-arrays coordinates (for the scoring
/// kernels). Reused across frames: `clear` keeps the capacity.
#[derive(Debug, Clone, Default)]
pub struct BearingSoa {
    b_1: Vec<Vector3<f64>>,
    b_2: Vec<Vector3<f64>>,
    x_1: Vec<f64>,
    y_1: Vec<f64>,
    z_1: Vec<f64>,
    x_2: Vec<f64>,
    y_2: Vec<f64>,
    z_2: Vec<f64>,
}

/// `sum min(err, thr_sq)` of a chunk; `f64::min` maps NaN errors (bearing at
/// an epipole) to `thr_sq`.
#[inline(always)]
fn chunk_cost(errs: &[f64], thr_sq: f64) -> f64 {
    errs.iter().map(|&v| v.min(thr_sq)).sum()
}

/// Inlier mask from kept errors (see [`BearingSoa::msac_cost_keep`]).
pub fn mask_from_errors(errs: &[f64], thr_sq: f64, mask: &mut Vec<bool>) -> usize {
    mask.clear();
    mask.extend(errs.iter().map(|&v| v <= thr_sq));
    mask.iter().filter(|&&m| m).count()
}

impl BearingSoa {
    pub fn new() -> Self {
        Self::default()
    }

    /// Pre-allocates room for `n` correspondences.
    pub fn with_capacity(n: usize) -> Self {
        let mut s = Self::default();
        s.reserve(n);
        s
    }

    pub fn reserve(&mut self, n: usize) {
        self.b_1.reserve(n);
        self.b_2.reserve(n);
        for v in [
            &mut self.x_1,
            &mut self.y_1,
            &mut self.z_1,
            &mut self.x_2,
            &mut self.y_2,
            &mut self.z_2,
        ] {
            v.reserve(n);
        }
    }

    pub fn clear(&mut self) {
        self.b_1.clear();
        self.b_2.clear();
        for v in [
            &mut self.x_1,
            &mut self.y_1,
            &mut self.z_1,
            &mut self.x_2,
            &mut self.y_2,
            &mut self.z_2,
        ] {
            v.clear();
        }
    }

    /// Appends a correspondence (the caller normalises the bearings).
    pub fn push(&mut self, b_1: Vector3<f64>, b_2: Vector3<f64>) {
        self.b_1.push(b_1);
        self.b_2.push(b_2);
        self.x_1.push(b_1.x);
        self.y_1.push(b_1.y);
        self.z_1.push(b_1.z);
        self.x_2.push(b_2.x);
        self.y_2.push(b_2.y);
        self.z_2.push(b_2.z);
    }

    pub fn len(&self) -> usize {
        self.b_1.len()
    }

    pub fn is_empty(&self) -> bool {
        self.b_1.is_empty()
    }

    pub fn b_1(&self) -> &[Vector3<f64>] {
        &self.b_1
    }

    pub fn b_2(&self) -> &[Vector3<f64>] {
        &self.b_2
    }

    /// MSAC cost `sum_i min(err_i, thr_sq)` of `E`. Stops early and returns
    /// the partial sum as soon as it exceeds `bail` (checked every
    /// [`CHUNK`] correspondences), so the result is `> bail` iff the full
    /// cost is.
    pub fn msac_cost(&self, e: &Matrix3<f64>, kind: EpipolarError, thr_sq: f64, bail: f64) -> f64 {
        let mut buf = [0.0; CHUNK];
        let mut total = 0.0;
        let mut start = 0;
        while start < self.len() {
            let end = (start + CHUNK).min(self.len());
            let out = &mut buf[..end - start];
            self.errors_into(e, kind, start, out);
            total += chunk_cost(out, thr_sq);
            if total > bail {
                return total;
            }
            start = end;
        }
        total
    }

    /// [`msac_cost`](Self::msac_cost) that also keeps the squared errors in
    /// `errs` (resized to `len()`). Returns `(cost, complete)`; `complete` is
    /// false when it bailed out (then only a prefix of `errs` is valid).
    pub fn msac_cost_keep(
        &self,
        e: &Matrix3<f64>,
        kind: EpipolarError,
        thr_sq: f64,
        bail: f64,
        errs: &mut Vec<f64>,
    ) -> (f64, bool) {
        errs.resize(self.len(), 0.0);
        let mut total = 0.0;
        let mut start = 0;
        while start < self.len() {
            let end = (start + CHUNK).min(self.len());
            let out = &mut errs[start..end];
            self.errors_into(e, kind, start, out);
            total += chunk_cost(out, thr_sq);
            if total > bail && end < self.len() {
                return (total, false);
            }
            start = end;
        }
        (total, true)
    }

    /// Writes `mask[i] = err_i <= thr_sq` and returns the number of inliers.
    /// `mask` is resized to `len()` (no allocation once it has the capacity).
    pub fn inlier_mask(
        &self,
        e: &Matrix3<f64>,
        kind: EpipolarError,
        thr_sq: f64,
        mask: &mut Vec<bool>,
    ) -> usize {
        mask.clear();
        mask.resize(self.len(), false);
        let mut buf = [0.0; CHUNK];
        let mut start = 0;
        while start < self.len() {
            let end = (start + CHUNK).min(self.len());
            let out = &mut buf[..end - start];
            self.errors_into(e, kind, start, out);
            for (m, &err) in mask[start..end].iter_mut().zip(out.iter()) {
                *m = err <= thr_sq;
            }
            start = end;
        }
        mask.iter().filter(|&&m| m).count()
    }

    #[inline(always)]
    fn errors_into(&self, e: &Matrix3<f64>, kind: EpipolarError, start: usize, out: &mut [f64]) {
        match kind {
            EpipolarError::Angular => self.errors_chunk::<false>(e, start, out),
            EpipolarError::PaperGeometric => self.errors_chunk::<true>(e, start, out),
        }
    }

    /// Squared errors of correspondences `start..start + out.len()` into `out`.
    #[inline(always)]
    fn errors_chunk<const PAPER: bool>(&self, e: &Matrix3<f64>, start: usize, out: &mut [f64]) {
        let (e00, e01, e02) = (e[(0, 0)], e[(0, 1)], e[(0, 2)]);
        let (e10, e11, e12) = (e[(1, 0)], e[(1, 1)], e[(1, 2)]);
        let (e20, e21, e22) = (e[(2, 0)], e[(2, 1)], e[(2, 2)]);
        let m = out.len();
        let end = start + m;
        let x_1 = &self.x_1[start..end];
        let y_1 = &self.y_1[start..end];
        let z_1 = &self.z_1[start..end];
        let x_2 = &self.x_2[start..end];
        let y_2 = &self.y_2[start..end];
        let z_2 = &self.z_2[start..end];
        for i in 0..m {
            let (u, v, w) = (x_1[i], y_1[i], z_1[i]);
            let (p, q, s) = (x_2[i], y_2[i], z_2[i]);
            // n_1 = E b_1, n_2 = E^T b_2.
            let a = e00 * u + e01 * v + e02 * w;
            let b = e10 * u + e11 * v + e12 * w;
            let c = e20 * u + e21 * v + e22 * w;
            let d = e00 * p + e10 * q + e20 * s;
            let f = e01 * p + e11 * q + e21 * s;
            let g = e02 * p + e12 * q + e22 * s;
            let r = p * a + q * b + s * c;
            let (q_1, q_2) = if PAPER {
                (a * a + b * b, d * d + f * f)
            } else {
                (a * a + b * b + c * c, d * d + f * f + g * g)
            };
            out[i] = r * r * (q_1 + q_2) / (q_1 * q_2);
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    pub(crate) use crate::geometry::test_support::unit;

    fn random_pose(rng: &mut ChaCha8Rng) -> RelPose {
        RelPose {
            rotation: Rotation3::from_scaled_axis(unit(rng) * 0.2),
            translation: unit(rng),
        }
    }

    /// A correspondence of a point 2..20 m away in any direction.
    fn correspondence(rng: &mut ChaCha8Rng, pose: &RelPose) -> (Vector3<f64>, Vector3<f64>) {
        let x_1 = unit(rng) * rng.gen_range(2.0..20.0);
        (x_1.normalize(), pose.transform(&x_1).normalize())
    }

    fn ess(pose: &RelPose) -> Matrix3<f64> {
        pose.translation.cross_matrix() * pose.rotation.matrix()
    }

    #[test]
    fn zero_on_exact_correspondences() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..100 {
            let pose = random_pose(&mut rng);
            let e = ess(&pose);
            let (b_1, b_2) = correspondence(&mut rng, &pose);
            assert!(angular_error_sq(&e, &b_1, &b_2) < 1e-26);
            assert!(paper_geometric_error_sq(&e, &b_1, &b_2) < 1e-20);
            assert!(paper_geometric_error(&e, &b_1, &b_2) < 1e-10);
            let rb_1 = pose.rotation * b_1;
            assert!(angular_error_sq_rt(&rb_1, &b_2, &pose.translation) < 1e-26);
            let z = Vector3::zeros();
            assert!(generalized_error_sq(&pose, &b_1, &z, &b_2, &z) < 1e-26);
        }
    }

    /// Rotating b_2 by a small angle `delta` out of the epipolar plane of
    /// b_1 gives s_1 = sin(delta); the angular error measures that angle.
    #[test]
    fn angular_error_measures_angle_to_epipolar_plane() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for _ in 0..100 {
            let pose = random_pose(&mut rng);
            let e = ess(&pose);
            let (b_1, b_2) = correspondence(&mut rng, &pose);
            let n_1 = (e * b_1).normalize();
            let delta: f64 = 1e-3;
            // Tilt b_2 towards n_1 by delta (stays unit).
            let b_2n = (b_2 * delta.cos() + n_1 * delta.sin()).normalize();
            let n_2 = e.tr_mul(&b_2n);
            let s_1 = (b_2n.dot(&(e * b_1)) / (e * b_1).norm()).abs();
            let s_2 = (b_1.dot(&n_2) / n_2.norm()).abs();
            assert!((s_1 - delta.sin()).abs() < 1e-9);
            let err = angular_error_sq(&e, &b_1, &b_2n);
            assert!((err - (s_1 * s_1 + s_2 * s_2)).abs() < 1e-15);
            // (R, t) form and generalized form with zero offsets agree.
            let rb_1 = pose.rotation * b_1;
            let err_rt = angular_error_sq_rt(&rb_1, &b_2n, &pose.translation);
            assert!((err - err_rt).abs() < 1e-12 * err.max(1e-12));
            let z = Vector3::zeros();
            let err_g = generalized_error_sq(&pose, &b_1, &z, &b_2n, &z);
            assert!((err - err_g).abs() < 1e-12 * err.max(1e-12));
        }
    }

    /// The paper's error is the angular one scaled by |n|/|n_xy| >= 1; on
    /// a sideways bearing whose epipolar plane is near z = 0 it explodes.
    #[test]
    fn paper_error_inflated_for_planes_near_z_zero() {
        // Motion along y, a point to the side (x) near the horizon: the
        // epipolar plane contains x and y, its normal is the z axis.
        let pose = RelPose {
            rotation: Rotation3::identity(),
            translation: Vector3::new(0.0, 1.0, 0.0),
        };
        let e = ess(&pose);
        let x_1 = Vector3::new(5.0, 0.0, 0.01);
        let b_1 = x_1.normalize();
        let b_2 = pose.transform(&x_1).normalize();
        // 1 px (1/380 rad) out of the plane.
        let b_2n = (b_2 + Vector3::new(0.0, 0.0, 1.0 / 380.0)).normalize();
        let ang = angular_error_sq(&e, &b_1, &b_2n).sqrt();
        let paper = paper_geometric_error_sq(&e, &b_1, &b_2n).sqrt();
        assert!(ang < 3.0 / 380.0, "angular {ang}");
        assert!(paper > 100.0 * ang, "paper {paper} vs angular {ang}");
        // Front camera, motion along x: the plane contains the z axis and
        // both errors agree to first order.
        let pose = RelPose {
            rotation: Rotation3::identity(),
            translation: Vector3::new(1.0, 0.0, 0.0),
        };
        let e = ess(&pose);
        let x_1 = Vector3::new(0.0, 0.0, 10.0);
        let b_1 = x_1.normalize();
        let b_2 = pose.transform(&x_1).normalize();
        let b_2n = (b_2 + Vector3::new(0.0, 1.0 / 380.0, 0.0)).normalize();
        let ang = angular_error_sq(&e, &b_1, &b_2n);
        let paper = paper_geometric_error_sq(&e, &b_1, &b_2n);
        assert!((ang - paper).abs() < 1e-3 * ang, "{ang} {paper}");
    }

    #[test]
    fn soa_kernels_match_scalar_functions() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let pose = random_pose(&mut rng);
        let e = ess(&pose);
        let mut soa = BearingSoa::with_capacity(100);
        for k in 0..100 {
            let (b_1, mut b_2) = correspondence(&mut rng, &pose);
            if k % 3 == 0 {
                b_2 = unit(&mut rng);
            } else {
                b_2 = (b_2 + unit(&mut rng) * 2e-3).normalize();
            }
            soa.push(b_1, b_2);
        }
        let thr_sq = threshold_sq(2e-3);
        for kind in [EpipolarError::Angular, EpipolarError::PaperGeometric] {
            let full = soa.msac_cost(&e, kind, thr_sq, f64::INFINITY);
            let mut expect = 0.0;
            let mut expect_count = 0;
            for (b_1, b_2) in soa.b_1().iter().zip(soa.b_2()) {
                let err = epipolar_error_sq(kind, &e, b_1, b_2);
                expect += err.min(thr_sq);
                expect_count += usize::from(err <= thr_sq);
            }
            assert!((full - expect).abs() < 1e-12 * expect);
            let mut mask = Vec::new();
            assert_eq!(soa.inlier_mask(&e, kind, thr_sq, &mut mask), expect_count);
            assert!(expect_count > 40 && expect_count < 100);
            // Bail-out: returns more than the bound iff the full cost does.
            let partial = soa.msac_cost(&e, kind, thr_sq, full * 0.5);
            assert!(partial > full * 0.5 && partial <= full + 1e-15);
            assert!(soa.msac_cost(&e, kind, thr_sq, full * 1.01) <= full * 1.01);
        }
    }

    #[test]
    fn degenerate_inputs_do_not_count_as_inliers() {
        let e = Matrix3::zeros();
        let b = Vector3::new(0.0, 0.0, 1.0);
        assert!(!(angular_error_sq(&e, &b, &b) <= 1.0));
        let mut soa = BearingSoa::new();
        soa.push(b, b);
        let mut mask = Vec::new();
        assert_eq!(
            soa.inlier_mask(&e, EpipolarError::Angular, 1.0, &mut mask),
            0
        );
        assert_eq!(
            soa.msac_cost(&e, EpipolarError::Angular, 1.0, f64::INFINITY),
            1.0
        );
        // Epipole: b_1 along t.
        let pose = RelPose {
            rotation: Rotation3::identity(),
            translation: b,
        };
        assert!(!(paper_geometric_error_sq(&ess(&pose), &b, &b) <= 1.0));
        assert_eq!(paper_geometric_error(&ess(&pose), &b, &b), f64::INFINITY);
    }
}
