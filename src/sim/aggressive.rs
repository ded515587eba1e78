//! The built-in aggressive flight (`sim --trajectory aggressive`): what a
//! racing or inspection multirotor does and the smooth built-in loop does
//! not: a take-off hover, dashes between waypoints with stops and
//! accelerations of about 1 g, the tilt those accelerations need, yaw
//! bursts of 200-300 deg/s, and frame vibration. Seeded, deterministic, no
//! outside data; lasts [`AGGRESSIVE_DURATION_S`] and then hovers.
//!
//! # Smooth part
//! Every manoeuvre is a rest-to-rest move with the 9th-order smoothstep
//! `s(x) = x^5 (126 - 420 x + 540 x^2 - 315 x^3 + 70 x^4)` on `x in [0, 1]`,
//! whose first four derivatives vanish at both ends, so positions and yaw
//! are C4 across manoeuvres and holds. `max s' = 630 / 256` (at `x = 1/2`)
//! and `max |s''| = 2520 u^3 |1 - 2x|` at `x = 1/2 - 1/sqrt(28)`,
//! `u = x (1 - x) = 3/14`, which is about 9.372.
//! - **Hover**: the rig holds its start position and yaw for 2-2.5 s.
//! - **Dashes**: straight moves of 2-6 m (vertical part at most a quarter)
//!   to a waypoint in the box `|x| <= 2.5, |y| <= 3, |z| <= 7` m (the
//!   hallway's centre region: the rig centre keeps 2.5 m from the walls,
//!   every camera of a rig smaller than 0.5 m keeps 2 m), each lasting
//!   `T = sqrt(max|s''| D / a_peak)` so its peak acceleration is
//!   `a_peak = 0.9..1.05 g`, then a stop of 0.3-1.2 s.
//! - **Yaw bursts**: independent of the dashes, turns of 90-180 deg (either
//!   way) lasting `T = max s' dyaw / w_peak`, `w_peak = 220..300` deg/s,
//!   1-3 s apart.
//! - **Tilt**: like a multirotor, the rig's up axis (`-y`, the hallway's y
//!   points down) follows the specific force `a - g`, so a 1 g dash tilts it
//!   by about 45 degrees; with C4 positions the tilt is C2.
//!
//! `R_world_rig = R_tilt R_y(yaw) R_vib`, `p = p_smooth + R_smooth v_rig`.
//!
//! # Vibration
//! Three sinusoids per axis of 5-30 Hz, in the rig frame: rotations of
//! 0.1-0.2 deg each (about 0.5 deg together) and translations of 0.5-1 mm
//! each (a few mm together), on from the first instant (the motors run
//! during the hover). [`Aggressive::smooth_pose_at`] is the flight without
//! them.

use std::f64::consts::TAU;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::trajectory::Trajectory;

/// Length of the aggressive flight (it hovers after), seconds.
pub const AGGRESSIVE_DURATION_S: f64 = 60.0;
/// Standard gravity, m/s^2.
pub const G: f64 = 9.80665;
/// Half extents of the box the rig centre's waypoints lie in, metres.
pub const WAYPOINT_BOX_M: [f64; 3] = [2.5, 3.0, 7.0];

/// The smoothstep of the module doc and its first two derivatives.
fn smoothstep(x: f64) -> (f64, f64, f64) {
    let x = x.clamp(0.0, 1.0);
    let u = x * (1.0 - x);
    let s = x.powi(5) * (126.0 + x * (-420.0 + x * (540.0 + x * (-315.0 + 70.0 * x))));
    let ds = 630.0 * u.powi(4);
    let dds = 2520.0 * u.powi(3) * (1.0 - 2.0 * x);
    (s, ds, dds)
}

/// `max s'`.
fn max_ds() -> f64 {
    630.0 / 256.0
}

/// `max |s''|`.
fn max_dds() -> f64 {
    let x = 0.5 - 1.0 / 28f64.sqrt();
    let u = x * (1.0 - x);
    2520.0 * u.powi(3) * (1.0 - 2.0 * x)
}

/// A rest-to-rest manoeuvre of a value from `from` to `to`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Manoeuvre<T> {
    t0: f64,
    duration: f64,
    from: T,
    to: T,
}

/// Value, rate and second derivative of a piecewise manoeuvre timeline at
/// `t` (held before the first and between and after manoeuvres).
fn timeline<T>(moves: &[Manoeuvre<T>], start: T, t: f64) -> (T, T, T)
where
    T: Copy
        + std::ops::Sub<Output = T>
        + std::ops::Add<Output = T>
        + std::ops::Mul<f64, Output = T>,
{
    let zero = start * 0.0;
    let i = moves.partition_point(|m| m.t0 <= t);
    if i == 0 {
        return (start, zero, zero);
    }
    let m = &moves[i - 1];
    let x = (t - m.t0) / m.duration;
    if x >= 1.0 {
        return (m.to, zero, zero);
    }
    let (s, ds, dds) = smoothstep(x);
    let d = m.to - m.from;
    (
        m.from + d * s,
        d * (ds / m.duration),
        d * (dds / (m.duration * m.duration)),
    )
}

/// `amp sin(2 pi f t + phase)`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Sine {
    amp: f64,
    hz: f64,
    phase: f64,
}

impl Sine {
    fn draw(rng: &mut ChaCha8Rng, amp_lo: f64, amp_hi: f64) -> Self {
        Self {
            amp: rng.gen_range(amp_lo..=amp_hi),
            hz: rng.gen_range(5.0..=30.0),
            phase: rng.gen_range(0.0..TAU),
        }
    }
}

fn vib(s: &[[Sine; 3]; 3], t: f64) -> Vector3<f64> {
    Vector3::from_fn(|k, _| {
        s[k].iter()
            .map(|w| w.amp * (TAU * w.hz * t + w.phase).sin())
            .sum()
    })
}

/// The aggressive flight of one seed (module doc).
#[derive(Debug, Clone, PartialEq)]
pub struct Aggressive {
    hover_s: f64,
    start: Vector3<f64>,
    dashes: Vec<Manoeuvre<Vector3<f64>>>,
    yaw0: f64,
    turns: Vec<Manoeuvre<f64>>,
    vib_rot: [[Sine; 3]; 3],
    vib_pos: [[Sine; 3]; 3],
}

impl Aggressive {
    /// The aggressive flight of `seed`.
    pub fn new(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xa66e_5517_0000_0000);
        let bx = Vector3::from(WAYPOINT_BOX_M);
        let inside = |p: &Vector3<f64>| (0..3).all(|k| p[k].abs() <= bx[k]);
        let hover_s = rng.gen_range(2.0..=2.5);
        let start = Vector3::new(
            rng.gen_range(-1.0..=1.0),
            rng.gen_range(-1.0..=1.0),
            rng.gen_range(-3.0..=3.0),
        );
        let end = AGGRESSIVE_DURATION_S - 0.5;
        let mut dashes = Vec::new();
        let (mut t, mut at) = (hover_s, start);
        loop {
            let mut to = None;
            for _ in 0..64 {
                let d: f64 = rng.gen_range(2.0..=6.0);
                let heading = rng.gen_range(0.0..TAU);
                let dy = rng.gen_range(-0.25..=0.25) * d;
                let h = (d * d - dy * dy).sqrt();
                let c = at + Vector3::new(h * heading.cos(), dy, h * heading.sin());
                if inside(&c) {
                    to = Some(c);
                    break;
                }
            }
            // Through the centre: always inside (the box is symmetric), and
            // a long move since a failed draw means `at` is near a corner.
            let to = to.unwrap_or(-0.6 * at);
            let a_peak = rng.gen_range(0.9..=1.05) * G;
            let duration = (max_dds() * (to - at).norm() / a_peak).sqrt().max(0.2);
            if t + duration > end {
                break;
            }
            dashes.push(Manoeuvre {
                t0: t,
                duration,
                from: at,
                to,
            });
            t += duration + rng.gen_range(0.3..=1.2);
            at = to;
        }
        let yaw0 = rng.gen_range(0.0..TAU);
        let mut turns = Vec::new();
        let (mut t, mut yaw) = (hover_s + rng.gen_range(0.3..=1.0), yaw0);
        loop {
            let dyaw = rng.gen_range(90f64..=180.0).to_radians()
                * if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
            let w_peak = rng.gen_range(220f64..=300.0).to_radians();
            let duration = max_ds() * dyaw.abs() / w_peak;
            if t + duration > end {
                break;
            }
            turns.push(Manoeuvre {
                t0: t,
                duration,
                from: yaw,
                to: yaw + dyaw,
            });
            yaw += dyaw;
            t += duration + rng.gen_range(1.0..=3.0);
        }
        let deg = std::f64::consts::PI / 180.0;
        let vib_rot = std::array::from_fn(|_| {
            std::array::from_fn(|_| Sine::draw(&mut rng, 0.1 * deg, 0.2 * deg))
        });
        let vib_pos =
            std::array::from_fn(|_| std::array::from_fn(|_| Sine::draw(&mut rng, 0.0005, 0.001)));
        Self {
            hover_s,
            start,
            dashes,
            yaw0,
            turns,
            vib_rot,
            vib_pos,
        }
    }

    /// Length of the take-off hover, seconds.
    pub fn hover_s(&self) -> f64 {
        self.hover_s
    }

    /// Number of dashes (each ends in a stop).
    pub fn dashes(&self) -> usize {
        self.dashes.len()
    }

    /// The flight without vibration: `T_world_rig` at `t_s`.
    pub fn smooth_pose_at(&self, t_s: f64) -> Isometry3<f64> {
        let t = if t_s.is_finite() { t_s } else { 0.0 };
        let (p, _, a) = timeline(&self.dashes, self.start, t);
        let (yaw, _, _) = timeline(&self.turns, self.yaw0, t);
        let specific_force = a - Vector3::new(0.0, G, 0.0);
        let tilt = UnitQuaternion::rotation_between(&-Vector3::y(), &specific_force)
            .unwrap_or_else(UnitQuaternion::identity);
        let r = tilt * UnitQuaternion::from_scaled_axis(Vector3::y() * yaw);
        Isometry3::from_parts(Translation3::from(p), r)
    }

    /// Velocity of the smooth flight's rig centre, m/s (world frame).
    pub fn velocity_world_at(&self, t_s: f64) -> Vector3<f64> {
        let t = if t_s.is_finite() { t_s } else { 0.0 };
        timeline(&self.dashes, self.start, t).1
    }

    /// Acceleration of the smooth flight's rig centre, m/s^2 (world frame).
    pub fn acceleration_world_at(&self, t_s: f64) -> Vector3<f64> {
        let t = if t_s.is_finite() { t_s } else { 0.0 };
        timeline(&self.dashes, self.start, t).2
    }
}

impl Trajectory for Aggressive {
    fn pose_at(&self, t_s: f64) -> Isometry3<f64> {
        let t = if t_s.is_finite() { t_s } else { 0.0 };
        let smooth = self.smooth_pose_at(t);
        let r_vib = UnitQuaternion::from_scaled_axis(vib(&self.vib_rot, t));
        let p = smooth.translation.vector + smooth.rotation * vib(&self.vib_pos, t);
        Isometry3::from_parts(Translation3::from(p), smooth.rotation * r_vib)
    }

    fn duration_s(&self) -> Option<f64> {
        Some(AGGRESSIVE_DURATION_S)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Rig;
    use crate::sim::hallway::Hallway;
    use crate::sim::trajectory::check_clearance;

    /// World angular velocity by a central difference, rad/s.
    fn w_world(f: &dyn Fn(f64) -> Isometry3<f64>, t: f64, h: f64) -> Vector3<f64> {
        let r0 = f(t - h).rotation;
        let r1 = f(t + h).rotation;
        (r1 * r0.inverse()).scaled_axis() / (2.0 * h)
    }

    #[test]
    fn smoothstep_constants() {
        let n = 100_000;
        let (mut m1, mut m2) = (0.0f64, 0.0f64);
        for i in 0..=n {
            let (_, d, dd) = smoothstep(i as f64 / n as f64);
            m1 = m1.max(d);
            m2 = m2.max(dd.abs());
        }
        assert!((m1 - max_ds()).abs() < 1e-9, "{m1}");
        assert!(
            (m2 - max_dds()).abs() < 1e-6 && (m2 - 9.372).abs() < 1e-3,
            "{m2}"
        );
        assert_eq!(smoothstep(0.0).0, 0.0);
        assert!((smoothstep(1.0).0 - 1.0).abs() < 1e-12);
    }

    #[test]
    fn deterministic_per_seed() {
        assert_eq!(Aggressive::new(3), Aggressive::new(3));
        let d = (Aggressive::new(3).pose_at(20.0).translation.vector
            - Aggressive::new(4).pose_at(20.0).translation.vector)
            .norm();
        assert!(d > 0.1, "{d}");
    }

    #[test]
    fn hovers_then_dashes_with_stops_at_about_1g() {
        for seed in 0..6 {
            let f = Aggressive::new(seed);
            let hover = f.hover_s();
            assert!((2.0..=2.5).contains(&hover));
            // Hover: the smooth pose holds; the vibrating one moves by mm.
            let p0 = f.smooth_pose_at(0.0);
            let (mut shake, mut stops, mut moving) = (0.0f64, 0, false);
            let (mut a_max, mut v_max) = (0.0f64, 0.0f64);
            let h = 0.005;
            let mut t = 0.0;
            while t < AGGRESSIVE_DURATION_S {
                if t < hover - 0.01 {
                    assert_eq!(f.smooth_pose_at(t), p0, "seed {seed} t {t}");
                    let d = f.pose_at(t).translation.vector - p0.translation.vector;
                    shake = shake.max(d.norm());
                }
                // Acceleration measured from the positions.
                let x = |t: f64| f.smooth_pose_at(t).translation.vector;
                let acc = (x(t + h) - 2.0 * x(t) + x(t - h)) / (h * h);
                assert!((acc - f.acceleration_world_at(t)).norm() < 0.01);
                a_max = a_max.max(acc.norm());
                let v = f.velocity_world_at(t).norm();
                v_max = v_max.max(v);
                if v > 0.5 {
                    moving = true;
                } else if moving && v < 1e-6 {
                    stops += 1;
                    moving = false;
                }
                t += 0.01;
            }
            eprintln!(
                "seed {seed}: hover {hover:.2} s (shake {:.1} mm), peak acceleration {:.2} g, \
                 peak speed {v_max:.2} m/s, {stops} stops",
                shake * 1e3,
                a_max / G
            );
            assert!(shake > 0.0005 && shake < 0.006, "seed {seed}: {shake}");
            assert!(
                (0.85 * G..=1.1 * G).contains(&a_max),
                "seed {seed}: peak acceleration {a_max}"
            );
            assert!(stops >= 8 && stops == f.dashes(), "seed {seed}: {stops}");
            assert!(v_max > 3.0, "seed {seed}: {v_max}");
        }
    }

    #[test]
    fn yaw_bursts_of_200_deg_s_and_smooth_attitude() {
        for seed in 0..6 {
            let f = Aggressive::new(seed);
            let smooth = |t: f64| f.smooth_pose_at(t);
            let full = |t: f64| f.pose_at(t);
            let (mut yaw_max, mut yaw_hover, mut jump) = (0.0f64, 0.0f64, 0.0f64);
            let mut yaw_world_max = 0.0f64;
            let (mut tilt_max, mut vib_max) = (0.0f64, 0.0f64);
            let mut prev = w_world(&smooth, 0.0, 1e-4);
            let mut t = 0.0;
            while t < AGGRESSIVE_DURATION_S {
                let w = w_world(&smooth, t, 1e-4);
                // Yaw: about the rig's vertical axis (what a gyro sees), and
                // about the hallway's (y; less when tilted).
                let up_rig = f.smooth_pose_at(t).rotation * Vector3::y();
                yaw_max = yaw_max.max(w.dot(&up_rig).abs().to_degrees());
                yaw_world_max = yaw_world_max.max(w.y.abs().to_degrees());
                if t < f.hover_s() {
                    yaw_hover = yaw_hover.max(w_world(&full, t, 1e-4).norm().to_degrees());
                }
                jump = jump.max((w - prev).norm());
                prev = w;
                let up = f.smooth_pose_at(t).rotation * -Vector3::y();
                tilt_max = tilt_max.max(up.angle(&-Vector3::y()).to_degrees());
                let vib = f
                    .pose_at(t)
                    .rotation
                    .angle_to(&f.smooth_pose_at(t).rotation);
                vib_max = vib_max.max(vib.to_degrees());
                t += 0.002;
            }
            eprintln!(
                "seed {seed}: yaw rate {yaw_max:.0} deg/s (about the vertical {yaw_world_max:.0}), \
                 tilt {tilt_max:.1} deg, vibration {vib_max:.2} deg, hover rate {yaw_hover:.0} deg/s"
            );
            assert!((200.0..=320.0).contains(&yaw_max), "seed {seed}: {yaw_max}");
            assert!(yaw_world_max >= 150.0, "seed {seed}: {yaw_world_max}");
            // Vibration only during the hover: tens of deg/s, no burst.
            assert!(
                yaw_hover > 5.0 && yaw_hover < 250.0,
                "seed {seed}: {yaw_hover}"
            );
            // Continuous angular velocity (no step between 2 ms samples).
            assert!(jump < 0.1, "seed {seed}: {jump} rad/s");
            assert!(
                tilt_max > 30.0 && tilt_max < 60.0,
                "seed {seed}: {tilt_max}"
            );
            assert!(vib_max > 0.2 && vib_max < 1.1, "seed {seed}: {vib_max}");
        }
    }

    #[test]
    fn stays_inside_the_hallway_clearance() {
        let half = Hallway::default().half_extents();
        let rig = Rig::builtin_uav();
        for seed in 0..20 {
            let f = Aggressive::new(seed);
            let frames = (AGGRESSIVE_DURATION_S * 30.0) as u64 + 1;
            check_clearance(&f, &rig, &half, frames, 30.0, 0.0, None)
                .unwrap_or_else(|e| panic!("seed {seed}: {e}"));
            let mut t = 0.0;
            while t < AGGRESSIVE_DURATION_S {
                let p = f.pose_at(t).translation.vector;
                for k in 0..3 {
                    assert!(half[k] - p[k].abs() >= 2.4, "seed {seed} t {t}: {p}");
                }
                t += 0.05;
            }
        }
    }
}
