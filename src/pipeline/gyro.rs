//! The gyroscope between frame sets: the rig's rotation from the IMU samples
//! ([`GyroIntegrator`]), its covariance ([`GyroNoise`]), the online bias
//! estimate from vision ([`BiasFilter`]) and the gravity direction at the
//! start of a trajectory ([`GravityAlignment`]). Frames and clock of the
//! samples: `crate::stream::imu`.
//!
//! # Integration
//! A sample stamped `s` was taken at camera time `t = s + d` (rig file
//! `[imu] time_offset_ms` = `d`). Between consecutive samples `j-1, j` the
//! angular velocity is taken as linear in time (trapezoid), so with the bias
//! estimate `b_g` (IMU frame):
//! ```text
//! R_0_imu(t_j) = R_0_imu(t_j-1) exp(((omega_j-1 + omega_j) / 2 - b_g) dt_j)
//! ```
//! `0` is the IMU frame at the integrator's first sample. A frame time `T`
//! between two samples is interpolated on that segment (the mean rate over
//! `[t_j-1, T]` of the linear model); a `T` after the newest sample is
//! extrapolated at the newest rate for at most [`MAX_EXTRAPOLATION_NS`]. The
//! rig's rotation between two frame times `a < b` is then
//! ```text
//! R_rig(a)_rig(b) = R_rig_imu R_0_imu(a)^T R_0_imu(b) R_rig_imu^T
//! ```
//! (rotation of the rig at `b` in the rig frame at `a`; the estimation's
//! `R_c_K` is its transpose). The orientation is kept in the rig frame as
//! `R_0_rig(t) = R_rig_imu R_0_imu(t) R_rig_imu^T` for the callers.
//!
//! # Covariance
//! White rate noise of density `sigma_g` (rad/s/sqrt(Hz)) integrates to a
//! random walk of the angle; an unestimated bias of standard deviation
//! `sigma_b` (rad/s) to a drift. Per axis, for an interval `T`:
//! `var = sigma_g^2 T + sigma_b^2 T^2 + floor^2` (isotropic, hence the same in
//! the rig and the IMU frame).
//!
//! # Bias from vision ([`BiasFilter`])
//! Over a keyframe interval of `T` seconds in which vision estimated the
//! rotation well, `Log(R_vision^T R_gyro) / T` observes the mean bias in the
//! rig frame (first order: the bias rotates with the rig during `T`, which
//! the observation noise absorbs). A scalar Kalman filter per axis (random
//! walk of `sigma_rw^2` per second) fuses these observations; it is only
//! fed on keyframe intervals, which do not overlap, so the observations are
//! independent. The estimate is mapped to the IMU frame for integration.
//!
//! # Gravity ([`GravityAlignment`])
//! The accelerometer's specific force at rest points up. Rotated into the
//! trajectory's world (the rig frame at the first frame set, by the gyro
//! orientation at each sample) and averaged over the first
//! [`GRAVITY_WINDOW_NS`] (the take-off hover; the vehicle's accelerations
//! average out), `-mean(f_world)` is gravity's direction in the world. The
//! alignment `R_level_world` is the smallest rotation taking it to the
//! configured down axis (see `crate::publish::rig_pose`).

use nalgebra::{Isometry3, Matrix6, Rotation3, SMatrix, Unit, UnitQuaternion, Vector3};

use super::covariance::{from_upper_triangle, relative_covariance, upper_triangle};
use crate::geometry::refine_central::tangent_basis;
use crate::geometry::RelPose;
use crate::rig_file::ImuMount;
use crate::stream::{ImuSample, PoseEstimate};

/// Samples kept for the interpolation at frame times.
pub const HISTORY: usize = 512;
/// Longest extrapolation past the newest sample, nanoseconds.
pub const MAX_EXTRAPOLATION_NS: i64 = 50_000_000;
/// Largest gap between samples that is integrated (a longer one breaks the
/// chain: the integrator starts again).
pub const MAX_GAP_NS: i64 = 200_000_000;
/// Accelerometer averaging window at the start of a trajectory, ns.
pub const GRAVITY_WINDOW_NS: i64 = 1_000_000_000;

/// Gyro noise figures for the covariance (module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GyroNoise {
    /// White noise density `sigma_g`, rad/s/sqrt(Hz).
    pub noise_density: f64,
    /// Standard deviation of the bias left after estimation, rad/s.
    pub bias_sigma: f64,
    /// Bias random walk, rad/s^2/sqrt(Hz) (process noise of the filter).
    pub bias_random_walk: f64,
    /// Floor of the angle's standard deviation, rad (interpolation, clock
    /// jitter).
    pub floor_rad: f64,
}

impl Default for GyroNoise {
    /// A Pixhawk-class MEMS gyro under vibration: 0.01 deg/s/sqrt(Hz)
    /// white noise (datasheets of the ICM-20602/20689 give 0.004-0.006; the
    /// airframe's vibration adds to it), 0.3 deg/s initial bias, bias walk
    /// 2e-5 rad/s^2/sqrt(Hz).
    fn default() -> Self {
        Self {
            noise_density: 1.7e-4,
            bias_sigma: 0.005,
            bias_random_walk: 2e-5,
            floor_rad: 2e-4,
        }
    }
}

impl GyroNoise {
    /// Per-axis variance of the integrated angle over `dt_s` with the bias
    /// known to `bias_sigma` (module doc), rad^2.
    pub fn angle_var(&self, dt_s: f64, bias_sigma: f64) -> f64 {
        let t = dt_s.abs();
        self.noise_density * self.noise_density * t
            + bias_sigma * bias_sigma * t * t
            + self.floor_rad * self.floor_rad
    }
}

#[derive(Debug, Clone, Copy)]
struct Node {
    /// Camera time, ns.
    t_ns: i64,
    /// Bias-corrected rate, IMU frame, rad/s.
    omega: Vector3<f64>,
    /// `R_0_imu` at `t_ns`.
    r: Rotation3<f64>,
}

/// Integrates the gyro over time (module doc); fixed-size history, no
/// allocation.
#[derive(Debug, Clone)]
pub struct GyroIntegrator {
    r_rig_imu: Rotation3<f64>,
    offset_ns: i64,
    bias_imu: Vector3<f64>,
    ring: [Node; HISTORY],
    /// Index of the newest node.
    head: usize,
    len: usize,
    /// Samples integrated since the start.
    samples: u64,
    /// Chains started (a gap starts a new one: orientations of different
    /// chains are not comparable).
    epoch: u64,
}

impl GyroIntegrator {
    /// `r_rig_imu` maps IMU vectors into the rig; `time_offset_ms` is `d`.
    pub fn new(r_rig_imu: Rotation3<f64>, time_offset_ms: f64) -> Self {
        let offset_ns = if time_offset_ms.is_finite() {
            (time_offset_ms * 1e6).round() as i64
        } else {
            0
        };
        Self {
            r_rig_imu,
            offset_ns,
            bias_imu: Vector3::zeros(),
            ring: [Node {
                t_ns: 0,
                omega: Vector3::zeros(),
                r: Rotation3::identity(),
            }; HISTORY],
            head: 0,
            len: 0,
            samples: 0,
            epoch: 0,
        }
    }

    /// The current chain (see [`GyroIntegrator::push`]).
    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// `R_rig_imu`.
    pub fn r_rig_imu(&self) -> &Rotation3<f64> {
        &self.r_rig_imu
    }

    /// Forgets the history (the bias estimate is kept).
    pub fn reset(&mut self) {
        self.len = 0;
        self.head = 0;
        self.samples = 0;
        self.epoch += 1;
    }

    /// Samples integrated since the start.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// The bias used from now on, IMU frame, rad/s.
    pub fn set_bias_imu(&mut self, b: Vector3<f64>) {
        if b.iter().all(|v| v.is_finite()) {
            self.bias_imu = b;
        }
    }

    pub fn bias_imu(&self) -> Vector3<f64> {
        self.bias_imu
    }

    /// Camera time of a sample, ns.
    pub fn camera_time_ns(&self, s: &ImuSample) -> i64 {
        (s.timestamp_ns.min(i64::MAX as u64) as i64).saturating_add(self.offset_ns)
    }

    fn node(&self, back: usize) -> &Node {
        &self.ring[(self.head + HISTORY - back) % HISTORY]
    }

    /// Integrates one sample; returns `R_0_rig` at its time, or `None` when
    /// it is dropped (not finite, or not after the newest sample).
    pub fn push(&mut self, s: &ImuSample) -> Option<Rotation3<f64>> {
        if !s.is_finite() {
            return None;
        }
        let t_ns = self.camera_time_ns(s);
        let omega = s.gyro_rad_s - self.bias_imu;
        let r = if self.len == 0 {
            Rotation3::identity()
        } else {
            let last = *self.node(0);
            let dt_ns = t_ns - last.t_ns;
            if dt_ns <= 0 {
                return None;
            }
            if dt_ns > MAX_GAP_NS {
                // A gap: the chain restarts (orientations before it are
                // no longer comparable with those after).
                self.len = 0;
                self.epoch += 1;
                Rotation3::identity()
            } else {
                let w = 0.5 * (last.omega + omega);
                last.r * Rotation3::from_scaled_axis(w * (dt_ns as f64 * 1e-9))
            }
        };
        self.head = (self.head + 1) % HISTORY;
        self.ring[self.head] = Node { t_ns, omega, r };
        self.len = (self.len + 1).min(HISTORY);
        self.samples += 1;
        Some(self.to_rig(&r))
    }

    fn to_rig(&self, r_imu: &Rotation3<f64>) -> Rotation3<f64> {
        self.r_rig_imu * r_imu * self.r_rig_imu.inverse()
    }

    /// `R_0_rig` at camera time `t_ns` (module doc): interpolated in the
    /// history, extrapolated a little past the newest sample; `None` before
    /// the history or too far after it.
    pub fn orientation_at(&self, t_ns: i64) -> Option<Rotation3<f64>> {
        if self.len == 0 {
            return None;
        }
        let newest = self.node(0);
        if t_ns >= newest.t_ns {
            let dt = t_ns - newest.t_ns;
            if dt > MAX_EXTRAPOLATION_NS {
                return None;
            }
            let r = newest.r * Rotation3::from_scaled_axis(newest.omega * (dt as f64 * 1e-9));
            return Some(self.to_rig(&r));
        }
        for back in 1..self.len {
            let a = self.node(back);
            if a.t_ns <= t_ns {
                let b = self.node(back - 1);
                let span = (b.t_ns - a.t_ns) as f64;
                let tau = (t_ns - a.t_ns) as f64;
                // Mean rate over [t_a, T] of the linear rate a -> b.
                let w = a.omega + (b.omega - a.omega) * (0.5 * tau / span);
                let r = a.r * Rotation3::from_scaled_axis(w * (tau * 1e-9));
                return Some(self.to_rig(&r));
            }
        }
        None
    }

    /// `R_0_rig` at a frame set's timestamp.
    pub fn orientation_at_frame(&self, timestamp_ns: u64) -> Option<Rotation3<f64>> {
        self.orientation_at(timestamp_ns.min(i64::MAX as u64) as i64)
    }
}

/// Online gyro bias from vision (module doc), rig frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BiasFilter {
    /// Estimate, rig frame, rad/s.
    pub bias_rig: Vector3<f64>,
    /// Per-axis variance, (rad/s)^2.
    pub var: f64,
    random_walk: f64,
    /// Observations fused.
    pub updates: u64,
}

/// Observations whose innovation exceeds this many sigmas are rejected.
const BIAS_GATE_SIGMAS: f64 = 4.0;
/// Shortest interval that observes the bias, seconds.
const MIN_BIAS_INTERVAL_S: f64 = 0.1;

impl BiasFilter {
    pub fn new(noise: &GyroNoise) -> Self {
        Self {
            bias_rig: Vector3::zeros(),
            var: noise.bias_sigma * noise.bias_sigma,
            random_walk: noise.bias_random_walk,
            updates: 0,
        }
    }

    /// The bias' standard deviation, rad/s.
    pub fn sigma(&self) -> f64 {
        self.var.sqrt()
    }

    /// Fuses one interval of `dt_s` seconds: `r_vision` and `r_gyro` are the
    /// same relative rotation (`R_rig(a)_rig(b)`, gyro integrated with the
    /// current estimate) and `vision_var` the per-axis variance of the
    /// vision rotation, rad^2; `gyro_white_var` the gyro's white-noise
    /// angle variance over the interval. Returns whether it was used.
    pub fn update(
        &mut self,
        r_vision: &Rotation3<f64>,
        r_gyro: &Rotation3<f64>,
        dt_s: f64,
        vision_var: f64,
        gyro_white_var: f64,
    ) -> bool {
        if !(dt_s >= MIN_BIAS_INTERVAL_S && dt_s.is_finite()) {
            return false;
        }
        self.var += self.random_walk * self.random_walk * dt_s;
        // The gyro integrated with the current estimate overshoots by the
        // remaining bias: R_gyro ~ R_vision exp(db T).
        let db = (r_vision.inverse() * r_gyro).scaled_axis() / dt_s;
        let obs_var = (vision_var + gyro_white_var) / (dt_s * dt_s);
        if !db.iter().all(|v| v.is_finite()) || !(obs_var > 0.0) {
            return false;
        }
        let s = self.var + obs_var;
        if db.norm_squared() > BIAS_GATE_SIGMAS * BIAS_GATE_SIGMAS * 3.0 * s {
            return false;
        }
        let k = self.var / s;
        self.bias_rig += db * k;
        self.var *= 1.0 - k;
        self.updates += 1;
        true
    }

    /// The estimate in the IMU frame.
    pub fn bias_imu(&self, r_rig_imu: &Rotation3<f64>) -> Vector3<f64> {
        r_rig_imu.inverse() * self.bias_rig
    }
}

/// The gravity direction at the start (module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GravityAlignment {
    /// The world axis that gravity is aligned with (unit, world frame).
    down_world: Unit<Vector3<f64>>,
    /// Camera time of the first frame set (the world's time), ns.
    t0_ns: Option<i64>,
    /// `R_0_rig` at the first frame set.
    r0: Option<Rotation3<f64>>,
    /// Sum of the specific forces rotated into frame `0`, and their count.
    sum_0: Vector3<f64>,
    count: u64,
    frozen: bool,
    /// `R_level_world`, identity until a specific force was seen.
    r_level_world: Rotation3<f64>,
}

impl GravityAlignment {
    /// Aligns gravity with `down_world` (the world frame's down axis).
    pub fn new(down_world: Vector3<f64>) -> Self {
        let down = Unit::try_new(down_world, 1e-9).unwrap_or(Vector3::y_axis());
        Self {
            down_world: down,
            t0_ns: None,
            r0: None,
            sum_0: Vector3::zeros(),
            count: 0,
            frozen: false,
            r_level_world: Rotation3::identity(),
        }
    }

    /// Starts over (a new run).
    pub fn reset(&mut self) {
        *self = Self::new(self.down_world.into_inner());
    }

    /// The world starts at this frame set (its time and gyro orientation).
    pub fn set_origin(&mut self, t_ns: i64, r_0_rig: Option<Rotation3<f64>>) {
        if self.t0_ns.is_none() {
            self.t0_ns = Some(t_ns);
            self.r0 = r_0_rig;
        }
    }

    /// Adds one accelerometer sample `f_rig` (rig frame) taken at `t_ns`
    /// with the gyro orientation `r_0_rig`.
    pub fn add(&mut self, t_ns: i64, r_0_rig: &Rotation3<f64>, f_rig: &Vector3<f64>) {
        if self.frozen || !f_rig.iter().all(|v| v.is_finite()) {
            return;
        }
        if let Some(t0) = self.t0_ns {
            if t_ns > t0 + GRAVITY_WINDOW_NS {
                self.frozen = self.count > 0;
                return;
            }
        }
        self.sum_0 += r_0_rig * f_rig;
        self.count += 1;
        self.update();
    }

    fn update(&mut self) {
        let Some(r0) = self.r0 else {
            return;
        };
        let f_world = r0.inverse() * self.sum_0;
        if let Some(g) = Unit::try_new(-f_world, 1e-6) {
            self.r_level_world =
                Rotation3::rotation_between(&g.into_inner(), &self.down_world.into_inner())
                    .unwrap_or_else(|| {
                        // Opposite axes: half a turn about any perpendicular axis.
                        let perp = g.cross(&Vector3::x());
                        let axis = if perp.norm() > 1e-6 {
                            perp
                        } else {
                            g.cross(&Vector3::z())
                        };
                        Rotation3::from_scaled_axis(axis.normalize() * std::f64::consts::PI)
                    });
        }
    }

    /// The frame set's origin is known and samples were seen.
    pub fn is_known(&self) -> bool {
        self.r0.is_some() && self.count > 0
    }

    /// Averaging ended (the window passed).
    pub fn is_frozen(&self) -> bool {
        self.frozen
    }

    /// `R_level_world`.
    pub fn r_level_world(&self) -> &Rotation3<f64> {
        &self.r_level_world
    }
}

/// The gyro orientation at one frame set: `R_0_rig` of chain `epoch`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GyroStamp {
    pub epoch: u64,
    pub t_ns: i64,
    pub r_0_rig: Rotation3<f64>,
}

/// A rotation prior `R_c_K` from the gyro, isotropic variance `var` rad^2
/// per axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RotationPrior {
    pub r_c_k: Rotation3<f64>,
    pub var: f64,
    /// Interval, seconds.
    pub dt_s: f64,
}

/// Fuses a gyro rotation prior with a vision motion (`R_c_K`, unit `t`)
/// whose information over `(eps, d)` is `information` (`covariance` module
/// doc: left rotation perturbation, tangent translation direction): one
/// Gauss-Newton step of `x^T I x + (eps - delta)^T P (eps - delta)` at the
/// vision optimum, `delta = Log(R_gyro R_vision^T)`, `P = I_3 / var`, with
/// `I` the inverse of the vision covariance plus `rot_floor_var` on the
/// rotation (the fit's own information is over-confident: the odometry's
/// model floor). The direction moves with the rotation through their
/// correlation. Returns the fused motion and `information + P`.
pub fn fuse_rotation_prior(
    vision: &RelPose,
    information: &SMatrix<f64, 5, 5>,
    inliers: usize,
    threshold_rad: f64,
    rot_floor_var: f64,
    prior: &RotationPrior,
) -> Option<(RelPose, SMatrix<f64, 5, 5>)> {
    if !(prior.var > 0.0 && prior.var.is_finite()) {
        return None;
    }
    let mut cov = relative_covariance(information, inliers, threshold_rad);
    for i in 0..3 {
        cov[(i, i)] += rot_floor_var;
    }
    let info_v = cov.try_inverse()?;
    let mut p = SMatrix::<f64, 5, 5>::zeros();
    for i in 0..3 {
        p[(i, i)] = 1.0 / prior.var;
    }
    let delta = (prior.r_c_k * vision.rotation.inverse()).scaled_axis();
    let rhs = p * SMatrix::<f64, 5, 1>::new(delta.x, delta.y, delta.z, 0.0, 0.0);
    let x = (info_v + p).cholesky()?.solve(&rhs);
    if !x.iter().all(|v| v.is_finite()) {
        return None;
    }
    let rotation = Rotation3::from_scaled_axis(Vector3::new(x[0], x[1], x[2])) * vision.rotation;
    let translation = if vision.translation.norm() > 0.5 {
        let b = tangent_basis(&vision.translation);
        (vision.translation + b * nalgebra::Vector2::new(x[3], x[4])).normalize()
    } else {
        vision.translation
    };
    let mut fused = information + p;
    fused = (fused + fused.transpose()) * 0.5;
    Some((
        RelPose {
            rotation,
            translation,
        },
        fused,
    ))
}

/// Everything the estimation stage does with the IMU (module doc): its own
/// bias-corrected integration, the bias filter, the gravity alignment.
#[derive(Debug, Clone)]
pub struct GyroAid {
    pub integ: GyroIntegrator,
    pub noise: GyroNoise,
    pub bias: BiasFilter,
    pub gravity: GravityAlignment,
    /// Samples integrated over the run.
    pub samples: u64,
}

impl GyroAid {
    /// For an IMU mounted as `mount`; gravity is aligned with the rig
    /// axis `down_rig` of the world (the rig at the first frame set).
    pub fn new(mount: &ImuMount, down_rig: Vector3<f64>) -> Self {
        let noise = GyroNoise::default();
        Self {
            integ: GyroIntegrator::new(mount.r_rig_imu(), mount.time_offset_ms),
            noise,
            bias: BiasFilter::new(&noise),
            gravity: GravityAlignment::new(down_rig),
            samples: 0,
        }
    }

    /// A new run: history, bias, gravity forgotten.
    pub fn restart(&mut self) {
        self.integ.reset();
        self.integ.set_bias_imu(Vector3::zeros());
        self.bias = BiasFilter::new(&self.noise);
        self.gravity.reset();
        self.samples = 0;
    }

    /// Integrates a frame set's samples (oldest first) and feeds the
    /// accelerometer to the gravity alignment.
    pub fn push(&mut self, samples: &[ImuSample]) {
        let r_rig_imu = *self.integ.r_rig_imu();
        for s in samples {
            if let Some(r) = self.integ.push(s) {
                self.samples += 1;
                let t = self.integ.camera_time_ns(s);
                self.gravity.add(t, &r, &(r_rig_imu * s.accel_m_s2));
            }
        }
    }

    /// The gyro orientation at a frame set (the first one fixes the world
    /// for the gravity alignment).
    pub fn at_frame(&mut self, timestamp_ns: u64) -> Option<GyroStamp> {
        let t_ns = timestamp_ns.min(i64::MAX as u64) as i64;
        let r = self.integ.orientation_at(t_ns);
        if self.samples > 0 {
            self.gravity.set_origin(t_ns, r);
        }
        r.map(|r_0_rig| GyroStamp {
            epoch: self.integ.epoch(),
            t_ns,
            r_0_rig,
        })
    }

    /// The rotation prior `R_c_K` between two stamps of the same chain.
    pub fn prior(&self, kf: &GyroStamp, now: &GyroStamp) -> Option<RotationPrior> {
        if kf.epoch != now.epoch || now.t_ns < kf.t_ns {
            return None;
        }
        let dt_s = (now.t_ns - kf.t_ns) as f64 * 1e-9;
        Some(RotationPrior {
            r_c_k: now.r_0_rig.inverse() * kf.r_0_rig,
            var: self.noise.angle_var(dt_s, self.bias.sigma()),
            dt_s,
        })
    }

    /// Fuses a vision rotation `R_c_K` (per-axis variance `vision_var`)
    /// over the prior's interval into the bias (module doc).
    pub fn observe_bias(
        &mut self,
        prior: &RotationPrior,
        r_c_k_vision: &Rotation3<f64>,
        vision_var: f64,
    ) {
        let white = self.noise.angle_var(prior.dt_s, 0.0);
        if self.bias.update(
            &r_c_k_vision.inverse(),
            &prior.r_c_k.inverse(),
            prior.dt_s,
            vision_var,
            white,
        ) {
            let b = self.bias.bias_imu(self.integ.r_rig_imu());
            self.integ.set_bias_imu(self.integ.bias_imu() + b);
            // The filter's estimate is now in the integration.
            self.bias.bias_rig = Vector3::zeros();
        }
    }

    /// Rotates a published pose and its covariance into the gravity-level
    /// world (module doc): `T_level_rig = R_level_world T_world_rig`.
    pub fn level(&self, pose: &mut PoseEstimate) {
        if !self.gravity.is_known() {
            return;
        }
        let r = *self.gravity.r_level_world();
        let iso = Isometry3::from_parts(
            nalgebra::Translation3::identity(),
            UnitQuaternion::from_rotation_matrix(&r),
        );
        pose.t_world_rig = iso * pose.t_world_rig;
        let mut j = Matrix6::zeros();
        j.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        j.fixed_view_mut::<3, 3>(3, 3).copy_from(r.matrix());
        let cov = from_upper_triangle(&pose.covariance);
        pose.covariance = upper_triangle(&(j * cov * j.transpose()));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::flight::Flight;
    use crate::sim::imu::{synthesize, ImuNoise, ImuSpec};

    fn spec(noise: ImuNoise, offset_s: f64) -> ImuSpec {
        ImuSpec {
            rate_hz: 200.0,
            r_rig_imu: Rotation3::from_euler_angles(0.1, -0.2, 0.3),
            noise,
            time_offset_s: offset_s,
            seed: 3,
        }
    }

    /// Worst error of `R_rig(a)_rig(b)` against the flight over frame
    /// pairs `a = i / 30 s`, `b = a + step`.
    fn worst_error_rad(s: &ImuSpec, bias: Vector3<f64>, step: f64) -> f64 {
        let flight = Flight::builtin(2);
        let samples = synthesize(&flight, s, 0.0, 4.0);
        let mut g = GyroIntegrator::new(s.r_rig_imu, s.time_offset_s * 1e3);
        g.set_bias_imu(bias);
        for x in &samples {
            g.push(x);
        }
        let mut worst = 0.0f64;
        // Inside the last HISTORY samples (0.64 s at 200 Hz).
        let mut a = 3.4;
        while a + step < 3.98 {
            let b = a + step;
            let ra = g.orientation_at((a * 1e9) as i64).unwrap();
            let rb = g.orientation_at((b * 1e9) as i64).unwrap();
            let est = ra.inverse() * rb;
            let r = |t: f64| flight.pose_at(t).rotation.to_rotation_matrix();
            let truth = r(a).inverse() * r(b);
            worst = worst.max((truth.inverse() * est).angle());
            a += 1.0 / 30.0 + 0.0011;
        }
        worst
    }

    #[test]
    fn ideal_samples_integrate_to_the_flights_rotation() {
        let s = spec(ImuNoise::ideal(), 0.0);
        let e = worst_error_rad(&s, Vector3::zeros(), 1.0 / 30.0);
        assert!(e < 2e-5, "{e} rad");
        let e = worst_error_rad(&s, Vector3::zeros(), 0.5);
        assert!(e < 1e-4, "{e} rad");
    }

    #[test]
    fn the_time_offset_is_undone() {
        // The samples are stamped 5 ms early; the integrator, told so,
        // gives the same rotations; told nothing, it is visibly off.
        let s = spec(ImuNoise::ideal(), 0.005);
        let e = worst_error_rad(&s, Vector3::zeros(), 1.0 / 30.0);
        assert!(e < 2e-5, "{e} rad");
        let flight = Flight::builtin(2);
        let samples = synthesize(&flight, &s, 0.0, 4.0);
        let mut g = GyroIntegrator::new(s.r_rig_imu, 0.0);
        for x in &samples {
            g.push(x);
        }
        let r = |t: f64| flight.pose_at(t).rotation.to_rotation_matrix();
        let (a, b) = (3.5, 3.5 + 1.0 / 30.0);
        let est = g.orientation_at((a * 1e9) as i64).unwrap().inverse()
            * g.orientation_at((b * 1e9) as i64).unwrap();
        let truth = r(a).inverse() * r(b);
        let e_none = (truth.inverse() * est).angle();
        let mut told = GyroIntegrator::new(s.r_rig_imu, 5.0);
        for x in &samples {
            told.push(x);
        }
        let est = told.orientation_at((a * 1e9) as i64).unwrap().inverse()
            * told.orientation_at((b * 1e9) as i64).unwrap();
        let e_told = (truth.inverse() * est).angle();
        assert!(e_none > 5.0 * e_told, "{e_none} vs {e_told}");
    }

    #[test]
    fn noisy_samples_stay_within_their_covariance() {
        let mut noise = ImuNoise::ideal();
        noise.gyro_noise_density = 1.7e-4;
        let s = spec(noise, 0.0);
        let gn = GyroNoise::default();
        let step = 0.5;
        let e = worst_error_rad(&s, Vector3::zeros(), step);
        // Chi with 3 dof: well within 4 sigma per axis.
        let sigma = gn.angle_var(step, 0.0).sqrt();
        assert!(e < 4.0 * 3f64.sqrt() * sigma, "{e} vs sigma {sigma}");
        assert!(e > 1e-6, "the noise shows: {e}");
    }

    #[test]
    fn extrapolation_and_history_limits() {
        let mut g = GyroIntegrator::new(Rotation3::identity(), 0.0);
        assert!(g.orientation_at(0).is_none());
        let w = Vector3::new(0.0, 0.0, 1.0);
        for k in 0..10u64 {
            let s = ImuSample {
                timestamp_ns: k * 5_000_000,
                gyro_rad_s: w,
                accel_m_s2: Vector3::zeros(),
            };
            assert!(g.push(&s).is_some());
        }
        // Repeated or non-finite samples are dropped.
        let mut bad = ImuSample {
            timestamp_ns: 45_000_000,
            gyro_rad_s: w,
            accel_m_s2: Vector3::zeros(),
        };
        assert!(g.push(&bad).is_none());
        bad.timestamp_ns = 50_000_000;
        bad.gyro_rad_s.x = f64::NAN;
        assert!(g.push(&bad).is_none());
        let r = g.orientation_at(60_000_000).unwrap();
        assert!((r.angle() - 0.06).abs() < 1e-12, "{}", r.angle());
        assert!(g
            .orientation_at(45_000_000 + MAX_EXTRAPOLATION_NS + 1)
            .is_none());
        assert!(g.orientation_at(-1).is_none());
        let mid = g.orientation_at(12_500_000).unwrap();
        assert!((mid.angle() - 0.0125).abs() < 1e-12);
    }

    #[test]
    fn the_bias_filter_recovers_a_constant_bias() {
        let mut noise = ImuNoise::ideal();
        noise.gyro_noise_density = 1e-4;
        let s = spec(noise, 0.0);
        let flight = Flight::builtin(4);
        let samples = synthesize(&flight, &s, 0.0, 20.0);
        let true_bias_imu = Vector3::new(0.004, -0.006, 0.003);
        let gn = GyroNoise::default();
        let mut f = BiasFilter::new(&gn);
        let mut g = GyroIntegrator::new(s.r_rig_imu, 0.0);
        let r = |t: f64| flight.pose_at(t).rotation.to_rotation_matrix();
        let mut next_kf = 0.5;
        let mut last_kf: Option<(f64, Rotation3<f64>)> = None;
        for x in &samples {
            let mut biased = *x;
            biased.gyro_rad_s += true_bias_imu;
            g.push(&biased);
            let t = x.timestamp_ns as f64 * 1e-9;
            if t + 1e-9 >= next_kf {
                let rg = g.orientation_at(x.timestamp_ns as i64).unwrap();
                if let Some((ta, ra)) = last_kf {
                    let gyro = ra.inverse() * rg;
                    let vision = r(ta).inverse() * r(t);
                    let dt = t - ta;
                    f.update(&vision, &gyro, dt, 1e-8, gn.angle_var(dt, 0.0));
                    g.set_bias_imu(f.bias_imu(&s.r_rig_imu));
                }
                last_kf = Some((t, g.orientation_at(x.timestamp_ns as i64).unwrap()));
                next_kf += 0.5;
            }
        }
        let err = (g.bias_imu() - true_bias_imu).norm();
        assert!(f.updates > 20, "{}", f.updates);
        assert!(err < 5e-4, "bias error {err} rad/s");
    }

    /// A vision rotation off by 0.3 deg with 0.2 deg of uncertainty, a
    /// gyro prior at the truth with 0.02 deg: the fusion lands near the
    /// gyro; with a vague prior it stays near vision.
    #[test]
    fn the_prior_pulls_the_rotation_by_its_weight() {
        let truth = Rotation3::from_euler_angles(0.02, 0.1, -0.05);
        let off = Rotation3::from_scaled_axis(Vector3::new(0.3f64.to_radians(), 0.0, 0.0));
        let vision = RelPose {
            rotation: off * truth,
            translation: Vector3::new(0.0, 0.0, 1.0),
        };
        let sigma_v = 0.2f64.to_radians();
        let mut info = SMatrix::<f64, 5, 5>::identity() * 1e4;
        for i in 0..3 {
            info[(i, i)] = 1.0 / (sigma_v * sigma_v);
        }
        let fuse = |sigma_g: f64| {
            let prior = RotationPrior {
                r_c_k: truth,
                var: sigma_g * sigma_g,
                dt_s: 0.3,
            };
            let (p, i) = fuse_rotation_prior(&vision, &info, 200, 1e-3, 0.0, &prior).unwrap();
            ((p.rotation * truth.inverse()).angle().to_degrees(), i)
        };
        let (tight, i) = fuse(0.02f64.to_radians());
        assert!(tight < 0.01, "{tight} deg");
        assert!(i[(0, 0)] > info[(0, 0)] * 50.0);
        let (vague, _) = fuse(5f64.to_radians());
        assert!((vague - 0.3).abs() < 0.01, "{vague} deg");
        assert!(fuse_rotation_prior(
            &vision,
            &info,
            200,
            1e-3,
            0.0,
            &RotationPrior {
                r_c_k: truth,
                var: 0.0,
                dt_s: 0.3
            }
        )
        .is_none());
    }

    #[test]
    fn gravity_alignment_levels_a_tilted_start() {
        let tilt = Rotation3::from_euler_angles(10f64.to_radians(), 0.0, 0.0);
        let mut a = GravityAlignment::new(Vector3::y());
        a.set_origin(0, Some(Rotation3::identity()));
        // At rest, tilted: gravity (world y-down) seen in the rig.
        let f_rig = tilt.inverse() * Vector3::new(0.0, -9.81, 0.0);
        for k in 0..10 {
            a.add(k * 5_000_000, &Rotation3::identity(), &f_rig);
        }
        assert!(a.is_known());
        // The leveled world's gravity lies along +y.
        let g_level = a.r_level_world() * (-f_rig.normalize());
        assert!((g_level - Vector3::y()).norm() < 1e-12, "{g_level}");
        // Past the window, nothing changes.
        a.add(2_000_000_000, &Rotation3::identity(), &Vector3::x());
        a.add(2_100_000_000, &Rotation3::identity(), &Vector3::x());
        assert!(a.is_frozen());
        let g_level = a.r_level_world() * (-f_rig.normalize());
        assert!((g_level - Vector3::y()).norm() < 1e-12);
    }
}
