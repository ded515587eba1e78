//! Camera models: pinhole with OpenCV's radial-tangential ("plumb bob")
//! distortion, and the equidistant fisheye (Kannala-Brandt, as OpenCV's
//! `fisheye` module). Pixels <-> unit bearings in the camera frame
//! (x right, y down, z forward).
//!
//! # Radial-tangential (`Distortion::RadTan`)
//! For `p_cam = (X, Y, Z)`, `Z > 0`: `x = X/Z`, `y = Y/Z`, `r2 = x^2 + y^2`,
//! ```text
//! radial = 1 + k1 r2 + k2 r2^2 + k3 r2^3
//! x_d = x radial + 2 p1 x y + p2 (r2 + 2 x^2)
//! y_d = y radial + p1 (r2 + 2 y^2) + 2 p2 x y
//! u = fx x_d + cx,  v = fy y_d + cy
//! ```
//! # Equidistant fisheye (`Distortion::Equidistant`)
//! `rho = |(X, Y)|`, `theta = atan2(rho, Z)` (angle from the optical axis,
//! valid up to and beyond 90 degrees, unlike OpenCV's `atan(r)`),
//! ```text
//! theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)
//! u = fx theta_d X / rho + cx,  v = fy theta_d Y / rho + cy
//! ```
//! # Valid range
//! A distortion polynomial is only a camera model where it is one-to-one:
//! beyond the first radius where the distorted radius stops growing
//! ("fold"), the polynomial maps points that the lens cannot see back into
//! the image. Both models therefore accept a point only if the radial map
//! is strictly increasing on `[0, r]` (radtan: `d(r radial)/dr =
//! 1 + 3 k1 r2 + 5 k2 r2^2 + 7 k3 r2^3 > 0` for all `r2' <= r2`; fisheye:
//! `d theta_d / d theta = 1 + 3 k1 t + 5 k2 t^2 + 7 k3 t^3 + 9 k4 t^4 > 0` for
//! all `t <= theta^2`, and `theta < pi`). The check is a cheap bound
//! (`1 + sum of the negative terms at r2 > 0`) that settles almost every
//! call, with an exact fallback (the minimum of the polynomial over the
//! interval, from the roots of its derivative). `project` and `unproject`
//! use the same test, so they are inverse to each other on the whole valid
//! domain. The (tiny) tangential terms are not part of the test.
//!
//! # Undistortion
//! `unproject` inverts the distortion by Newton's method with the analytic
//! Jacobian (2-D for radtan, 1-D in `theta` for the fisheye) and a
//! backtracking line search, started at `x_d / radial(r_d^2)` (radtan) or
//! `theta_d / poly(theta_d^2)` (fisheye), which is already within a few
//! percent over a whole image. It converges quadratically in a few
//! iterations everywhere, including image corners, where the usual
//! fixed-point iteration `x = (x_d - tangential(x)) / radial(x)` converges
//! only linearly and diverges once its contraction factor
//! `r_d radial'(r) / radial(r)^2` exceeds 1 (near a fold). Convergence is checked (residual below 1e-12 in normalised
//! coordinates, i.e. well under 1e-9 px); a pixel that does not converge, or
//! converges outside the valid range, yields `None`.
//!
//! Hand-written rather than taken from a crate: it is a few dozen lines of
//! maths, and the pipeline needs exactly this set of properties together
//! (both models, analytic Jacobians, the valid-range test, a convergence
//! check, no allocation).

use nalgebra::{Matrix2, Matrix2x3, Vector2, Vector3};

/// Lens distortion model (coefficients as OpenCV reports them).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Distortion {
    /// Ideal pinhole.
    None,
    /// OpenCV's default model: radial `k1, k2, k3`, tangential `p1, p2`.
    RadTan {
        k1: f64,
        k2: f64,
        p1: f64,
        p2: f64,
        k3: f64,
    },
    /// Equidistant fisheye (Kannala-Brandt / OpenCV `fisheye`).
    Equidistant { k1: f64, k2: f64, k3: f64, k4: f64 },
}

/// Intrinsics of one camera: image size, focal lengths and principal point
/// in pixels, and the distortion model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraModel {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: Distortion,
}

/// Pinhole models image points with `Z > MIN_DEPTH_RATIO * |p|`.
const MIN_DEPTH_RATIO: f64 = 1e-9;
/// Fisheye models image points with `theta < MAX_THETA`.
const MAX_THETA: f64 = std::f64::consts::PI - 1e-9;
/// Newton stops when the residual (normalised coordinates) is below this.
const UNDISTORT_TOL: f64 = 1e-12;
const UNDISTORT_MAX_ITERS: usize = 30;
const UNDISTORT_MAX_HALVINGS: usize = 12;
/// Below this `theta` the fisheye Jacobian uses its series expansion.
const SMALL_THETA: f64 = 1e-4;

impl CameraModel {
    /// Pixel of a point in the camera frame; `None` when it cannot be imaged
    /// (pinhole: `z <= 1e-9 |p|` or beyond the distortion's fold; fisheye:
    /// angle from the axis `>= pi` or beyond the fold) or is non-finite.
    /// Does NOT check image bounds.
    pub fn project(&self, p_cam: &Vector3<f64>) -> Option<Vector2<f64>> {
        self.project_impl::<false>(p_cam).map(|(px, _)| px)
    }

    /// Same plus the 2x3 Jacobian `d pixel / d p_cam` (analytic).
    pub fn project_with_jacobian(
        &self,
        p_cam: &Vector3<f64>,
    ) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
        self.project_impl::<true>(p_cam)
    }

    /// Unit bearing in the camera frame of a pixel; `None` if the input is
    /// non-finite, undistortion does not converge, or the pixel lies outside
    /// the model's valid range (see module doc).
    pub fn unproject(&self, pixel: &Vector2<f64>) -> Option<Vector3<f64>> {
        let xd = (pixel.x - self.cx) / self.fx;
        let yd = (pixel.y - self.cy) / self.fy;
        if !(xd.is_finite() && yd.is_finite()) {
            return None;
        }
        let bearing = match self.distortion {
            Distortion::None => Vector3::new(xd, yd, 1.0).normalize(),
            Distortion::RadTan { k1, k2, p1, p2, k3 } => {
                let (x, y) = undistort_radtan(&RadTan { k1, k2, p1, p2, k3 }, xd, yd)?;
                Vector3::new(x, y, 1.0).normalize()
            }
            Distortion::Equidistant { k1, k2, k3, k4 } => {
                let k = [k1, k2, k3, k4];
                let theta_d = xd.hypot(yd);
                if theta_d == 0.0 {
                    Vector3::z()
                } else {
                    let theta = undistort_equidistant(&k, theta_d)?;
                    let (s, c) = theta.sin_cos();
                    Vector3::new(s * xd / theta_d, s * yd / theta_d, c).normalize()
                }
            }
        };
        bearing.iter().all(|v| v.is_finite()).then_some(bearing)
    }

    /// `0 <= u < width` and `0 <= v < height` (false for non-finite pixels).
    pub fn in_image(&self, pixel: &Vector2<f64>) -> bool {
        pixel.x >= 0.0
            && pixel.x < f64::from(self.width)
            && pixel.y >= 0.0
            && pixel.y < f64::from(self.height)
    }

    /// Radians of image noise corresponding to `px` pixels at the image
    /// centre (`px / mean focal`; both models have unit slope there).
    pub fn pixel_to_angle(&self, px: f64) -> f64 {
        px / (0.5 * (self.fx + self.fy))
    }

    fn project_impl<const JAC: bool>(
        &self,
        p: &Vector3<f64>,
    ) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
        let norm = p.norm();
        if !norm.is_finite() || norm == 0.0 {
            return None;
        }
        // `m` = normalised image coordinates (after distortion), `jm` = d m / d p.
        let (m, jm) = match self.distortion {
            Distortion::None | Distortion::RadTan { .. } => {
                if p.z <= MIN_DEPTH_RATIO * norm {
                    return None;
                }
                let iz = 1.0 / p.z;
                let (x, y) = (p.x * iz, p.y * iz);
                let (m, jd) = match self.distortion {
                    Distortion::RadTan { k1, k2, p1, p2, k3 } => {
                        let d = RadTan { k1, k2, p1, p2, k3 };
                        if !d.valid(x * x + y * y) {
                            return None;
                        }
                        d.distort(x, y)
                    }
                    _ => (Vector2::new(x, y), Matrix2::identity()),
                };
                let jm = if JAC {
                    let jp = Matrix2x3::new(iz, 0.0, -x * iz, 0.0, iz, -y * iz);
                    jd * jp
                } else {
                    Matrix2x3::zeros()
                };
                (m, jm)
            }
            Distortion::Equidistant { k1, k2, k3, k4 } => {
                let k = [k1, k2, k3, k4];
                let rho2 = p.x * p.x + p.y * p.y;
                let rho = rho2.sqrt();
                let theta = rho.atan2(p.z);
                if theta >= MAX_THETA || !equidistant_valid(&k, theta * theta) {
                    return None;
                }
                let (theta_d, g) = equidistant_poly(&k, theta);
                // m_scale = theta_d / rho, -> 1 / z on the axis.
                let m_scale = if rho > 0.0 { theta_d / rho } else { 1.0 / p.z };
                let m = Vector2::new(m_scale * p.x, m_scale * p.y);
                let jm = if JAC {
                    let n2 = rho2 + p.z * p.z;
                    // c = (d m_scale / d X) / X = (g z / n^2 - m_scale) / rho^2.
                    let c = if theta > SMALL_THETA {
                        (g * p.z / n2 - m_scale) / rho2
                    } else {
                        (2.0 * k1 - 2.0 / 3.0) / (n2 * n2.sqrt())
                    };
                    let dz = -g / n2;
                    Matrix2x3::new(
                        m_scale + p.x * p.x * c,
                        p.x * p.y * c,
                        p.x * dz,
                        p.x * p.y * c,
                        m_scale + p.y * p.y * c,
                        p.y * dz,
                    )
                } else {
                    Matrix2x3::zeros()
                };
                (m, jm)
            }
        };
        let pixel = Vector2::new(self.fx * m.x + self.cx, self.fy * m.y + self.cy);
        if !(pixel.x.is_finite() && pixel.y.is_finite()) {
            return None;
        }
        let mut jac = jm;
        if JAC {
            for c in 0..3 {
                jac[(0, c)] *= self.fx;
                jac[(1, c)] *= self.fy;
            }
            if !jac.iter().all(|v| v.is_finite()) {
                return None;
            }
        }
        Some((pixel, jac))
    }
}

/// Radial-tangential coefficients (internal, to pass them around at once).
struct RadTan {
    k1: f64,
    k2: f64,
    p1: f64,
    p2: f64,
    k3: f64,
}

impl RadTan {
    /// Distorted normalised coordinates and their 2x2 Jacobian w.r.t. (x, y).
    #[inline]
    fn distort(&self, x: f64, y: f64) -> (Vector2<f64>, Matrix2<f64>) {
        let (k1, k2, k3, p1, p2) = (self.k1, self.k2, self.k3, self.p1, self.p2);
        let (x2, y2, xy) = (x * x, y * y, x * y);
        let r2 = x2 + y2;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let d_radial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2); // d radial / d r2
        let xd = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x2);
        let yd = y * radial + p1 * (r2 + 2.0 * y2) + 2.0 * p2 * xy;
        let j11 = radial + 2.0 * x2 * d_radial + 2.0 * p1 * y + 6.0 * p2 * x;
        let j12 = 2.0 * xy * d_radial + 2.0 * p1 * x + 2.0 * p2 * y;
        let j22 = radial + 2.0 * y2 * d_radial + 6.0 * p1 * y + 2.0 * p2 * x;
        (Vector2::new(xd, yd), Matrix2::new(j11, j12, j12, j22))
    }

    /// The radial map `r -> r radial(r^2)` is increasing on `[0, sqrt(r2)]`.
    #[inline]
    fn valid(&self, r2: f64) -> bool {
        let c = [1.0, 3.0 * self.k1, 5.0 * self.k2, 7.0 * self.k3, 0.0];
        positive_on(&c, r2)
    }
}

/// Newton on the 2-D distortion map; returns undistorted normalised (x, y).
fn undistort_radtan(d: &RadTan, xd: f64, yd: f64) -> Option<(f64, f64)> {
    let target = Vector2::new(xd, yd);
    // Initial guess: invert the radial factor evaluated at the distorted radius.
    let rd2 = xd * xd + yd * yd;
    let radial0 = 1.0 + rd2 * (d.k1 + rd2 * (d.k2 + rd2 * d.k3));
    let mut p = if radial0 > 0.2 && radial0 < 5.0 {
        target / radial0
    } else {
        target
    };
    let (f0, mut jac) = d.distort(p.x, p.y);
    let mut res = f0 - target;
    let mut res2 = res.norm_squared();
    let mut converged = false;
    for _ in 0..UNDISTORT_MAX_ITERS {
        if res2 < UNDISTORT_TOL * UNDISTORT_TOL {
            converged = true;
            break;
        }
        let det = jac.m11 * jac.m22 - jac.m12 * jac.m21;
        if !(det.is_finite() && det > 0.0) {
            return None;
        }
        // step = J^-1 res
        let step = Vector2::new(
            (jac.m22 * res.x - jac.m12 * res.y) / det,
            (jac.m11 * res.y - jac.m21 * res.x) / det,
        );
        let mut t = 1.0;
        let mut accepted = false;
        for _ in 0..UNDISTORT_MAX_HALVINGS {
            let trial = p - step * t;
            let (ft, jt) = d.distort(trial.x, trial.y);
            let rt = ft - target;
            let rt2 = rt.norm_squared();
            if rt2 < res2 {
                (p, jac, res, res2) = (trial, jt, rt, rt2);
                accepted = true;
                break;
            }
            t *= 0.5;
        }
        if !accepted {
            break;
        }
    }
    if !(converged || res2 < UNDISTORT_TOL * UNDISTORT_TOL) {
        return None;
    }
    let det = jac.m11 * jac.m22 - jac.m12 * jac.m21;
    (det > 0.0 && d.valid(p.norm_squared())).then_some((p.x, p.y))
}

/// `theta_d(theta)` and its derivative `d theta_d / d theta`.
#[inline]
fn equidistant_poly(k: &[f64; 4], theta: f64) -> (f64, f64) {
    let s = theta * theta;
    let poly = 1.0 + s * (k[0] + s * (k[1] + s * (k[2] + s * k[3])));
    let dpoly = 1.0 + s * (3.0 * k[0] + s * (5.0 * k[1] + s * (7.0 * k[2] + s * 9.0 * k[3])));
    (theta * poly, dpoly)
}

/// `theta -> theta_d` is increasing on `[0, sqrt(theta2)]`.
#[inline]
fn equidistant_valid(k: &[f64; 4], theta2: f64) -> bool {
    let c = [1.0, 3.0 * k[0], 5.0 * k[1], 7.0 * k[2], 9.0 * k[3]];
    positive_on(&c, theta2)
}

/// Newton in `theta` for `theta_d(theta) = theta_d`.
fn undistort_equidistant(k: &[f64; 4], theta_d: f64) -> Option<f64> {
    let s0 = theta_d * theta_d;
    let poly0 = 1.0 + s0 * (k[0] + s0 * (k[1] + s0 * (k[2] + s0 * k[3])));
    let mut theta = if poly0 > 0.2 && poly0 < 5.0 {
        (theta_d / poly0).min(MAX_THETA)
    } else {
        theta_d.min(MAX_THETA)
    };
    let (f0, mut g) = equidistant_poly(k, theta);
    let mut res = f0 - theta_d;
    let mut converged = false;
    for _ in 0..UNDISTORT_MAX_ITERS {
        if res.abs() < UNDISTORT_TOL {
            converged = true;
            break;
        }
        if !(g.is_finite() && g > 0.0) {
            return None;
        }
        let step = res / g;
        let mut t = 1.0;
        let mut accepted = false;
        for _ in 0..UNDISTORT_MAX_HALVINGS {
            let trial = (theta - step * t).clamp(0.0, MAX_THETA);
            let (ft, gt) = equidistant_poly(k, trial);
            let rt = ft - theta_d;
            if rt.abs() < res.abs() {
                (theta, g, res) = (trial, gt, rt);
                accepted = true;
                break;
            }
            t *= 0.5;
        }
        if !accepted {
            break;
        }
    }
    if !(converged || res.abs() < UNDISTORT_TOL) {
        return None;
    }
    (theta < MAX_THETA && equidistant_valid(k, theta * theta)).then_some(theta)
}

// ---------------------------------------------------------------------------
// Positivity of a polynomial on an interval (valid-range test).

/// `p(s) = sum_j c[j] s^j` by Horner.
#[inline]
fn poly_eval(c: &[f64; 5], s: f64) -> f64 {
    c[0] + s * (c[1] + s * (c[2] + s * (c[3] + s * c[4])))
}

fn poly_derivative(c: &[f64; 5]) -> [f64; 5] {
    [c[1], 2.0 * c[2], 3.0 * c[3], 4.0 * c[4], 0.0]
}

/// True if `p(s) > 0` for every `s` in `[0, s_max]`, given `p(0) = c[0] > 0`.
#[inline]
fn positive_on(c: &[f64; 5], s_max: f64) -> bool {
    if !(s_max.is_finite() && s_max >= 0.0) {
        return false;
    }
    // Cheap sufficient bound: the negative terms are largest in magnitude at s_max.
    let mut lower = c[0];
    let mut sp = 1.0;
    for &cj in &c[1..] {
        sp *= s_max;
        if cj < 0.0 {
            lower += cj * sp;
        }
    }
    if lower > 0.0 {
        return true;
    }
    positive_on_exact(c, s_max)
}

/// Exact test: p > 0 at `s_max` and at every critical point inside.
#[cold]
fn positive_on_exact(c: &[f64; 5], s_max: f64) -> bool {
    if !(c[0] > 0.0 && poly_eval(c, s_max) > 0.0) {
        return false;
    }
    let mut crit = [0.0; 4];
    let n = real_roots_in(&poly_derivative(c), 0.0, s_max, &mut crit);
    crit[..n].iter().all(|&s| poly_eval(c, s) > 0.0)
}

/// Simple real roots of a polynomial of degree <= 4 strictly inside
/// `(lo, hi)`, ascending: the roots of the derivative split the interval
/// into monotone pieces, each bisected where it changes sign.
fn real_roots_in(c: &[f64; 5], lo: f64, hi: f64, out: &mut [f64; 4]) -> usize {
    let mut deg = 0;
    for (j, &cj) in c.iter().enumerate() {
        if cj != 0.0 {
            deg = j;
        }
    }
    match deg {
        0 => 0,
        1 => {
            let r = -c[0] / c[1];
            if r > lo && r < hi {
                out[0] = r;
                1
            } else {
                0
            }
        }
        _ => {
            let mut crit = [0.0; 4];
            let nc = real_roots_in(&poly_derivative(c), lo, hi, &mut crit);
            let mut n = 0;
            let mut a = lo;
            for &b in crit[..nc].iter().chain(std::iter::once(&hi)) {
                if let Some(r) = bisect(c, a, b) {
                    if n < out.len() {
                        out[n] = r;
                        n += 1;
                    }
                }
                a = b;
            }
            n
        }
    }
}

/// Root of `p` in `(a, b)` if it changes sign there (p monotone on it).
fn bisect(c: &[f64; 5], mut a: f64, mut b: f64) -> Option<f64> {
    let mut fa = poly_eval(c, a);
    let fb = poly_eval(c, b);
    let sign_change = fa * fb < 0.0; // false for NaN too
    if !sign_change {
        return None;
    }
    for _ in 0..200 {
        let mid = 0.5 * (a + b);
        if mid <= a || mid >= b {
            break;
        }
        let fm = poly_eval(c, mid);
        if fm == 0.0 {
            return Some(mid);
        }
        if (fm < 0.0) == (fa < 0.0) {
            a = mid;
            fa = fm;
        } else {
            b = mid;
        }
    }
    Some(0.5 * (a + b))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn mild() -> CameraModel {
        CameraModel {
            width: 640,
            height: 480,
            fx: 380.0,
            fy: 381.0,
            cx: 319.5,
            cy: 239.5,
            distortion: Distortion::RadTan {
                k1: -0.05,
                k2: 0.01,
                p1: 5e-4,
                p2: -3e-4,
                k3: 0.0,
            },
        }
    }

    /// Strong barrel: k1 = -0.3 with the positive k2 real lenses of this
    /// strength have (k1 alone folds at r = 1.05, inside the image corners).
    fn barrel() -> CameraModel {
        CameraModel {
            distortion: Distortion::RadTan {
                k1: -0.3,
                k2: 0.1,
                p1: 1e-3,
                p2: -5e-4,
                k3: -0.01,
            },
            ..mild()
        }
    }

    /// Fisheye with a horizontal field of view of 184 degrees (corners at 117).
    fn fisheye() -> CameraModel {
        CameraModel {
            width: 640,
            height: 480,
            fx: 200.0,
            fy: 200.0,
            cx: 320.0,
            cy: 240.0,
            distortion: Distortion::Equidistant {
                k1: -0.01,
                k2: 0.004,
                k3: -0.001,
                k4: 0.0001,
            },
        }
    }

    fn pinhole() -> CameraModel {
        CameraModel {
            distortion: Distortion::None,
            ..mild()
        }
    }

    fn models() -> [CameraModel; 4] {
        [pinhole(), mild(), barrel(), fisheye()]
    }

    /// Every pixel of the image unprojects and projects back within 1e-6 px.
    fn check_whole_image(cam: &CameraModel) {
        let mut worst: f64 = 0.0;
        for v in 0..cam.height {
            for u in 0..cam.width {
                let px = Vector2::new(f64::from(u), f64::from(v));
                let b = cam
                    .unproject(&px)
                    .unwrap_or_else(|| panic!("pixel {u},{v} did not unproject"));
                assert!((b.norm() - 1.0).abs() < 1e-12);
                let back = cam
                    .project(&b)
                    .unwrap_or_else(|| panic!("bearing of {u},{v} did not project"));
                worst = worst.max((back - px).norm());
            }
        }
        assert!(worst < 1e-6, "worst round trip {worst} px");
    }

    #[test]
    fn whole_image_mild_radtan() {
        check_whole_image(&mild());
    }

    #[test]
    fn whole_image_strong_barrel() {
        check_whole_image(&barrel());
    }

    #[test]
    fn whole_image_fisheye_180() {
        let cam = fisheye();
        check_whole_image(&cam);
        // The left/right edge centres really are beyond 90 degrees.
        let b = cam.unproject(&Vector2::new(0.0, 240.0)).unwrap();
        assert!(b.z < 0.0, "edge bearing {b}");
    }

    #[test]
    fn corners_converge() {
        for cam in models() {
            let (w, h) = (f64::from(cam.width), f64::from(cam.height));
            for px in [
                [0.0, 0.0],
                [w - 1.0, 0.0],
                [0.0, h - 1.0],
                [w - 1.0, h - 1.0],
            ] {
                let px = Vector2::from(px);
                let b = cam.unproject(&px).expect("corner unprojects");
                assert!((cam.project(&b).unwrap() - px).norm() < 1e-9);
            }
        }
    }

    #[test]
    fn fold_is_rejected() {
        // k1 = -0.3 alone: r (1 - 0.3 r^2) peaks at r^2 = 1/0.9, r_d = 0.703.
        let cam = CameraModel {
            distortion: Distortion::RadTan {
                k1: -0.3,
                k2: 0.0,
                p1: 0.0,
                p2: 0.0,
                k3: 0.0,
            },
            ..mild()
        };
        let inside = Vector3::new(1.0, 0.0, 1.0); // r^2 = 1 < 1.111
        let beyond = Vector3::new(1.1, 0.0, 1.0); // r^2 = 1.21
        assert!(cam.project(&inside).is_some());
        assert!(cam.project(&beyond).is_none());
        // A pixel at distorted radius 0.75 > 0.703 has no ray.
        assert!(cam
            .unproject(&Vector2::new(cam.cx + 0.75 * cam.fx, cam.cy))
            .is_none());
        // Just inside the peak it round trips.
        let px = Vector2::new(cam.cx + 0.70 * cam.fx, cam.cy);
        let b = cam.unproject(&px).unwrap();
        assert!((cam.project(&b).unwrap() - px).norm() < 1e-6);
        // Fisheye whose theta_d(theta) peaks before pi rejects points behind.
        let fe = CameraModel {
            distortion: Distortion::Equidistant {
                k1: -0.05,
                k2: 0.0,
                k3: 0.0,
                k4: 0.0,
            },
            ..fisheye()
        };
        // 1 - 0.15 t = 0 at theta = 2.58 rad.
        assert!(fe.project(&Vector3::new(1.0, 0.0, -1.5)).is_some()); // 2.55 rad
        assert!(fe.project(&Vector3::new(1.0, 0.0, -2.0)).is_none()); // 2.68 rad
    }

    #[test]
    fn behind_and_degenerate_points() {
        let p = pinhole();
        assert!(p.project(&Vector3::new(0.1, 0.2, -1.0)).is_none());
        assert!(p.project(&Vector3::new(0.1, 0.2, 0.0)).is_none());
        assert!(p.project(&Vector3::zeros()).is_none());
        let f = fisheye();
        assert!(f.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
        assert!(f.project(&Vector3::zeros()).is_none());
        // Sideways and slightly backwards: fine for the fisheye.
        assert!(f.project(&Vector3::new(1.0, 0.0, -0.1)).is_some());
        // On the axis.
        let px = f.project(&Vector3::new(0.0, 0.0, 2.0)).unwrap();
        assert!((px - Vector2::new(f.cx, f.cy)).norm() < 1e-12);
    }

    #[test]
    fn non_finite_input_is_none() {
        for cam in models() {
            for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                assert!(cam.unproject(&Vector2::new(bad, 10.0)).is_none());
                assert!(cam.unproject(&Vector2::new(10.0, bad)).is_none());
                assert!(cam.project(&Vector3::new(bad, 0.0, 1.0)).is_none());
                assert!(cam.project(&Vector3::new(0.0, 0.0, bad)).is_none());
                assert!(cam
                    .project_with_jacobian(&Vector3::new(0.0, bad, 1.0))
                    .is_none());
                assert!(!cam.in_image(&Vector2::new(bad, 10.0)));
            }
        }
        let broken = CameraModel {
            fx: f64::NAN,
            ..mild()
        };
        assert!(broken.unproject(&Vector2::new(1.0, 1.0)).is_none());
        assert!(broken.project(&Vector3::new(0.0, 0.0, 1.0)).is_none());
    }

    #[test]
    fn in_image_and_pixel_to_angle() {
        let cam = mild();
        assert!(cam.in_image(&Vector2::new(0.0, 0.0)));
        assert!(cam.in_image(&Vector2::new(639.99, 479.99)));
        assert!(!cam.in_image(&Vector2::new(640.0, 10.0)));
        assert!(!cam.in_image(&Vector2::new(10.0, 480.0)));
        assert!(!cam.in_image(&Vector2::new(-0.01, 10.0)));
        assert!((cam.pixel_to_angle(1.0) - 1.0 / 380.5).abs() < 1e-15);
        // One pixel at the centre subtends that angle.
        let c = Vector2::new(cam.cx, cam.cy);
        let a = cam.unproject(&c).unwrap();
        let b = cam.unproject(&(c + Vector2::new(1.0, 0.0))).unwrap();
        let ang = a.angle(&b);
        assert!((ang - 1.0 / cam.fx).abs() < 1e-3 / cam.fx);
    }

    fn check_jacobian(cam: &CameraModel, p: &Vector3<f64>) {
        let (px, jac) = cam.project_with_jacobian(p).expect("projects");
        assert_eq!(Some(px), cam.project(p));
        let h = 1e-6 * p.norm();
        let mut num = Matrix2x3::zeros();
        for c in 0..3 {
            let mut dp = Vector3::zeros();
            dp[c] = h;
            let plus = cam.project(&(p + dp)).expect("projects");
            let minus = cam.project(&(p - dp)).expect("projects");
            num.set_column(c, &((plus - minus) / (2.0 * h)));
        }
        let scale = jac.norm().max(1.0);
        assert!(
            (num - jac).norm() < 1e-6 * scale,
            "analytic {jac} numeric {num} at {p}"
        );
    }

    #[test]
    fn jacobian_special_points() {
        for cam in models() {
            check_jacobian(&cam, &Vector3::new(0.0, 0.0, 3.0));
            check_jacobian(&cam, &Vector3::new(1e-7, -2e-7, 1.0));
            check_jacobian(&cam, &Vector3::new(0.5, -0.3, 1.2));
        }
        // Fisheye sideways, backwards, and just around the series switch.
        let f = fisheye();
        check_jacobian(&f, &Vector3::new(1.0, 0.2, 0.0));
        check_jacobian(&f, &Vector3::new(0.3, -1.0, -0.4));
        check_jacobian(&f, &Vector3::new(0.999e-4, 0.0, 1.0));
        check_jacobian(&f, &Vector3::new(1.001e-4, 0.0, 1.0));
        check_jacobian(&f, &Vector3::new(0.0, 3e-3, 1.0));
    }

    fn pixel_strategy(cam: CameraModel) -> impl Strategy<Value = Vector2<f64>> {
        (0.0..f64::from(cam.width), 0.0..f64::from(cam.height))
            .prop_map(|(u, v)| Vector2::new(u, v))
    }

    proptest! {
        #[test]
        fn prop_pixel_round_trip(which in 0usize..4, frac in (0.0..1.0f64, 0.0..1.0f64)) {
            let cam = models()[which];
            let px = Vector2::new(frac.0 * f64::from(cam.width), frac.1 * f64::from(cam.height));
            let b = cam.unproject(&px);
            prop_assert!(b.is_some());
            let b = b.unwrap();
            prop_assert!((b.norm() - 1.0).abs() < 1e-12);
            let back = cam.project(&(b * 7.5)).unwrap();
            prop_assert!((back - px).norm() < 1e-6, "{} -> {}", px, back);
        }

        #[test]
        fn prop_point_round_trip(which in 0usize..4,
                                 px in pixel_strategy(mild()),
                                 depth in 0.05..100.0f64) {
            // Points whose pixels fall in the image (generated through the
            // image, scaled by an arbitrary depth).
            let cam = models()[which];
            let b = cam.unproject(&px).unwrap();
            let p = b * depth;
            let px2 = cam.project(&p).unwrap();
            let b2 = cam.unproject(&px2).unwrap();
            prop_assert!((b2 - p / p.norm()).norm() < 1e-9);
        }

        #[test]
        fn prop_fisheye_sphere_round_trip(x in -1.0..1.0f64, y in -1.0..1.0f64, z in -0.9..1.0f64) {
            // Any direction within 154 degrees of the axis.
            let cam = fisheye();
            let p = Vector3::new(x, y, z);
            prop_assume!(p.norm() > 1e-3 && p.z / p.norm() > -0.9);
            let px = cam.project(&p).unwrap();
            let b = cam.unproject(&px).unwrap();
            prop_assert!((b - p.normalize()).norm() < 1e-9);
        }

        #[test]
        fn prop_jacobian(which in 0usize..4, px in pixel_strategy(mild()), depth in 0.2..20.0f64) {
            let cam = models()[which];
            let p = cam.unproject(&px).unwrap() * depth;
            check_jacobian(&cam, &p);
        }
    }

    #[test]
    fn polynomial_positivity() {
        // 1 - 3 s + 2 s^2 = (1 - s)(1 - 2 s): roots 0.5 and 1.
        let c = [1.0, -3.0, 2.0, 0.0, 0.0];
        assert!(positive_on(&c, 0.49));
        assert!(!positive_on(&c, 0.51));
        assert!(!positive_on(&c, 3.0)); // positive again at 3, but not in between
                                        // (s - 1)^2 (s - 2)^2 / 4 + 0.01 > 0 everywhere; fast bound fails.
        let c = [1.01, -3.0, 3.25, -1.5, 0.25];
        assert!(positive_on(&c, 10.0));
        // ... minus 0.02 dips below zero on (0.829, 1.276) and (1.724, 2.171).
        let c = [0.99, -3.0, 3.25, -1.5, 0.25];
        assert!(positive_on(&c, 0.8));
        assert!(!positive_on(&c, 0.85));
        assert!(!positive_on(&c, 3.0));
        assert!(!positive_on(&c, f64::NAN));
        assert!(!positive_on(&c, f64::INFINITY));
    }
}
