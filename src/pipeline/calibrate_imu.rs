//! The camera-IMU calibration from motion, pattern-free: the IMU's rotation
//! in the rig `X = R_rig_imu`, the camera-IMU time offset `d` and the gyro
//! bias `b_g`, from the vision rotations of the rig and the gyro over the
//! same intervals (the paper's rotation calibration, Sec. III-B, applied to
//! the IMU as to a further camera).
//!
//! # Measurements
//! Every motion of [`super::calibrate`] is a frame pair `(s, c)` at camera
//! times `t_s < t_c` with camera 0's rotation `A_c0 = R_c_s` estimated by
//! the five-point solver; in the rig frame `A = R_rig_c0 A_c0 R_rig_c0^T`.
//! The gyro gives the IMU's rotation over the same interval: a sample
//! stamped `t` was taken at camera time `t + d` (`crate::stream::imu`), so
//! the interval is `[t_s - d, t_c - d]` in stamps, and
//! ```text
//! R_s_c(d, b) = prod_k Exp((omega(tau_k) - b) dtau_k)     (midpoint rule)
//! B(d, b)     = R_s_c(d, b)^T                             (R_c_s, as A)
//! ```
//! where the product runs over the pieces of the sample intervals that
//! overlap `[t_s - d, t_c - d]` (clipped, with `omega` interpolated linearly
//! between samples at the piece's middle), so `B` is continuous in `d`.
//! Rigidity gives `A X = X B`, the hand-eye equation of the cameras.
//!
//! # Solution
//! For a candidate offset `d`:
//! 1. `X` from Park-Martin's closed form on `(A_i, B_i(d, b))`
//!    ([`hand_eye_rotation_park_martin`]), over the motions that pass the
//!    conjugacy check `|angle(A_i) - angle(B_i)| <= max_angle_mismatch_deg`
//!    (it needs no `X`), then over those whose residual is also below
//!    `max_residual_deg` (failed vision estimates out);
//! 2. the bias, by Gauss-Newton on `X^T A_i X = Exp(b T_i) B_i(d, 0)` to
//!    first order: `b = sum_i T_i Log(X^T A_i X B_i^T) / sum_i T_i^2` with
//!    `T_i = t_c - t_s` (the residual is re-evaluated with `B_i(d, b)`
//!    integrated anew, so the update is exact to second order), then `X`
//!    again; four rounds;
//! 3. the cost `C(d) = sum_i rho(|Log(A_i^T X B_i X^T)|)` over every motion,
//!    with a Huber `rho` (threshold `huber_deg`), robust to the few failed
//!    vision estimates.
//!
//! The vision rotations `A` come from every camera at once (the caller,
//! [`super::calibrate`]): a single narrow camera's rotation is biased by the
//! translation-rotation ambiguity, which the gyro does not share (measured:
//! 2 deg RMS residual and 16 deg error from camera 0 alone on the built-in
//! flight, 0.01 deg and 0.3 deg from the rig).
//!
//! # Observability
//! The offset is seen through the change of the rotation rate over a
//! motion (`B(d) ~ Exp(omega(t_c) d) B(0) Exp(-omega(t_s) d)`): the smooth
//! built-in loop, nearly constant in rate, leaves it to a few ms; the
//! aggressive flight's yaw bursts and vibration fix it within 0.3 ms. A
//! constant bias and a tilt of `X` look alike when the rotation rate is
//! constant about one axis, and are separated by varied rotation axes.
//!
//! `d` minimises `C(d)`: a grid over `[-max_offset_ms, +max_offset_ms]` at
//! `grid_step_ms`, then a golden-section search in the bracket of the best
//! grid point down to 1 us (sub-sample: `C` is smooth in `d` thanks to the
//! clipped integration). `X` is finally refined robustly
//! ([`refine_hand_eye_rotation`]) at the chosen `d` and bias. Only motions
//! whose interval, shifted by any candidate offset, lies inside the IMU's
//! samples are used, so every `C(d)` sums the same terms.
//!
//! Offline code (`spherevo calibrate`): it allocates freely.

use nalgebra::{Rotation3, Vector3};

use crate::geometry::calib_rotation::{hand_eye_rotation_park_martin, refine_hand_eye_rotation};
use crate::geometry::EstimateError;
use crate::stream::ImuSample;

/// Parameters of the camera-IMU calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuCalibrateOptions {
    /// Largest `|d|` searched, ms.
    pub max_offset_ms: f64,
    /// Step of the coarse grid over `d`, ms.
    pub grid_step_ms: f64,
    /// Huber threshold of the cost, degrees.
    pub huber_deg: f64,
    /// Fewest usable motions.
    pub min_motions: usize,
    /// Largest `|angle(A) - angle(B)|` of a motion used to solve for `X`
    /// and the bias at a candidate offset, degrees (the conjugacy check of
    /// the cameras' calibration: it needs no `X`).
    pub max_angle_mismatch_deg: f64,
    /// Largest residual of a motion used for the second solve of `X` and
    /// the bias at a candidate offset, degrees.
    pub max_residual_deg: f64,
}

impl Default for ImuCalibrateOptions {
    fn default() -> Self {
        Self {
            max_offset_ms: 50.0,
            grid_step_ms: 1.0,
            huber_deg: 0.3,
            min_motions: 10,
            max_angle_mismatch_deg: 1.0,
            max_residual_deg: 1.0,
        }
    }
}

/// One vision motion: camera 0's rotation `A_c0 = R_c_s` between the frame
/// sets at camera times `t_start_ns` (s) and `t_end_ns` (c).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VisionMotion {
    pub t_start_ns: u64,
    pub t_end_ns: u64,
    pub r_c0: Rotation3<f64>,
}

/// The result of [`calibrate_imu`].
#[derive(Debug, Clone, PartialEq)]
pub struct ImuCalibration {
    /// `R_rig_imu`.
    pub r_rig_imu: Rotation3<f64>,
    /// `d`, ms: a sample stamped `t` was taken at camera time `t + d`.
    pub time_offset_ms: f64,
    /// Gyro bias, rad/s (IMU frame).
    pub gyro_bias_rad_s: Vector3<f64>,
    /// Motions used.
    pub measurements: usize,
    /// RMS `AX = XB` residual angle at the solution, degrees.
    pub residual_deg: f64,
    /// Angle to a reference `R_rig_imu` (ground truth), degrees.
    pub rotation_error_deg: Option<f64>,
}

/// Why the camera-IMU calibration failed.
#[derive(Debug, thiserror::Error)]
pub enum ImuCalibrateError {
    #[error(
        "{usable} of {motions} motions lie inside the IMU's samples ({samples} samples): \
         need at least {need}"
    )]
    TooFewMotions {
        motions: usize,
        usable: usize,
        samples: usize,
        need: usize,
    },
    #[error("invalid options: {0}")]
    Options(String),
    #[error("cannot solve AX = XB for R_rig_imu: {0}")]
    Solve(#[from] EstimateError),
}

/// Seconds of a stamp relative to `origin_ns` (keeps f64 precision).
fn secs(t_ns: u64, origin_ns: u64) -> f64 {
    (t_ns as f64 - origin_ns as f64) * 1e-9
}

/// The gyro samples as (time s, omega), relative to the first stamp.
struct Gyro {
    t: Vec<f64>,
    omega: Vec<Vector3<f64>>,
    origin_ns: u64,
}

impl Gyro {
    fn new(samples: &[ImuSample]) -> Self {
        let origin_ns = samples.first().map_or(0, |s| s.timestamp_ns);
        let mut t = Vec::with_capacity(samples.len());
        let mut omega = Vec::with_capacity(samples.len());
        for s in samples.iter().filter(|s| s.is_finite()) {
            let ts = secs(s.timestamp_ns, origin_ns);
            // Stamps must increase (a bag's do); anything else is skipped.
            if t.last().is_some_and(|&last| ts <= last) {
                continue;
            }
            t.push(ts);
            omega.push(s.gyro_rad_s);
        }
        Self {
            t,
            omega,
            origin_ns,
        }
    }

    fn covers(&self, a: f64, b: f64) -> bool {
        match (self.t.first(), self.t.last()) {
            (Some(&first), Some(&last)) => first <= a && b <= last,
            _ => false,
        }
    }

    /// `R_s_c = prod Exp((omega - bias) dtau)` over `[a, b]` (module doc).
    fn integrate(&self, a: f64, b: f64, bias: &Vector3<f64>) -> Rotation3<f64> {
        let mut r = Rotation3::identity();
        let start = self.t.partition_point(|&t| t <= a).saturating_sub(1);
        for k in start..self.t.len().saturating_sub(1) {
            let (t0, t1) = (self.t[k], self.t[k + 1]);
            if t0 >= b {
                break;
            }
            let (lo, hi) = (t0.max(a), t1.min(b));
            if hi <= lo {
                continue;
            }
            let mid = 0.5 * (lo + hi);
            let u = (mid - t0) / (t1 - t0);
            let w = self.omega[k] * (1.0 - u) + self.omega[k + 1] * u;
            r *= Rotation3::from_scaled_axis((w - bias) * (hi - lo));
        }
        r
    }
}

/// The usable motions in the rig frame: `(A, t_s, t_c)` in IMU seconds.
struct Problem {
    gyro: Gyro,
    a: Vec<Rotation3<f64>>,
    t_s: Vec<f64>,
    t_c: Vec<f64>,
    huber_rad: f64,
    max_mismatch_rad: f64,
    max_residual_rad: f64,
}

/// One candidate offset's solution.
struct Solution {
    x: Rotation3<f64>,
    bias: Vector3<f64>,
    cost: f64,
    b: Vec<Rotation3<f64>>,
}

impl Problem {
    fn rotations_b(&self, d_s: f64, bias: &Vector3<f64>) -> Vec<Rotation3<f64>> {
        self.t_s
            .iter()
            .zip(&self.t_c)
            .map(|(&s, &c)| self.gyro.integrate(s - d_s, c - d_s, bias).transpose())
            .collect()
    }

    fn residual(a: &Rotation3<f64>, x: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
        (a.transpose() * x * b * x.transpose()).angle()
    }

    fn huber(&self, r: f64) -> f64 {
        let k = self.huber_rad;
        if r <= k {
            0.5 * r * r
        } else {
            k * (r - 0.5 * k)
        }
    }

    /// Park-Martin on the motions of `keep`.
    fn closed_form(
        &self,
        b: &[Rotation3<f64>],
        keep: &[bool],
    ) -> Result<Rotation3<f64>, EstimateError> {
        let (mut a_in, mut b_in) = (Vec::with_capacity(b.len()), Vec::with_capacity(b.len()));
        for ((ai, bi), &k) in self.a.iter().zip(b).zip(keep) {
            if k {
                a_in.push(*ai);
                b_in.push(*bi);
            }
        }
        hand_eye_rotation_park_martin(&a_in, &b_in)
    }

    /// Steps 1-3 of the module doc at offset `d_s` (seconds). `X` and the
    /// bias are solved on the motions that pass the conjugacy check, then
    /// again on those whose residual is below `max_residual_deg`; the cost
    /// sums every motion.
    fn solve_at(&self, d_s: f64) -> Result<Solution, EstimateError> {
        let mut bias = Vector3::zeros();
        let mut b = self.rotations_b(d_s, &bias);
        let mut keep: Vec<bool> = self
            .a
            .iter()
            .zip(&b)
            .map(|(ai, bi)| (ai.angle() - bi.angle()).abs() <= self.max_mismatch_rad)
            .collect();
        let mut x = self.closed_form(&b, &keep)?;
        for round in 0..4 {
            if round == 1 {
                for (k, (ai, bi)) in keep.iter_mut().zip(self.a.iter().zip(&b)) {
                    *k = *k && Self::residual(ai, &x, bi) <= self.max_residual_rad;
                }
            }
            let (mut num, mut den) = (Vector3::zeros(), 0.0);
            for (i, (ai, bi)) in self.a.iter().zip(&b).enumerate() {
                if !keep[i] {
                    continue;
                }
                let big_t = self.t_c[i] - self.t_s[i];
                let e = (x.transpose() * ai * x * bi.transpose()).scaled_axis();
                // Huber weight on the bias step too.
                let w = if e.norm() <= self.huber_rad {
                    1.0
                } else {
                    self.huber_rad / e.norm()
                };
                num += e * (big_t * w);
                den += big_t * big_t * w;
            }
            if den > 0.0 {
                bias += num / den;
            }
            b = self.rotations_b(d_s, &bias);
            x = self.closed_form(&b, &keep)?;
        }
        let cost = self
            .a
            .iter()
            .zip(&b)
            .map(|(ai, bi)| self.huber(Self::residual(ai, &x, bi)))
            .sum();
        Ok(Solution { x, bias, cost, b })
    }
}

/// Calibrates `R_rig_imu`, the time offset and the gyro bias (module doc)
/// from camera 0's `motions`, the IMU `samples` (oldest first) and
/// `r_rig_c0`.
pub fn calibrate_imu(
    motions: &[VisionMotion],
    samples: &[ImuSample],
    r_rig_c0: &Rotation3<f64>,
    opts: &ImuCalibrateOptions,
) -> Result<ImuCalibration, ImuCalibrateError> {
    let ok = |v: f64| v.is_finite() && v > 0.0;
    if !(ok(opts.max_offset_ms) && ok(opts.grid_step_ms) && ok(opts.huber_deg)) {
        return Err(ImuCalibrateError::Options(format!(
            "max offset {} ms, grid step {} ms, Huber threshold {} deg: expected positive numbers",
            opts.max_offset_ms, opts.grid_step_ms, opts.huber_deg
        )));
    }
    let gyro = Gyro::new(samples);
    let max_s = opts.max_offset_ms * 1e-3;
    let mut problem = Problem {
        a: Vec::new(),
        t_s: Vec::new(),
        t_c: Vec::new(),
        huber_rad: opts.huber_deg.to_radians(),
        max_mismatch_rad: opts.max_angle_mismatch_deg.to_radians(),
        max_residual_rad: opts.max_residual_deg.to_radians(),
        gyro,
    };
    for m in motions {
        let (s, c) = (
            secs(m.t_start_ns, problem.gyro.origin_ns),
            secs(m.t_end_ns, problem.gyro.origin_ns),
        );
        if c > s && problem.gyro.covers(s - max_s, c + max_s) {
            problem.a.push(*r_rig_c0 * m.r_c0 * r_rig_c0.transpose());
            problem.t_s.push(s);
            problem.t_c.push(c);
        }
    }
    let usable = problem.a.len();
    if usable < opts.min_motions.max(2) {
        return Err(ImuCalibrateError::TooFewMotions {
            motions: motions.len(),
            usable,
            samples: samples.len(),
            need: opts.min_motions.max(2),
        });
    }

    // Coarse grid.
    let steps = (opts.max_offset_ms / opts.grid_step_ms).floor() as i64;
    let step_s = opts.grid_step_ms * 1e-3;
    let mut best: Option<(f64, f64)> = None; // (d, cost)
    for k in -steps..=steps {
        let d = k as f64 * step_s;
        if let Ok(sol) = problem.solve_at(d) {
            if best.is_none_or(|(_, c)| sol.cost < c) {
                best = Some((d, sol.cost));
            }
        }
    }
    let (d0, _) = best.ok_or(EstimateError::Degenerate(
        "no candidate offset gives a solution",
    ))?;

    // Golden-section search in [d0 - step, d0 + step].
    let cost = |d: f64| problem.solve_at(d).map_or(f64::INFINITY, |s| s.cost);
    let g = 0.5 * (5f64.sqrt() - 1.0);
    let (mut lo, mut hi) = (d0 - step_s, d0 + step_s);
    let mut x1 = hi - g * (hi - lo);
    let mut x2 = lo + g * (hi - lo);
    let (mut f1, mut f2) = (cost(x1), cost(x2));
    while hi - lo > 1e-6 {
        if f1 < f2 {
            hi = x2;
            x2 = x1;
            f2 = f1;
            x1 = hi - g * (hi - lo);
            f1 = cost(x1);
        } else {
            lo = x1;
            x1 = x2;
            f1 = f2;
            x2 = lo + g * (hi - lo);
            f2 = cost(x2);
        }
    }
    let d = 0.5 * (lo + hi);
    let sol = problem.solve_at(d)?;
    let (x, rms_deg) = match refine_hand_eye_rotation(&problem.a, &sol.b, &sol.x) {
        Ok(v) => v,
        Err(_) => {
            let sum_sq: f64 = problem
                .a
                .iter()
                .zip(&sol.b)
                .map(|(ai, bi)| Problem::residual(ai, &sol.x, bi).powi(2))
                .sum();
            (sol.x, (sum_sq / usable as f64).sqrt().to_degrees())
        }
    };
    Ok(ImuCalibration {
        r_rig_imu: x,
        time_offset_ms: d * 1e3,
        gyro_bias_rad_s: sol.bias,
        measurements: usable,
        residual_deg: rms_deg,
        rotation_error_deg: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::aggressive::Aggressive;
    use crate::sim::flight::Flight;
    use crate::sim::imu::{synthesize, ImuNoise, ImuSpec};
    use crate::sim::trajectory::Trajectory;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// Motions of camera 0 from the true trajectory (with `noise_deg` of
    /// rotation noise per axis), every 6th frame to the 6th after it.
    fn motions(
        flight: &dyn Trajectory,
        r_rig_c0: &Rotation3<f64>,
        noise_deg: f64,
    ) -> Vec<VisionMotion> {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = Normal::new(0.0, noise_deg.to_radians().max(1e-12)).unwrap();
        let r_c0 = |t: f64| flight.pose_at(t).rotation.to_rotation_matrix() * r_rig_c0;
        (1..250)
            .map(|k| {
                let (s, c) = (k as f64 * 0.1, k as f64 * 0.1 + 0.2);
                let r_s_c = r_c0(s).transpose() * r_c0(c);
                let e = Vector3::new(n.sample(&mut rng), n.sample(&mut rng), n.sample(&mut rng));
                VisionMotion {
                    t_start_ns: (s * 1e9) as u64,
                    t_end_ns: (c * 1e9) as u64,
                    r_c0: Rotation3::from_scaled_axis(e) * r_s_c.transpose(),
                }
            })
            .collect()
    }

    /// With motions of the aggressive flight (tilts, yaw bursts) known to
    /// 0.02 deg, a 5 ms offset, a non-trivial mount and Pixhawk noise (bias
    /// included), the offset comes back within 0.2 ms, the rotation within
    /// 0.1 deg and the bias within 0.02 deg/s. (On the smooth built-in loop,
    /// whose rotation rate is nearly constant about a nearly vertical axis,
    /// a constant bias and a tilt of `X` look alike: 0.2 deg there.)
    #[test]
    fn recovers_offset_rotation_and_bias_from_exact_motions() {
        let flight = Aggressive::new(3);
        let r_rig_imu = Rotation3::from_euler_angles(0.4, -0.3, 2.0);
        let r_rig_c0 = Rotation3::from_euler_angles(0.0, 0.1, 0.0);
        let spec = ImuSpec {
            rate_hz: 200.0,
            r_rig_imu,
            noise: ImuNoise::pixhawk_class(),
            time_offset_s: 0.005,
            seed: 2,
        };
        let samples = synthesize(&flight, &spec, 0.0, 26.0);
        // The bias alone (same seed, so the same draws): the mean difference
        // between an IMU with only the bias and an ideal one.
        let mut bias_only = spec;
        bias_only.noise.gyro_noise_density = 0.0;
        let mut ideal = spec;
        ideal.noise = ImuNoise::ideal();
        let with_bias = synthesize(&flight, &bias_only, 0.0, 26.0);
        let clean = synthesize(&flight, &ideal, 0.0, 26.0);
        let b_true = with_bias
            .iter()
            .zip(&clean)
            .map(|(a, b)| a.gyro_rad_s - b.gyro_rad_s)
            .sum::<Vector3<f64>>()
            / clean.len() as f64;
        let m = motions(&flight, &r_rig_c0, 0.02);
        let cal = calibrate_imu(&m, &samples, &r_rig_c0, &ImuCalibrateOptions::default()).unwrap();
        let bias_err = (cal.gyro_bias_rad_s - b_true).norm().to_degrees();
        assert!(
            bias_err < 0.02,
            "bias error {bias_err} deg/s, {:?} vs {:?}",
            cal.gyro_bias_rad_s,
            b_true
        );
        let rot_err = (cal.r_rig_imu.transpose() * r_rig_imu).angle().to_degrees();
        assert!(
            (cal.time_offset_ms - 5.0).abs() < 0.2,
            "offset {} ms",
            cal.time_offset_ms
        );
        assert!(rot_err < 0.1, "rotation error {rot_err} deg");
        assert!(cal.measurements > 200);
        assert!(cal.gyro_bias_rad_s.norm() > 0.0);
    }

    #[test]
    fn too_few_motions_is_an_error_naming_the_counts() {
        let flight = Flight::builtin(3);
        let spec = ImuSpec {
            rate_hz: 200.0,
            r_rig_imu: Rotation3::identity(),
            noise: ImuNoise::ideal(),
            time_offset_s: 0.0,
            seed: 2,
        };
        let samples = synthesize(&flight, &spec, 0.0, 1.0);
        let m = motions(&flight, &Rotation3::identity(), 0.0);
        let e = calibrate_imu(
            &m,
            &samples,
            &Rotation3::identity(),
            &ImuCalibrateOptions::default(),
        )
        .unwrap_err();
        assert!(matches!(e, ImuCalibrateError::TooFewMotions { .. }), "{e}");
        assert!(e.to_string().contains("of 249 motions"), "{e}");
    }
}
