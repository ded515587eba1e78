//! A simulated IMU on any flight ([`Trajectory`]): gyroscope and
//! accelerometer samples at a fixed rate, with white noise and a bias
//! random walk ([`ImuNoise`]), for the gyro-aided pipeline and its tests.
//!
//! # Model
//! The IMU is rigidly mounted: `R_world_imu(t) = R_world_rig(t) R_rig_imu`,
//! at the rig's centre (no lever arm; the gyro does not see one, and the
//! accelerometer's would be under 1 % of the flights' accelerations). With
//! the sample period `dt` and `k`-th sample time `t_k`:
//! ```text
//! omega_imu(t_k) = Log(R_world_imu(t_k - h)^T R_world_imu(t_k + h)) / (2h)   h = 1e-4 s
//! a_world(t_k)   = (v(t_k + dt/2) - v(t_k - dt/2)) / dt,   v(t) = (p(t + dt/2) - p(t - dt/2)) / dt
//! f_imu(t_k)     = R_world_imu(t_k)^T (a_world(t_k) - g_world)
//! gyro_k  = omega_imu(t_k) + b_g,k + n_g,   n_g ~ N(0, sigma_g^2 / dt)
//! accel_k = f_imu(t_k)     + b_a,k + n_a,   n_a ~ N(0, sigma_a^2 / dt)
//! b_k+1   = b_k + N(0, sigma_b^2 dt)          (for each of b_g, b_a)
//! ```
//! The acceleration is the mean over one sample period (a second difference
//! at the period's scale), so a recorded flight whose positions are
//! interpolated linearly between its samples yields finite, integrable
//! readings rather than impulses. `g_world` is gravity in the hallway frame
//! (y down): `(0, +9.80665, 0)` m/s^2.
//!
//! A camera-IMU time offset `d` (rig file `[imu] time_offset_ms`, `sim
//! --imu-offset-ms`) is simulated by stamping the sample taken at true time
//! `t` with `t - d`, so that "a sample stamped `t` was taken at `t + d`"
//! (`crate::stream::imu`).

use nalgebra::{Rotation3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::sim::trajectory::Trajectory;
use crate::stream::ImuSample;

/// Standard gravity, m/s^2.
pub const GRAVITY_M_S2: f64 = 9.80665;

/// Gravity in the hallway frame (y down), m/s^2.
pub fn gravity_world() -> Vector3<f64> {
    Vector3::new(0.0, GRAVITY_M_S2, 0.0)
}

/// Noise densities of an IMU (continuous-time, per axis).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuNoise {
    /// Gyro white noise density, rad/s/sqrt(Hz).
    pub gyro_noise_density: f64,
    /// Gyro bias random walk, rad/s^2/sqrt(Hz).
    pub gyro_bias_random_walk: f64,
    /// Accelerometer white noise density, m/s^2/sqrt(Hz).
    pub accel_noise_density: f64,
    /// Accelerometer bias random walk, m/s^3/sqrt(Hz).
    pub accel_bias_random_walk: f64,
    /// Standard deviation of each axis' initial gyro bias, rad/s.
    pub gyro_initial_bias: f64,
    /// Standard deviation of each axis' initial accelerometer bias, m/s^2.
    pub accel_initial_bias: f64,
}

impl ImuNoise {
    /// A perfect IMU: the readings are the true motion.
    pub fn ideal() -> Self {
        Self {
            gyro_noise_density: 0.0,
            gyro_bias_random_walk: 0.0,
            accel_noise_density: 0.0,
            accel_bias_random_walk: 0.0,
            gyro_initial_bias: 0.0,
            accel_initial_bias: 0.0,
        }
    }

    /// A Pixhawk-class IMU: the TDK InvenSense ICM-20689 of the Pixhawk 4 /
    /// Cube-class autopilots, with the typical figures of its datasheet
    /// (DS-000143, Tables 1 and 2, at 25 degC):
    /// - gyro rate noise spectral density 0.008 deg/s/sqrt(Hz)
    ///   = 0.008 * pi / 180 = 1.396e-4 rad/s/sqrt(Hz);
    /// - accelerometer noise spectral density 100 ug/sqrt(Hz)
    ///   = 100e-6 * 9.80665 = 9.807e-4 m/s^2/sqrt(Hz).
    ///
    /// The datasheet gives no bias instability or random walk (only the
    /// initial zero-rate offset of +-5 deg/s, which an autopilot removes
    /// with its gyro calibration at boot). The random walks are those
    /// commonly identified by Allan variance for MEMS IMUs of this class
    /// (as in Kalibr's IMU noise model for consumer MEMS parts): 2e-5
    /// rad/s^2/sqrt(Hz) and 3e-4 m/s^3/sqrt(Hz). The initial biases are
    /// what is left after the autopilot's calibration: 0.1 deg/s
    /// (1.745e-3 rad/s) per gyro axis and 0.05 m/s^2 per accelerometer
    /// axis.
    pub fn pixhawk_class() -> Self {
        Self {
            gyro_noise_density: 0.008_f64.to_radians(),
            gyro_bias_random_walk: 2e-5,
            accel_noise_density: 100e-6 * GRAVITY_M_S2,
            accel_bias_random_walk: 3e-4,
            gyro_initial_bias: 0.1_f64.to_radians(),
            accel_initial_bias: 0.05,
        }
    }

    /// Variance per axis of one sample's white noise at `rate_hz`:
    /// `(sigma_g^2 rate, sigma_a^2 rate)` (the discrete-time noise of the
    /// module doc), for the covariances a bag's IMU messages carry.
    pub fn sample_variances(&self, rate_hz: f64) -> (f64, f64) {
        (
            self.gyro_noise_density.powi(2) * rate_hz,
            self.accel_noise_density.powi(2) * rate_hz,
        )
    }
}

/// What to simulate: rate, mount, noise, offset, seed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuSpec {
    pub rate_hz: f64,
    /// `R_rig_imu`.
    pub r_rig_imu: Rotation3<f64>,
    pub noise: ImuNoise,
    /// Camera-IMU time offset `d`, seconds (module doc).
    pub time_offset_s: f64,
    pub seed: u64,
}

/// The samples of an IMU flown along `trajectory` whose true times lie in
/// `[t_start_s, t_end_s]`, oldest first, stamped as the module doc says
/// (time 0 of the trajectory is timestamp 0; samples that would be stamped
/// before 0 are left out).
pub fn synthesize(
    trajectory: &dyn Trajectory,
    spec: &ImuSpec,
    t_start_s: f64,
    t_end_s: f64,
) -> Vec<ImuSample> {
    let dt = 1.0 / spec.rate_hz;
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let mut gauss = || -> Vector3<f64> {
        Vector3::new(
            StandardNormal.sample(&mut rng),
            StandardNormal.sample(&mut rng),
            StandardNormal.sample(&mut rng),
        )
    };
    let n = &spec.noise;
    let mut b_g = gauss() * n.gyro_initial_bias;
    let mut b_a = gauss() * n.accel_initial_bias;
    let r_world_imu = |t: f64| trajectory.pose_at(t).rotation.to_rotation_matrix() * spec.r_rig_imu;
    let position = |t: f64| trajectory.pose_at(t).translation.vector;
    let h = 1e-4;
    let first = (t_start_s / dt).ceil() as i64;
    let last = (t_end_s / dt).floor() as i64;
    let mut out = Vec::with_capacity((last - first + 1).max(0) as usize);
    for k in first..=last {
        let t = k as f64 * dt;
        let omega = (r_world_imu(t - h).transpose() * r_world_imu(t + h)).scaled_axis() / (2.0 * h);
        let v_after = (position(t + dt) - position(t)) / dt;
        let v_before = (position(t) - position(t - dt)) / dt;
        let a_world = (v_after - v_before) / dt;
        let f_imu = r_world_imu(t).transpose() * (a_world - gravity_world());
        let gyro = omega + b_g + gauss() * (n.gyro_noise_density / dt.sqrt());
        let accel = f_imu + b_a + gauss() * (n.accel_noise_density / dt.sqrt());
        b_g += gauss() * (n.gyro_bias_random_walk * dt.sqrt());
        b_a += gauss() * (n.accel_bias_random_walk * dt.sqrt());
        let stamp_s = t - spec.time_offset_s;
        if stamp_s < 0.0 {
            continue;
        }
        out.push(ImuSample {
            timestamp_ns: (stamp_s * 1e9).round() as u64,
            gyro_rad_s: gyro,
            accel_m_s2: accel,
        });
    }
    out
}

/// Splits `samples` (oldest first) over frame sets at `frame_times_ns`
/// (increasing): set `i` gets the samples stamped in
/// `(frame_times_ns[i - 1], frame_times_ns[i]]` (everything up to the first
/// for set 0), as `FrameSet::imu` holds them.
pub fn split_by_frames(samples: &[ImuSample], frame_times_ns: &[u64]) -> Vec<Vec<ImuSample>> {
    let mut out = Vec::with_capacity(frame_times_ns.len());
    let mut at = 0;
    for &t in frame_times_ns {
        let start = at;
        while at < samples.len() && samples[at].timestamp_ns <= t {
            at += 1;
        }
        out.push(samples[start..at].to_vec());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::flight::Flight;
    use nalgebra::UnitQuaternion;

    fn spec(noise: ImuNoise) -> ImuSpec {
        ImuSpec {
            rate_hz: 200.0,
            r_rig_imu: Rotation3::from_euler_angles(0.1, -0.2, 0.3),
            noise,
            time_offset_s: 0.0,
            seed: 1,
        }
    }

    /// Integrating the ideal gyro between two frame times gives the
    /// trajectory's relative rotation (to the integration's error).
    #[test]
    fn the_ideal_gyro_integrates_to_the_true_rotation() {
        let flight = Flight::builtin(1);
        let s = spec(ImuNoise::ideal());
        let samples = synthesize(&flight, &s, 0.0, 2.0);
        assert_eq!(samples.len(), 401);
        let (t0, t1) = (0.5, 1.5);
        let mut r = Rotation3::identity();
        for w in samples.windows(2) {
            let ta = w[0].timestamp_ns as f64 * 1e-9;
            if ta < t0 - 1e-9 || ta >= t1 - 1e-9 {
                continue;
            }
            let dt = (w[1].timestamp_ns - w[0].timestamp_ns) as f64 * 1e-9;
            let omega = 0.5 * (w[0].gyro_rad_s + w[1].gyro_rad_s);
            r *= Rotation3::from_scaled_axis(omega * dt);
        }
        let r_imu = |t: f64| flight.pose_at(t).rotation.to_rotation_matrix() * s.r_rig_imu;
        let truth = r_imu(t0).transpose() * r_imu(t1);
        let err = (truth.transpose() * r).angle();
        assert!(err < 1e-4, "integration error {err} rad");
    }

    /// At rest the accelerometer reads gravity, pointing up, in the IMU frame.
    #[test]
    fn at_rest_the_accelerometer_reads_gravity_up() {
        struct Still(UnitQuaternion<f64>);
        impl Trajectory for Still {
            fn pose_at(&self, _t: f64) -> nalgebra::Isometry3<f64> {
                nalgebra::Isometry3::from_parts(nalgebra::Translation3::new(1.0, 2.0, 3.0), self.0)
            }
            fn duration_s(&self) -> Option<f64> {
                Some(1.0)
            }
        }
        let still = Still(UnitQuaternion::from_euler_angles(0.2, 0.0, 0.0));
        let s = spec(ImuNoise::ideal());
        for x in synthesize(&still, &s, 0.0, 0.1) {
            let up_world = -gravity_world();
            let f_world = (still.0.to_rotation_matrix() * s.r_rig_imu) * x.accel_m_s2;
            assert!((f_world - up_world).norm() < 1e-9, "{f_world:?}");
            assert!(x.gyro_rad_s.norm() < 1e-9);
        }
    }

    /// The offset shifts the stamps back by `d`; noise has the asked spread.
    #[test]
    fn offset_and_noise_are_as_specified() {
        let flight = Flight::builtin(1);
        let mut s = spec(ImuNoise::ideal());
        let clean = synthesize(&flight, &s, 1.0, 3.0);
        s.time_offset_s = 0.005;
        let shifted = synthesize(&flight, &s, 1.0, 3.0);
        assert_eq!(clean[0].timestamp_ns - shifted[0].timestamp_ns, 5_000_000);
        s.time_offset_s = 0.0;
        s.noise.gyro_noise_density = 1e-3;
        let noisy = synthesize(&flight, &s, 1.0, 3.0);
        let var: f64 = noisy
            .iter()
            .zip(&clean)
            .map(|(a, b)| (a.gyro_rad_s - b.gyro_rad_s).norm_squared() / 3.0)
            .sum::<f64>()
            / clean.len() as f64;
        let expected = 1e-6 * 200.0;
        assert!(
            (var / expected - 1.0).abs() < 0.15,
            "variance {var} vs {expected}"
        );
    }

    /// The Pixhawk-class figures are the datasheet's, converted to SI.
    #[test]
    fn pixhawk_class_figures_are_the_datasheets() {
        let n = ImuNoise::pixhawk_class();
        assert!((n.gyro_noise_density - 1.3963e-4).abs() < 1e-8);
        assert!((n.accel_noise_density - 9.8067e-4).abs() < 1e-8);
        let (g, a) = n.sample_variances(200.0);
        assert!((g.sqrt() - 1.3963e-4 * 200f64.sqrt()).abs() < 1e-7);
        assert!((a / (200.0 * 9.80665e-4f64.powi(2)) - 1.0).abs() < 1e-9);
    }

    #[test]
    fn samples_are_split_between_frame_times() {
        let flight = Flight::builtin(1);
        let samples = synthesize(&flight, &spec(ImuNoise::ideal()), 0.0, 0.1);
        let frames = [0, 33_333_333, 66_666_667, 100_000_000];
        let split = split_by_frames(&samples, &frames);
        assert_eq!(
            split.iter().map(Vec::len).collect::<Vec<_>>(),
            vec![1, 6, 7, 7]
        );
        assert!(split[1]
            .iter()
            .all(|s| s.timestamp_ns > 0 && s.timestamp_ns <= 33_333_333));
    }
}
