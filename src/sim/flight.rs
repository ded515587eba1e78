//! The built-in flight: a smooth closed loop through the hallway of
//! [`hallway`](super::hallway) (a box 10 m wide in x, 20 m high in y, 20 m
//! deep in z, centred at the origin; y points down, as the camera's), flown
//! at small-UAV speeds, translating and rotating about all axes, repeating
//! every [`Flight::period_s`] seconds. Deterministic per seed.
//!
//! # Path
//! With `theta = 2 pi s` and the loop parameter `s` in `[0, 1)`,
//! ```text
//! x(s) = cx + a cos(theta) + e_x sin(2 theta + phi_x)
//! z(s) = cz + b sin(theta) + e_z sin(3 theta + phi_z)
//! y(s) = cy + h_1 sin(theta + g_1) + h_2 sin(2 theta + g_2)
//! ```
//! an ellipse along the hallway (a ~ 2.3 m across, b ~ 5.5 m along) with
//! seeded wobbles and a vertical undulation of a few metres. Its bounds
//! (|x| <= 3.0, |y| <= 4.3, |z| <= 7.5) keep the rig centre >= 2 m and every
//! camera of a rig smaller than 0.5 m >= 1.5 m from the walls.
//!
//! # Timing
//! The speed along the path is prescribed, `v(s) = v_mean + v_amp
//! cos(2 theta + psi)` in `[0.65, 1.85]` m/s (slowest at the tight ends of
//! the ellipse), so time is `t(s) = int_0^s |c'(s')| / v(s') ds'` and the
//! period is `T = t(1)` (21-24 s; 3000 frames at 30 fps are 4-5 loops).
//! `t(s)` is tabulated at 2048 nodes by
//! Simpson's rule and inverted by cubic Hermite interpolation with the exact
//! slopes `ds/dt = v / |c'|` at the nodes, so `s(t)` is C1 and the speed
//! matches `v(s)` to interpolation accuracy.
//!
//! # Attitude
//! With the time phase `tau = (t mod T) / T`,
//! `R_world_rig = R_y(yaw) R_x(pitch) R_z(roll)` (yaw about the vertical,
//! then pitch about the rig's x axis, roll about its z axis), where
//! `yaw = yaw_0 +- 2 pi tau + sum_k A_k sin(2 pi k tau + phi_k)` (one full
//! turn per loop, so every camera sees every wall) and pitch, roll are sums of
//! two harmonics of 5-10 and 2-4 degrees. The yaw amplitudes are scaled to
//! the period so that `|d yaw / dt| <= (2 pi / T)(1 + sum_k k A_k) <= 30`
//! deg/s.
//!
//! Poses are `T_world_rig` in the box frame; the pipeline re-expresses them
//! relative to the first frame set.

use std::f64::consts::TAU;

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Nodes of the time table per loop.
const NODES: usize = 2048;
/// Bound on the yaw rate, rad/s.
pub const MAX_YAW_RATE_RAD_S: f64 = 30.0 * std::f64::consts::PI / 180.0;

/// `amp sin(2 pi k x + phase)`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Harmonic {
    amp: f64,
    k: f64,
    phase: f64,
}

impl Harmonic {
    fn at(&self, x: f64) -> f64 {
        self.amp * (TAU * self.k * x + self.phase).sin()
    }
    fn draw(rng: &mut ChaCha8Rng, k: f64, amp_lo: f64, amp_hi: f64) -> Self {
        Self {
            amp: rng.gen_range(amp_lo..=amp_hi),
            k,
            phase: rng.gen_range(0.0..TAU),
        }
    }
}

/// A closed-loop flight through the hallway, parametrised by time.
#[derive(Debug, Clone, PartialEq)]
pub struct Flight {
    centre: Vector3<f64>,
    a: f64,
    b: f64,
    ex: f64,
    phx: f64,
    ez: f64,
    phz: f64,
    vertical: [Harmonic; 2],
    v_mean: f64,
    v_amp: f64,
    v_phase: f64,
    yaw0: f64,
    yaw_dir: f64,
    yaw: [Harmonic; 2],
    pitch: [Harmonic; 2],
    roll: [Harmonic; 2],
    /// `t(s_i)` at `s_i = i / NODES`, `i = 0..=NODES`.
    t_nodes: Vec<f64>,
    /// `dt/ds` at the nodes.
    g_nodes: Vec<f64>,
    period_s: f64,
}

impl Flight {
    /// The built-in flight for `seed` (see module doc).
    pub fn builtin(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xf119_4700_0000_0000);
        let centre = Vector3::new(0.0, rng.gen_range(-1.0..=1.0), rng.gen_range(-1.0..=1.0));
        let a = rng.gen_range(2.0..=2.6);
        let b = rng.gen_range(5.0..=6.0) * if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
        let ex = rng.gen_range(0.2..=0.4);
        let phx = rng.gen_range(0.0..TAU);
        let ez = rng.gen_range(0.2..=0.5);
        let phz = rng.gen_range(0.0..TAU);
        let vertical = [
            Harmonic::draw(&mut rng, 1.0, 1.5, 2.5),
            Harmonic::draw(&mut rng, 2.0, 0.3, 0.8),
        ];
        let v_mean = 1.25;
        let v_amp = rng.gen_range(0.45..=0.6);
        let v_phase = rng.gen_range(-0.3..=0.3);
        let yaw0 = rng.gen_range(0.0..TAU);
        let yaw_dir = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
        let deg = std::f64::consts::PI / 180.0;
        let pitch = [
            Harmonic::draw(&mut rng, 2.0, 5.0 * deg, 10.0 * deg),
            Harmonic::draw(&mut rng, 5.0, 2.0 * deg, 4.0 * deg),
        ];
        let roll = [
            Harmonic::draw(&mut rng, 3.0, 5.0 * deg, 10.0 * deg),
            Harmonic::draw(&mut rng, 4.0, 2.0 * deg, 4.0 * deg),
        ];
        let yaw_fracs = [rng.gen_range(0.5..=1.0), rng.gen_range(0.5..=1.0)];
        let yaw_phases = [rng.gen_range(0.0..TAU), rng.gen_range(0.0..TAU)];
        let mut f = Self {
            centre,
            a,
            b,
            ex,
            phx,
            ez,
            phz,
            vertical,
            v_mean,
            v_amp,
            v_phase,
            yaw0,
            yaw_dir,
            yaw: [Harmonic {
                amp: 0.0,
                k: 2.0,
                phase: 0.0,
            }; 2],
            pitch,
            roll,
            t_nodes: Vec::new(),
            g_nodes: Vec::new(),
            period_s: 0.0,
        };
        f.tabulate_time();
        // Yaw budget: (2 pi / T)(1 + 2 A_2 + 3 A_3) <= MAX_YAW_RATE.
        let budget = (MAX_YAW_RATE_RAD_S * f.period_s / TAU - 1.0).max(0.0);
        for (j, k) in [2.0, 3.0].into_iter().enumerate() {
            f.yaw[j] = Harmonic {
                amp: yaw_fracs[j] * 0.5 * budget / k,
                k,
                phase: yaw_phases[j],
            };
        }
        f
    }

    /// Duration of one loop, seconds.
    pub fn period_s(&self) -> f64 {
        self.period_s
    }

    /// `T_world_rig` at time `t_s` (any real; the loop repeats; a
    /// non-finite time is taken as 0).
    pub fn pose_at(&self, t_s: f64) -> Isometry3<f64> {
        let (tt, s, _) = self.phase(t_s);
        let p = self.path(s);
        let tau = tt / self.period_s;
        Isometry3::from_parts(Translation3::from(p), self.attitude(tau))
    }

    /// Velocity of the rig centre in the world frame, m/s.
    pub fn velocity_world_at(&self, t_s: f64) -> Vector3<f64> {
        let (_, s, ds_dt) = self.phase(t_s);
        self.path_derivative(s) * ds_dt
    }

    /// Angular velocity in the rig frame (`R_world_rig^T dR/dt` as a
    /// vector), rad/s, by a central difference over 1 ms.
    pub fn angular_velocity_rig_at(&self, t_s: f64) -> Vector3<f64> {
        let t = if t_s.is_finite() { t_s } else { 0.0 };
        let h = 5e-4;
        let r0 = self.pose_at(t - h).rotation;
        let r1 = self.pose_at(t + h).rotation;
        (r0.inverse() * r1).scaled_axis() / (2.0 * h)
    }

    /// Poses of `frames` frame sets at `fps` (frame `n` at `n / fps` s).
    pub fn poses(&self, frames: usize, fps: f64) -> Vec<Isometry3<f64>> {
        let dt = if fps.is_finite() && fps > 0.0 {
            1.0 / fps
        } else {
            0.0
        };
        (0..frames).map(|n| self.pose_at(n as f64 * dt)).collect()
    }

    /// `(t mod T, s(t), ds/dt)`.
    fn phase(&self, t_s: f64) -> (f64, f64, f64) {
        let t = if t_s.is_finite() { t_s } else { 0.0 };
        let tt = t.rem_euclid(self.period_s);
        let i = self
            .t_nodes
            .partition_point(|&x| x <= tt)
            .saturating_sub(1)
            .min(NODES - 1);
        let (t0, t1) = (self.t_nodes[i], self.t_nodes[i + 1]);
        let h = t1 - t0;
        let x = ((tt - t0) / h).clamp(0.0, 1.0);
        let ds = 1.0 / NODES as f64;
        let s0 = i as f64 * ds;
        let (m0, m1) = (1.0 / self.g_nodes[i], 1.0 / self.g_nodes[i + 1]);
        let (x2, x3) = (x * x, x * x * x);
        let s = (2.0 * x3 - 3.0 * x2 + 1.0) * s0
            + (x3 - 2.0 * x2 + x) * h * m0
            + (-2.0 * x3 + 3.0 * x2) * (s0 + ds)
            + (x3 - x2) * h * m1;
        let ds_dt = ((6.0 * x2 - 6.0 * x) * s0
            + (3.0 * x2 - 4.0 * x + 1.0) * h * m0
            + (-6.0 * x2 + 6.0 * x) * (s0 + ds)
            + (3.0 * x2 - 2.0 * x) * h * m1)
            / h;
        (tt, s, ds_dt)
    }

    fn path(&self, s: f64) -> Vector3<f64> {
        let th = TAU * s;
        self.centre
            + Vector3::new(
                self.a * th.cos() + self.ex * (2.0 * th + self.phx).sin(),
                self.vertical[0].at(s) + self.vertical[1].at(s),
                self.b * th.sin() + self.ez * (3.0 * th + self.phz).sin(),
            )
    }

    /// `dc/ds`.
    fn path_derivative(&self, s: f64) -> Vector3<f64> {
        let th = TAU * s;
        let dv = |h: &Harmonic| h.amp * TAU * h.k * (TAU * h.k * s + h.phase).cos();
        Vector3::new(
            TAU * (-self.a * th.sin() + 2.0 * self.ex * (2.0 * th + self.phx).cos()),
            dv(&self.vertical[0]) + dv(&self.vertical[1]),
            TAU * (self.b * th.cos() + 3.0 * self.ez * (3.0 * th + self.phz).cos()),
        )
    }

    fn speed(&self, s: f64) -> f64 {
        self.v_mean + self.v_amp * (2.0 * TAU * s + self.v_phase).cos()
    }

    /// `dt/ds = |c'(s)| / v(s)`.
    fn dt_ds(&self, s: f64) -> f64 {
        self.path_derivative(s).norm() / self.speed(s)
    }

    fn tabulate_time(&mut self) {
        let ds = 1.0 / NODES as f64;
        let mut t = Vec::with_capacity(NODES + 1);
        let mut g = Vec::with_capacity(NODES + 1);
        let mut acc = 0.0;
        let mut g0 = self.dt_ds(0.0);
        t.push(0.0);
        g.push(g0);
        for i in 0..NODES {
            let s0 = i as f64 * ds;
            let gm = self.dt_ds(s0 + 0.5 * ds);
            let g1 = self.dt_ds(s0 + ds);
            acc += ds / 6.0 * (g0 + 4.0 * gm + g1);
            t.push(acc);
            g.push(g1);
            g0 = g1;
        }
        self.period_s = acc;
        self.t_nodes = t;
        self.g_nodes = g;
    }

    fn attitude(&self, tau: f64) -> UnitQuaternion<f64> {
        let yaw =
            self.yaw0 + self.yaw_dir * TAU * tau + self.yaw.iter().map(|h| h.at(tau)).sum::<f64>();
        let pitch: f64 = self.pitch.iter().map(|h| h.at(tau)).sum();
        let roll: f64 = self.roll.iter().map(|h| h.at(tau)).sum();
        let r = Rotation3::from_axis_angle(&Vector3::y_axis(), yaw)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), pitch)
            * Rotation3::from_axis_angle(&Vector3::z_axis(), roll);
        UnitQuaternion::from_rotation_matrix(&r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Rig;
    use crate::sim::hallway::Hallway;

    fn samples(f: &Flight, n: usize) -> impl Iterator<Item = f64> + '_ {
        let t = f.period_s();
        (0..n).map(move |i| i as f64 * t / n as f64)
    }

    #[test]
    fn deterministic_per_seed_and_seeds_differ() {
        let a = Flight::builtin(5);
        let b = Flight::builtin(5);
        let c = Flight::builtin(6);
        assert_eq!(a, b);
        assert_eq!(a.pose_at(3.3), b.pose_at(3.3));
        let d = (a.pose_at(3.3).translation.vector - c.pose_at(3.3).translation.vector).norm();
        assert!(d > 0.1, "{d}");
    }

    #[test]
    fn closed_loop_repeats() {
        let f = Flight::builtin(1);
        let t = f.period_s();
        assert!((15.0..30.0).contains(&t), "period {t}");
        for t0 in [0.0, 1.7, 9.2] {
            let p0 = f.pose_at(t0);
            for n in [1.0, 3.0, -2.0] {
                let p1 = f.pose_at(t0 + n * t);
                assert!((p0.translation.vector - p1.translation.vector).norm() < 1e-9);
                assert!(p0.rotation.angle_to(&p1.rotation) < 1e-7);
            }
        }
        // Continuous across the wrap.
        let before = f.pose_at(t - 1e-4);
        let after = f.pose_at(t + 1e-4);
        assert!((before.translation.vector - after.translation.vector).norm() < 1e-3);
        assert!(before.rotation.angle_to(&after.rotation) < 1e-3);
        // 3000 frames at 30 fps are several loops.
        assert!(100.0 / t > 3.0);
        assert_eq!(f.pose_at(f64::NAN), f.pose_at(0.0));
    }

    #[test]
    fn speeds_rates_and_accelerations_are_a_small_uavs() {
        for seed in 0..8 {
            let f = Flight::builtin(seed);
            let (mut vmin, mut vmax, mut yaw_max, mut w_max, mut acc_max) =
                (f64::MAX, 0.0f64, 0.0f64, 0.0f64, 0.0f64);
            let h = 0.01;
            for t in samples(&f, 2000) {
                let v = f.velocity_world_at(t);
                vmin = vmin.min(v.norm());
                vmax = vmax.max(v.norm());
                // Velocity agrees with the positions.
                let fd = (f.pose_at(t + h).translation.vector
                    - f.pose_at(t - h).translation.vector)
                    / (2.0 * h);
                assert!((fd - v).norm() < 1e-3, "seed {seed} t {t}: {fd} vs {v}");
                let acc = (f.velocity_world_at(t + h) - f.velocity_world_at(t - h)) / (2.0 * h);
                acc_max = acc_max.max(acc.norm());
                let w_rig = f.angular_velocity_rig_at(t);
                let w_world = f.pose_at(t).rotation * w_rig;
                yaw_max = yaw_max.max(w_world.y.abs());
                w_max = w_max.max(w_rig.norm());
            }
            assert!(
                vmin >= 0.6 && vmax <= 1.9,
                "seed {seed}: speed {vmin}..{vmax}"
            );
            let (yaw_deg, w_deg) = (yaw_max.to_degrees(), w_max.to_degrees());
            assert!(
                (15.0..=30.5).contains(&yaw_deg),
                "seed {seed}: yaw rate {yaw_deg}"
            );
            assert!(w_deg < 40.0, "seed {seed}: angular rate {w_deg}");
            assert!(acc_max < 2.5, "seed {seed}: acceleration {acc_max}");
        }
    }

    #[test]
    fn moves_and_turns_about_every_axis() {
        let f = Flight::builtin(2);
        let mut lo = Vector3::repeat(f64::MAX);
        let mut hi = Vector3::repeat(f64::MIN);
        let (mut pitch, mut roll) = (0.0f64, 0.0f64);
        for t in samples(&f, 1000) {
            let p = f.pose_at(t);
            lo = lo.inf(&p.translation.vector);
            hi = hi.sup(&p.translation.vector);
            // Elevation of the rig's forward (z) and right (x) axes.
            let xr = p.rotation * Vector3::x();
            let zr = p.rotation * Vector3::z();
            roll = roll.max(xr.y.abs().asin().to_degrees());
            pitch = pitch.max(zr.y.abs().asin().to_degrees());
        }
        let range = hi - lo;
        assert!(range.x > 3.0 && range.y > 2.0 && range.z > 8.0, "{range}");
        assert!(pitch > 4.0 && roll > 4.0, "pitch {pitch} roll {roll}");
        // Full yaw turn per loop: the forward axis points every way.
        let mut seen = [false; 4];
        for t in samples(&f, 400) {
            let z = f.pose_at(t).rotation * Vector3::z();
            let quadrant = ((z.z.atan2(z.x) + std::f64::consts::PI) / TAU * 4.0) as usize;
            seen[quadrant.min(3)] = true;
        }
        assert!(seen.iter().all(|&s| s), "{seen:?}");
    }

    #[test]
    fn stays_clear_of_the_walls() {
        let half = Hallway::default().half_extents();
        let rig = Rig::builtin_uav();
        for seed in 0..20 {
            let f = Flight::builtin(seed);
            let mut clearance = f64::MAX;
            for t in samples(&f, 1000) {
                let pose = f.pose_at(t);
                for c in rig
                    .cameras
                    .iter()
                    .map(|c| c.t_rig_cam)
                    .chain([Vector3::zeros()])
                {
                    let p = pose * nalgebra::Point3::from(c);
                    for k in 0..3 {
                        clearance = clearance.min(half[k] - p[k].abs());
                    }
                }
            }
            assert!(clearance >= 1.5, "seed {seed}: clearance {clearance}");
        }
    }

    #[test]
    fn poses_of_frames() {
        let f = Flight::builtin(0);
        let p = f.poses(4, 30.0);
        assert_eq!(p.len(), 4);
        assert_eq!(p[3], f.pose_at(0.1));
        assert!(f.poses(2, 0.0).iter().all(|q| *q == f.pose_at(0.0)));
    }
}
