//! Shared test fixtures of the geometry tests: random unit bearings and
//! the synthetic three-camera rig scenes of the robust estimators' tests.

use nalgebra::{Rotation3, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::geometry::RelPose;

/// A uniformly random unit vector (normalised Gaussian).
pub(crate) fn unit(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    Vector3::new(
        rng.sample(StandardNormal),
        rng.sample(StandardNormal),
        rng.sample(StandardNormal),
    )
    .normalize()
}

/// Camera `k`'s rotation `R_rig_cam`: front (z), right side (x), rear (-z).
pub(crate) fn r_rig_cam(k: usize) -> Rotation3<f64> {
    match k {
        0 => Rotation3::identity(),
        1 => Rotation3::from_scaled_axis(Vector3::new(0.0, std::f64::consts::FRAC_PI_2, 0.0)),
        _ => Rotation3::from_scaled_axis(Vector3::new(0.0, std::f64::consts::PI, 0.0)),
    }
}

/// Camera centres (rig frame), ~0.1 m apart, camera 0 at the origin.
pub(crate) fn centres() -> [Vector3<f64>; 3] {
    [
        Vector3::zeros(),
        Vector3::new(0.07, 0.0, -0.07),
        Vector3::new(0.0, 0.0, -0.1),
    ]
}

/// Three-camera synthetic frame pair.
pub(crate) struct Scene {
    pub truth: RelPose,
    /// Spherical-model bearings (from each camera's own centre, rotated
    /// into the rig frame).
    pub b_1: Vec<Vector3<f64>>,
    pub b_2: Vec<Vector3<f64>>,
    pub cam: Vec<u8>,
    pub outlier: Vec<bool>,
}

pub(crate) struct SceneParams {
    pub per_camera: usize,
    pub noise_px: f64,
    pub focal_px: f64,
    pub outlier_ratio: f64,
    /// Half field of view (radians) of each camera (square).
    pub half_fov: f64,
    /// Zero the camera offsets (an exactly spherical rig).
    pub spherical_rig: bool,
}

impl Default for SceneParams {
    fn default() -> Self {
        Self {
            per_camera: 100,
            noise_px: 1.0,
            focal_px: 380.0,
            outlier_ratio: 0.0,
            half_fov: 40f64.to_radians(),
            spherical_rig: false,
        }
    }
}

/// Pixel-plane noise `sigma` (normalised units) on a camera-frame bearing
/// (any sign of z: the noise is in the tangent plane).
pub(crate) fn image_noise(rng: &mut ChaCha8Rng, b: &Vector3<f64>, sigma: f64) -> Vector3<f64> {
    let basis = crate::geometry::refine_central::tangent_basis(b);
    let d = nalgebra::Vector2::new(
        rng.sample::<f64, _>(StandardNormal),
        rng.sample(StandardNormal),
    );
    (b + basis * d * sigma).normalize()
}

/// Points 2-20 m away seen by three orthogonal cameras (front, side,
/// rear) with 0.1 m offsets, `truth` the rig motion.
pub(crate) fn scene(rng: &mut ChaCha8Rng, truth: RelPose, p: &SceneParams) -> Scene {
    let cs = centres();
    let sigma = p.noise_px / p.focal_px;
    let tan = p.half_fov.tan();
    let mut s = Scene {
        truth: RelPose {
            rotation: truth.rotation,
            translation: truth.translation.normalize(),
        },
        b_1: Vec::new(),
        b_2: Vec::new(),
        cam: Vec::new(),
        outlier: Vec::new(),
    };
    for (k, c_k) in cs.iter().enumerate() {
        let r_rc = r_rig_cam(k);
        let c = if p.spherical_rig {
            Vector3::zeros()
        } else {
            *c_k
        };
        let mut made = 0;
        let mut tries = 0;
        while made < p.per_camera && tries < 100 * p.per_camera {
            tries += 1;
            let d_cam =
                Vector3::new(rng.gen_range(-tan..tan), rng.gen_range(-tan..tan), 1.0).normalize();
            let depth = rng.gen_range(2.0..20.0);
            let x_1 = c + r_rc * (d_cam * depth);
            let x_2 = truth.transform(&x_1);
            let d2_cam = r_rc.inverse() * (x_2 - c);
            if !(d2_cam.z > 0.0
                && (d2_cam.x / d2_cam.z).abs() < tan
                && (d2_cam.y / d2_cam.z).abs() < tan)
            {
                continue;
            }
            let b1_cam = image_noise(rng, &d_cam, sigma);
            let is_out = rng.gen_bool(p.outlier_ratio.clamp(0.0, 1.0));
            let b2_cam = if is_out {
                Vector3::new(rng.gen_range(-tan..tan), rng.gen_range(-tan..tan), 1.0).normalize()
            } else {
                image_noise(rng, &d2_cam.normalize(), sigma)
            };
            s.b_1.push(r_rc * b1_cam);
            s.b_2.push(r_rc * b2_cam);
            s.cam.push(k as u8);
            s.outlier.push(is_out);
            made += 1;
        }
    }
    s
}

pub(crate) fn random_motion(rng: &mut ChaCha8Rng) -> RelPose {
    RelPose {
        rotation: Rotation3::from_scaled_axis(unit(rng) * rng.gen_range(2f64..10.0).to_radians()),
        translation: unit(rng) * rng.gen_range(0.2..0.5),
    }
}

pub(crate) fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}
