//! Random rig motions for the two-view experiments (paper Sec. V).
//!
//! A trial places the rig at a random pose near the middle of the hallway
//! (`t_world_rig_1`) and moves it by a random rotation and translation
//! (`t_world_rig_2`). The motion is drawn in the rig's own frame at time 1:
//! rotation vector with per-axis Gaussian components, translation with
//! per-axis Gaussian components plus an optional fixed bias (Fig. 4's
//! "direction of translations" experiment).

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_distr::{Distribution, Normal};

/// Distribution of one random motion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionSpec {
    /// Per-axis standard deviation of the rotation vector, degrees.
    pub rotation_std_deg: f64,
    /// Per-axis standard deviation of the translation, metres.
    pub translation_std_m: f64,
    /// Fixed translation added to every motion (rig frame 1), metres.
    pub translation_bias_m: Vector3<f64>,
    /// Half-width of the cube around the hallway centre where the rig starts.
    pub start_box_m: f64,
    /// Random yaw of the starting pose (degrees, +-), pitch/roll +-10 degrees.
    pub start_yaw_deg: f64,
}

impl Default for MotionSpec {
    fn default() -> Self {
        Self {
            rotation_std_deg: 3.0,
            translation_std_m: 0.2,
            translation_bias_m: Vector3::zeros(),
            start_box_m: 1.0,
            start_yaw_deg: 180.0,
        }
    }
}

fn normal(std: f64) -> Normal<f64> {
    Normal::new(0.0, std.abs()).unwrap_or_else(|_| Normal::new(0.0, 0.0).expect("valid"))
}

/// Draws `(t_world_rig_1, t_world_rig_2)`.
pub fn random_motion<R: Rng>(spec: &MotionSpec, rng: &mut R) -> (Isometry3<f64>, Isometry3<f64>) {
    let b = spec.start_box_m.abs();
    let p1 = Vector3::new(
        rng.gen_range(-b..=b),
        rng.gen_range(-b..=b),
        rng.gen_range(-b..=b),
    );
    let yaw = rng
        .gen_range(-spec.start_yaw_deg.abs()..=spec.start_yaw_deg.abs())
        .to_radians();
    let tilt = 10f64.to_radians();
    let q1 = UnitQuaternion::from_euler_angles(
        rng.gen_range(-tilt..=tilt),
        yaw,
        rng.gen_range(-tilt..=tilt),
    );
    let t_world_rig_1 = Isometry3::from_parts(Translation3::from(p1), q1);
    let nr = normal(spec.rotation_std_deg.to_radians());
    let nt = normal(spec.translation_std_m);
    let rv = Vector3::new(nr.sample(rng), nr.sample(rng), nr.sample(rng));
    let dt = Vector3::new(nt.sample(rng), nt.sample(rng), nt.sample(rng)) + spec.translation_bias_m;
    // Motion of the rig expressed in rig frame 1: the rig moves to dt and turns by rv.
    let t_rig1_rig2 =
        Isometry3::from_parts(Translation3::from(dt), UnitQuaternion::from_scaled_axis(rv));
    (t_world_rig_1, t_world_rig_1 * t_rig1_rig2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn motion_is_deterministic_and_sized() {
        let spec = MotionSpec::default();
        let a = random_motion(&spec, &mut ChaCha8Rng::seed_from_u64(7));
        let b = random_motion(&spec, &mut ChaCha8Rng::seed_from_u64(7));
        assert_eq!(a, b);
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut mean_t = 0.0;
        for _ in 0..200 {
            let (p1, p2) = random_motion(&spec, &mut rng);
            mean_t += (p2.translation.vector - p1.translation.vector).norm() / 200.0;
        }
        // E|N(0, 0.2 I_3)| = 0.2 * 1.596
        assert!((mean_t - 0.32).abs() < 0.05, "{mean_t}");
    }
}
