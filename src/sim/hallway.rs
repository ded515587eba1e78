//! The paper's simulated hallway (Sec. V): a box 10 m wide (x), 20 m high (y)
//! and 20 m deep (z), with 300 random points on each of its six faces, each
//! displaced from its face along the normal by N(0, 1 m), and the observation
//! of those points by the rig's cameras in two frame sets.
//!
//! Observations go through the full camera model: a point is projected into
//! each camera (true intrinsics, distortion and pose in the rig, including the
//! camera's offset from the rig centre), Gaussian pixel noise is added, and the
//! noisy pixel is unprojected and rotated into the rig frame with the
//! *assumed* rig (which experiments may perturb). The result is exactly what
//! the front-end hands the estimator: bearings on the unit sphere.

use nalgebra::{Isometry3, Vector2, Vector3};
use rand::Rng;
use rand_distr::{Distribution, Normal};

use crate::geometry::rig::Rig;
use crate::geometry::RelPose;

/// The hallway's dimensions and point density.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hallway {
    pub width_m: f64,
    pub height_m: f64,
    pub depth_m: f64,
    pub points_per_wall: usize,
    pub wall_offset_std_m: f64,
}

impl Default for Hallway {
    fn default() -> Self {
        Self {
            width_m: 10.0,
            height_m: 20.0,
            depth_m: 20.0,
            points_per_wall: 300,
            wall_offset_std_m: 1.0,
        }
    }
}

impl Hallway {
    /// Random points on the six faces, world frame centred on the box.
    pub fn points<R: Rng>(&self, rng: &mut R) -> Vec<Vector3<f64>> {
        let half = Vector3::new(self.width_m, self.height_m, self.depth_m) * 0.5;
        let offset = Normal::new(0.0, self.wall_offset_std_m.max(0.0))
            .unwrap_or_else(|_| Normal::new(0.0, 0.0).expect("zero-variance normal is valid"));
        let mut out = Vec::with_capacity(6 * self.points_per_wall);
        for axis in 0..3 {
            for sign in [-1.0, 1.0] {
                for _ in 0..self.points_per_wall {
                    let mut p = Vector3::zeros();
                    for k in 0..3 {
                        p[k] = rng.gen_range(-half[k]..=half[k]);
                    }
                    p[axis] = sign * half[axis] + offset.sample(rng);
                    out.push(p);
                }
            }
        }
        out
    }

    /// Half extents of the box.
    pub fn half_extents(&self) -> Vector3<f64> {
        Vector3::new(self.width_m, self.height_m, self.depth_m) * 0.5
    }
}

/// Two-view correspondences as the estimator sees them, with ground truth.
#[derive(Debug, Clone, Default)]
pub struct Observations {
    /// Rig-frame bearings at frame set 1 (through the assumed rig).
    pub b_1: Vec<Vector3<f64>>,
    /// Rig-frame bearings at frame set 2.
    pub b_2: Vec<Vector3<f64>>,
    /// Camera-frame bearings (each camera's own view), frames 1 and 2.
    pub b_cam_1: Vec<Vector3<f64>>,
    pub b_cam_2: Vec<Vector3<f64>>,
    /// Noisy pixels, frames 1 and 2.
    pub px_1: Vec<Vector2<f64>>,
    pub px_2: Vec<Vector2<f64>>,
    /// Index of the camera that saw the correspondence.
    pub cam: Vec<u8>,
    /// True for injected outliers.
    pub outlier: Vec<bool>,
    /// Ground-truth 3D point in rig frame 1 (for triangulation checks).
    pub x_rig_1: Vec<Vector3<f64>>,
}

impl Observations {
    pub fn len(&self) -> usize {
        self.b_1.len()
    }

    pub fn is_empty(&self) -> bool {
        self.b_1.is_empty()
    }

    /// Indices of the correspondences of one camera.
    pub fn of_camera(&self, cam: u8) -> impl Iterator<Item = usize> + '_ {
        (0..self.len()).filter(move |&i| self.cam[i] == cam)
    }

    /// Keeps at most `n` correspondences per camera (the first ones).
    pub fn truncate_per_camera(&mut self, n: usize) {
        let mut counts = [0usize; 256];
        let keep: Vec<bool> = self
            .cam
            .iter()
            .map(|&c| {
                counts[c as usize] += 1;
                counts[c as usize] <= n
            })
            .collect();
        self.retain(&keep);
    }

    fn retain(&mut self, keep: &[bool]) {
        fn filt<T: Copy>(v: &mut Vec<T>, keep: &[bool]) {
            let mut i = 0;
            v.retain(|_| {
                i += 1;
                keep[i - 1]
            });
        }
        filt(&mut self.b_1, keep);
        filt(&mut self.b_2, keep);
        filt(&mut self.b_cam_1, keep);
        filt(&mut self.b_cam_2, keep);
        filt(&mut self.px_1, keep);
        filt(&mut self.px_2, keep);
        filt(&mut self.cam, keep);
        filt(&mut self.outlier, keep);
        filt(&mut self.x_rig_1, keep);
    }
}

/// How points are observed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObserveOptions {
    /// Standard deviation of the Gaussian pixel noise.
    pub noise_px: f64,
    /// Fraction of correspondences replaced by a random pixel in frame 2.
    pub outlier_ratio: f64,
    /// Points closer than this to a camera are not observed.
    pub min_depth_m: f64,
}

impl Default for ObserveOptions {
    fn default() -> Self {
        Self {
            noise_px: 1.0,
            outlier_ratio: 0.0,
            min_depth_m: 0.3,
        }
    }
}

/// Observes `points_world` from rig poses `t_world_rig_1` and `t_world_rig_2`.
///
/// Pixels are generated with `true_rig`; bearings are computed with
/// `assumed_rig` (the calibration the estimator believes). A point is kept
/// when it is in front of the same camera and inside its image in both frames.
pub fn observe<R: Rng>(
    true_rig: &Rig,
    assumed_rig: &Rig,
    points_world: &[Vector3<f64>],
    t_world_rig_1: &Isometry3<f64>,
    t_world_rig_2: &Isometry3<f64>,
    opts: &ObserveOptions,
    rng: &mut R,
) -> Observations {
    let noise = Normal::new(0.0, opts.noise_px.max(0.0))
        .unwrap_or_else(|_| Normal::new(0.0, 0.0).expect("zero-variance normal is valid"));
    let mut obs = Observations::default();
    let t_rig_1_world = t_world_rig_1.inverse();
    let t_rig_2_world = t_world_rig_2.inverse();
    for (k, (cam, cam_assumed)) in true_rig
        .cameras
        .iter()
        .zip(assumed_rig.cameras.iter())
        .enumerate()
    {
        let r_cam_rig = cam.r_rig_cam.inverse();
        for p_w in points_world {
            let x_rig_1 = t_rig_1_world * nalgebra::Point3::from(*p_w);
            let x_rig_2 = t_rig_2_world * nalgebra::Point3::from(*p_w);
            let p_c1 = r_cam_rig * (x_rig_1.coords - cam.t_rig_cam);
            let p_c2 = r_cam_rig * (x_rig_2.coords - cam.t_rig_cam);
            if p_c1.norm() < opts.min_depth_m || p_c2.norm() < opts.min_depth_m {
                continue;
            }
            let (Some(u1), Some(u2)) = (cam.model.project(&p_c1), cam.model.project(&p_c2)) else {
                continue;
            };
            if !cam.model.in_image(&u1) || !cam.model.in_image(&u2) {
                continue;
            }
            let n1 = u1 + Vector2::new(noise.sample(rng), noise.sample(rng));
            let mut n2 = u2 + Vector2::new(noise.sample(rng), noise.sample(rng));
            let is_outlier = opts.outlier_ratio > 0.0 && rng.gen_bool(opts.outlier_ratio.min(1.0));
            if is_outlier {
                n2 = Vector2::new(
                    rng.gen_range(0.0..cam.model.width as f64),
                    rng.gen_range(0.0..cam.model.height as f64),
                );
            }
            let (Some(bc1), Some(bc2)) = (
                cam_assumed.model.unproject(&n1),
                cam_assumed.model.unproject(&n2),
            ) else {
                continue;
            };
            obs.b_1.push(cam_assumed.r_rig_cam * bc1);
            obs.b_2.push(cam_assumed.r_rig_cam * bc2);
            obs.b_cam_1.push(bc1);
            obs.b_cam_2.push(bc2);
            obs.px_1.push(n1);
            obs.px_2.push(n2);
            obs.cam.push(k as u8);
            obs.outlier.push(is_outlier);
            obs.x_rig_1.push(x_rig_1.coords);
        }
    }
    obs
}

/// The relative motion between two world poses in the module's convention:
/// `X_2 = R_2_1 X_1 + t_2_1` with `R_2_1 = R_w2^T R_w1`,
/// `t_2_1 = R_w2^T (p_w1 - p_w2)`.
pub fn relative_motion(t_world_rig_1: &Isometry3<f64>, t_world_rig_2: &Isometry3<f64>) -> RelPose {
    let t_2_1 = t_world_rig_2.inverse() * t_world_rig_1;
    RelPose {
        rotation: t_2_1.rotation.to_rotation_matrix(),
        translation: t_2_1.translation.vector,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn points_lie_near_the_walls() {
        let h = Hallway::default();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let pts = h.points(&mut rng);
        assert_eq!(pts.len(), 1800);
        let half = h.half_extents();
        let near = pts
            .iter()
            .filter(|p| (0..3).any(|k| (p[k].abs() - half[k]).abs() < 6.0))
            .count();
        assert_eq!(near, pts.len());
    }

    #[test]
    fn noise_free_observations_satisfy_the_epipolar_constraint() {
        let rig = Rig::builtin_uav();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let pts = Hallway::default().points(&mut rng);
        let p1 = Isometry3::identity();
        let p2 = Isometry3::new(
            Vector3::new(0.3, -0.1, 0.4),
            Vector3::new(0.02, 0.05, -0.03),
        );
        let opts = ObserveOptions {
            noise_px: 0.0,
            ..Default::default()
        };
        let obs = observe(&rig, &rig, &pts, &p1, &p2, &opts, &mut rng);
        assert!(obs.len() > 200, "{}", obs.len());
        // The side camera faces a wall 5 m away and sees only its middle.
        for c in 0..3u8 {
            assert!(
                obs.of_camera(c).count() > 20,
                "{c}: {}",
                obs.of_camera(c).count()
            );
        }
        let m = relative_motion(&p1, &p2);
        // Exact for the front camera (at the rig centre); the others have an offset.
        for i in obs.of_camera(0) {
            let x2 = m.transform(&obs.x_rig_1[i]);
            assert!(x2.normalize().cross(&obs.b_2[i]).norm() < 1e-7);
            assert!(obs.x_rig_1[i].normalize().cross(&obs.b_1[i]).norm() < 1e-7);
        }
    }
}
