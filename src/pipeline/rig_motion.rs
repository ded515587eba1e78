//! The estimation stage's motion estimator, as configured by `[estimator]`:
//! the spherical model in RANSAC (five-point on bearings, MSAC, LO, LM on the
//! chosen epipolar error), then optionally the generalized refinement with
//! the true camera offsets. Built once, reused for every frame set.
//!
//! # Inlier threshold per camera
//! `ransac_threshold_px` is a pixel distance, so each camera's angle is the
//! pixel threshold over that camera's own focal length
//! ([`camera_angles_rad`]). The central RANSAC scores every correspondence
//! with one angle; it runs at the loosest camera's (so nothing a camera would
//! accept is lost to another camera's longer lens), and when the cameras'
//! angles differ each correspondence is then re-tested against its own
//! camera's angle at the estimated motion (the mask and the inlier count the
//! odometry sees). The generalized re-classification tests each
//! correspondence against its own camera's angle as well. With equal focal
//! lengths all of this is one angle and the re-test is skipped.

use nalgebra::{SMatrix, Vector3};

use super::options::{ErrorKind, EstimatorConfig, RefineKind};
use crate::geometry::epipolar_error::{
    epipolar_error_sq, generalized_error_sq, threshold_sq, EpipolarError,
};
use crate::geometry::essential::essential_from_motion;
use crate::geometry::ransac::{CentralRelposeEstimator, RansacOptions};
use crate::geometry::ray_pairs::RayPairs;
use crate::geometry::refine_generalized::{
    refine_generalized, GeneralizedEstimate, GeneralizedRefineOptions,
};
use crate::geometry::relpose_gyro::translation_given_rotation;
use crate::geometry::rig::Rig;
use crate::geometry::{EstimateError, RelPose};
use nalgebra::Rotation3;

/// One frame-set-to-frame-set motion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigMotion {
    /// `R_2_1` and unit `t_2_1`.
    pub pose: RelPose,
    pub num_inliers: usize,
    /// Translation unobservable: the rig only rotated.
    pub pure_rotation: bool,
    /// The generalized refinement ran and was kept.
    pub generalized: bool,
    /// Information of the central fit over (d_rot, d_tdir), radians^-2.
    pub information: SMatrix<f64, 5, 5>,
}

/// Re-classification rounds of the generalized refinement.
pub const GENERALIZED_ROUNDS: usize = 2;

/// The configured estimator.
pub struct RigMotionEstimator {
    central: CentralRelposeEstimator,
    refine: RefineKind,
    centres_rig: Vec<Vector3<f64>>,
    gen_opts: GeneralizedRefineOptions,
    /// Inlier angle per camera, radians (module doc).
    thresholds_rad: Vec<f64>,
    /// The cameras' angles differ: re-test the central inliers per camera.
    per_camera: bool,
    error: EpipolarError,
    mask: Vec<bool>,
    /// Inlier subsets for the translation refinement given the rotation.
    sub_1: Vec<Vector3<f64>>,
    sub_2: Vec<Vector3<f64>>,
}

/// Hypotheses of the translation given the rotation.
const GIVEN_ROTATION_ITERATIONS: usize = 96;

/// `px` as an angle per camera: `px` over each camera's own focal length
/// (the mean of `fx` and `fy`), radians.
pub fn camera_angles_rad(px: f64, rig: &Rig) -> Vec<f64> {
    rig.cameras
        .iter()
        .map(|c| px / (0.5 * (c.model.fx + c.model.fy)).max(1e-9))
        .collect()
}

/// The central RANSAC's options of `[estimator]` for `rig`: the pixel
/// threshold as the loosest camera's angle (module doc); the config
/// validation runs [`RansacOptions::validate`] on them.
pub fn ransac_options(cfg: &EstimatorConfig, rig: &Rig) -> RansacOptions {
    let loosest = camera_angles_rad(cfg.ransac_threshold_px, rig)
        .into_iter()
        .fold(0.0, f64::max);
    RansacOptions {
        threshold_rad: loosest,
        error: match cfg.error {
            ErrorKind::Angular => EpipolarError::Angular,
            ErrorKind::PaperGeometric => EpipolarError::PaperGeometric,
        },
        confidence: cfg.ransac_confidence,
        min_iterations: cfg.ransac_min_iterations as usize,
        max_iterations: cfg.ransac_max_iterations as usize,
        min_inliers: cfg.min_inliers as usize,
        seed: cfg.seed,
        ..RansacOptions::default()
    }
}

impl RigMotionEstimator {
    /// Options out of range make every estimate fail with
    /// `EstimateError::InvalidOption` (see [`ransac_options`]; the config
    /// validation rejects them first, naming the key).
    pub fn new(cfg: &EstimatorConfig, rig: &Rig) -> Self {
        let thresholds_rad = camera_angles_rad(cfg.ransac_threshold_px, rig);
        let opts = ransac_options(cfg, rig);
        let per_camera = thresholds_rad.iter().any(|&t| t != opts.threshold_rad);
        let error = opts.error;
        // The refinement is pointless when every camera sits at the centre.
        let offsets = rig.cameras.iter().any(|c| c.t_rig_cam.norm() > 1e-6);
        Self {
            central: CentralRelposeEstimator::new(opts),
            refine: if offsets {
                cfg.refine
            } else {
                RefineKind::Sphere
            },
            centres_rig: rig.centres_rig(),
            gen_opts: GeneralizedRefineOptions {
                max_iterations: 6,
                ..GeneralizedRefineOptions::default()
            },
            thresholds_rad,
            per_camera,
            error,
            mask: Vec::with_capacity(1024),
            sub_1: Vec::with_capacity(1024),
            sub_2: Vec::with_capacity(1024),
        }
    }

    /// Motion with the rotation `r_2_1` given (module doc, "Given the
    /// rotation"); `rot_var` is its per-axis variance (rad^2), which the
    /// information carries. Sets the inlier mask.
    pub fn estimate_given_rotation(
        &mut self,
        b_1: &[Vector3<f64>],
        b_2: &[Vector3<f64>],
        cam: &[u8],
        r_2_1: &Rotation3<f64>,
        rot_var: f64,
    ) -> Result<RigMotion, EstimateError> {
        self.mask.clear();
        RayPairs::new(b_1, b_2, cam, &self.centres_rig)?;
        let n = b_1.len();
        if n < 8 {
            return Err(EstimateError::TooFewPoints { got: n, need: 8 });
        }
        let thr = |i: usize| {
            cam.get(i)
                .and_then(|&k| self.thresholds_rad.get(usize::from(k)))
                .copied()
                .unwrap_or(0.0)
        };
        let r = r_2_1.matrix();
        let rb = |i: usize| r * b_1[i].normalize();
        let sampson = |t: &Vector3<f64>, i: usize| {
            let (p, q) = (rb(i), b_2[i].normalize());
            let d = t.cross(&p).norm_squared() + t.cross(&q).norm_squared();
            t.dot(&p.cross(&q)).abs() / d.sqrt().max(1e-12)
        };
        let count = |t: &Vector3<f64>| (0..n).filter(|&i| sampson(t, i) <= thr(i)).count();
        let rotation_only = (0..n)
            .filter(|&i| (b_2[i].normalize() - rb(i)).norm() <= thr(i))
            .count();
        // Deterministic pair sampling (an LCG over the indices).
        let mut state: u64 = 0x9e37_79b9_7f4a_7c15 ^ n as u64;
        let mut next = |m: usize| {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            ((state >> 33) as usize) % m
        };
        let (mut best_t, mut best) = (Vector3::zeros(), 0usize);
        for _ in 0..GIVEN_ROTATION_ITERATIONS {
            let (i, j) = (next(n), next(n));
            if i == j {
                continue;
            }
            let ni = rb(i).cross(&b_2[i].normalize());
            let nj = rb(j).cross(&b_2[j].normalize());
            let t = ni.cross(&nj);
            if !(t.norm() > 1e-12) {
                continue;
            }
            let t = t.normalize();
            let c = count(&t);
            if c > best {
                (best_t, best) = (t, c);
            }
        }
        let mut info = SMatrix::<f64, 5, 5>::zeros();
        for i in 0..3 {
            info[(i, i)] = 1.0 / rot_var.max(1e-12);
        }
        if rotation_only >= best {
            self.mask
                .extend((0..n).map(|i| (b_2[i].normalize() - rb(i)).norm() <= thr(i)));
            return Ok(RigMotion {
                pose: RelPose {
                    rotation: *r_2_1,
                    translation: Vector3::zeros(),
                },
                num_inliers: rotation_only,
                pure_rotation: true,
                generalized: false,
                information: info,
            });
        }
        self.sub_1.clear();
        self.sub_2.clear();
        for i in (0..n).filter(|&i| sampson(&best_t, i) <= thr(i)) {
            self.sub_1.push(b_1[i]);
            self.sub_2.push(b_2[i]);
        }
        let t = translation_given_rotation(r_2_1, &self.sub_1, &self.sub_2)?;
        self.mask.extend((0..n).map(|i| sampson(&t, i) <= thr(i)));
        let num_inliers = self.mask.iter().filter(|&&m| m).count();
        // Direction information of the inliers (Sampson residuals at the
        // camera's angle over 3 as the bearing noise).
        let b = crate::geometry::refine_central::tangent_basis(&t);
        let mut dd = nalgebra::Matrix2::zeros();
        for i in (0..n).filter(|&i| self.mask[i]) {
            let (p, q) = (rb(i), b_2[i].normalize());
            let s = (t.cross(&p).norm_squared() + t.cross(&q).norm_squared())
                .sqrt()
                .max(1e-12);
            let g = b.transpose() * p.cross(&q) / s;
            let sigma = (thr(i) / 3.0).max(1e-9);
            dd += g * g.transpose() / (sigma * sigma);
        }
        info.fixed_view_mut::<2, 2>(3, 3).copy_from(&dd);
        Ok(RigMotion {
            pose: RelPose {
                rotation: *r_2_1,
                translation: t,
            },
            num_inliers,
            pure_rotation: false,
            generalized: false,
            information: info,
        })
    }

    /// Inlier angle per camera, radians (module doc).
    pub fn thresholds_rad(&self) -> &[f64] {
        &self.thresholds_rad
    }

    /// Re-tests the central inliers against their own camera's angle at
    /// `est` (module doc); returns the new inlier count. A correspondence
    /// RANSAC rejected stays rejected (its angle is at most the loosest).
    fn retest_per_camera(
        &mut self,
        est: &RelPose,
        pure_rotation: bool,
        b_1: &[Vector3<f64>],
        b_2: &[Vector3<f64>],
        cam: &[u8],
    ) -> usize {
        let e = essential_from_motion(est);
        let r = est.rotation.matrix();
        let mut n = 0usize;
        for (i, m) in self.mask.iter_mut().enumerate() {
            if !*m {
                continue;
            }
            let (Some(p), Some(q), Some(thr)) = (
                b_1.get(i),
                b_2.get(i),
                cam.get(i)
                    .and_then(|&k| self.thresholds_rad.get(usize::from(k))),
            ) else {
                *m = false;
                continue;
            };
            let (p, q) = (p.normalize(), q.normalize());
            let err_sq = if pure_rotation {
                (q - r * p).norm_squared()
            } else {
                epipolar_error_sq(self.error, &e, &p, &q)
            };
            *m = err_sq <= threshold_sq(*thr);
            n += usize::from(*m);
        }
        n
    }

    /// Inlier mask of the last estimate, indexed like its input.
    pub fn inliers(&self) -> &[bool] {
        &self.mask
    }

    /// Motion from rig-frame bearings `b_1[i] <-> b_2[i]` seen by camera `cam[i]`.
    pub fn estimate(
        &mut self,
        b_1: &[Vector3<f64>],
        b_2: &[Vector3<f64>],
        cam: &[u8],
    ) -> Result<RigMotion, EstimateError> {
        self.mask.clear();
        // The lengths checked once, before any work.
        RayPairs::new(b_1, b_2, cam, &self.centres_rig)?;
        let est = self.central.estimate(b_1, b_2)?;
        self.mask.extend_from_slice(self.central.inliers());
        let num_inliers = if self.per_camera {
            self.retest_per_camera(&est.pose, est.pure_rotation, b_1, b_2, cam)
        } else {
            est.num_inliers
        };
        let mut motion = RigMotion {
            pose: est.pose,
            num_inliers,
            pure_rotation: est.pure_rotation,
            generalized: false,
            information: est.information,
        };
        if self.refine == RefineKind::Generalized && !est.pure_rotation {
            let mut mask = std::mem::take(&mut self.mask);
            let rays = RayPairs::new(b_1, b_2, cam, &self.centres_rig)?;
            let refined = refine_generalized_reclassify_per_camera(
                &est.pose,
                &rays,
                &mut mask,
                &self.thresholds_rad,
                GENERALIZED_ROUNDS,
                &self.gen_opts,
            );
            if let Ok(r) = refined {
                // Keep the refinement only if it stays a valid motion near the start.
                let ok = r.pose_unit.translation.norm() > 0.5
                    && r.pose_unit.rotation_error_deg(&est.pose) < 5.0
                    && r.pose_unit.translation_dir_error_deg(&est.pose) < 30.0;
                if ok {
                    motion.pose = r.pose_unit;
                    motion.generalized = true;
                    motion.num_inliers = r.num_inliers;
                    self.mask = mask;
                    return Ok(motion);
                }
            }
            // Not kept: back to the central inliers.
            mask.clear();
            mask.extend_from_slice(self.central.inliers());
            self.mask = mask;
            if self.per_camera {
                self.retest_per_camera(&est.pose, est.pure_rotation, b_1, b_2, cam);
            }
        }
        Ok(motion)
    }
}

/// Generalized refinement with inlier re-classification: LM with the true
/// camera offsets on `mask`, then the inliers are re-chosen with the
/// generalized error at `threshold_rad` and the fit repeated, up to `rounds`
/// times or until the inlier set stops changing. The central RANSAC chose
/// its inliers under the sphere model, whose bias grows as d_r/T falls; the
/// generalized model has no such bias, so its own inlier set is better.
/// `mask` is updated in place to the final inliers. One angle for every
/// camera; [`refine_generalized_reclassify_per_camera`] takes one per camera.
pub fn refine_generalized_reclassify(
    pose0: &RelPose,
    rays: &RayPairs,
    mask: &mut [bool],
    threshold_rad: f64,
    rounds: usize,
    opts: &GeneralizedRefineOptions,
) -> Result<GeneralizedEstimate, EstimateError> {
    let thr_sq = threshold_sq(threshold_rad);
    reclassify(pose0, rays, mask, |_| thr_sq, rounds, opts)
}

/// [`refine_generalized_reclassify`] with each correspondence tested
/// against its own camera's angle `thresholds_rad[cam[i]]` (module doc); a
/// correspondence of a camera without an angle is never an inlier.
pub fn refine_generalized_reclassify_per_camera(
    pose0: &RelPose,
    rays: &RayPairs,
    mask: &mut [bool],
    thresholds_rad: &[f64],
    rounds: usize,
    opts: &GeneralizedRefineOptions,
) -> Result<GeneralizedEstimate, EstimateError> {
    let thr_sq = |k: usize| thresholds_rad.get(k).map_or(-1.0, |&t| threshold_sq(t));
    reclassify(pose0, rays, mask, thr_sq, rounds, opts)
}

fn reclassify(
    pose0: &RelPose,
    rays: &RayPairs,
    mask: &mut [bool],
    thr_sq_of_camera: impl Fn(usize) -> f64,
    rounds: usize,
    opts: &GeneralizedRefineOptions,
) -> Result<GeneralizedEstimate, EstimateError> {
    let mut est = refine_generalized(pose0, rays, Some(mask), opts)?;
    let later = GeneralizedRefineOptions {
        init_translation: false,
        ..*opts
    };
    for round in 1..rounds.max(1) {
        // The first re-classifications are looser: the sphere model's bias
        // may have rejected good points that the generalized fit explains.
        let widen = (rounds - round).min(2) as f64;
        let mut changed = 0usize;
        let mut count = 0usize;
        for (i, (b_1, b_2)) in rays.b_1().iter().zip(rays.b_2()).enumerate() {
            let k = usize::from(rays.cam_idx()[i]);
            let Some(c) = rays.centres().get(k) else {
                continue;
            };
            let round_thr_sq = thr_sq_of_camera(k) * (1.0 + widen) * (1.0 + widen);
            let inlier = generalized_error_sq(&est.pose, b_1, c, b_2, c) <= round_thr_sq;
            changed += usize::from(inlier != mask[i]);
            count += usize::from(inlier);
            mask[i] = inlier;
        }
        if (changed == 0 && widen == 0.0) || count < 6 {
            break;
        }
        est = refine_generalized(&est.pose, rays, Some(mask), &later)?;
    }
    Ok(est)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The built-in rig's front and side cameras at the centre, with focal
    /// lengths `f_0` and `f_1`.
    fn two_camera_rig(f_0: f64, f_1: f64) -> Rig {
        let mut rig = Rig::builtin_uav();
        rig.cameras.truncate(2);
        for (c, f) in rig.cameras.iter_mut().zip([f_0, f_1]) {
            c.model.fx = f;
            c.model.fy = f;
            c.t_rig_cam = Vector3::zeros();
        }
        rig
    }

    struct Scene {
        b_1: Vec<Vector3<f64>>,
        b_2: Vec<Vector3<f64>>,
        cam: Vec<u8>,
        /// Angle each `b_2` was pushed off its epipolar plane, radians.
        offset_rad: Vec<f64>,
    }

    /// 120 points before each camera (0 looks along rig z, 1 along rig x),
    /// 3-8 m away, seen before and after a 0.3 m, 2 degree motion; the first
    /// 12 of each camera get `b_2` pushed off the epipolar plane by
    /// `offset_px[k] / f_k`.
    fn scene(rig: &Rig, offset_px: [f64; 2], seed: u64) -> Scene {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let r = Rotation3::from_euler_angles(0.01, 0.03, -0.02);
        let t = Vector3::new(0.1, -0.05, 0.28);
        let mut s = Scene {
            b_1: Vec::new(),
            b_2: Vec::new(),
            cam: Vec::new(),
            offset_rad: Vec::new(),
        };
        for (k, &offset_px) in offset_px.iter().enumerate() {
            let f = rig.cameras[k].model.fx;
            for i in 0..120 {
                let d: f64 = rng.gen_range(3.0..8.0);
                let (u, v) = (rng.gen_range(-0.5..0.5) * d, rng.gen_range(-0.4..0.4) * d);
                let x_1 = if k == 0 {
                    Vector3::new(u, v, d)
                } else {
                    Vector3::new(d, v, u)
                };
                let x_2 = r * x_1 + t;
                let mut b_2 = x_2.normalize();
                let offset = if i < 12 { offset_px / f } else { 0.0 };
                if offset > 0.0 {
                    let n = t.cross(&(r * x_1)).normalize();
                    let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
                    b_2 = (b_2 + n * (sign * offset.tan())).normalize();
                }
                s.b_1.push(x_1.normalize());
                s.b_2.push(b_2);
                s.cam.push(k as u8);
                s.offset_rad.push(offset);
            }
        }
        s
    }

    fn config() -> EstimatorConfig {
        EstimatorConfig {
            ransac_threshold_px: 1.5,
            ..EstimatorConfig::default()
        }
    }

    /// With the true rotation, two-point hypotheses find the translation
    /// among 40 % gross outliers; the outliers are rejected; with no
    /// translation at all the motion is a pure rotation.
    #[test]
    fn the_translation_given_the_rotation_survives_outliers() {
        let rig = two_camera_rig(500.0, 500.0);
        let mut s = scene(&rig, [0.0, 0.0], 5);
        let r = Rotation3::from_euler_angles(0.01, 0.03, -0.02);
        let t_true = Vector3::new(0.1, -0.05, 0.28).normalize();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let n = s.b_2.len();
        for i in (0..n).filter(|i| i % 5 < 2) {
            let v = Vector3::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), 1.0);
            s.b_2[i] = (s.b_2[i] + v * 0.2).normalize();
        }
        let mut est = RigMotionEstimator::new(&config(), &rig);
        let m = est
            .estimate_given_rotation(&s.b_1, &s.b_2, &s.cam, &r, 1e-8)
            .unwrap();
        assert!(!m.pure_rotation);
        let err_deg = m.pose.translation.angle(&t_true).to_degrees();
        assert!(err_deg < 1.0, "direction error {err_deg} deg");
        let mask = est.inliers();
        let wrong = (0..n).filter(|&i| mask[i] == (i % 5 < 2)).count();
        assert!(wrong < n / 20, "{wrong} misclassified of {n}");
        assert!(m.information[(0, 0)] > 1e7 && m.information[(3, 3)] > 0.0);
        // Pure rotation: b_2 = R b_1.
        let b_2: Vec<_> = s.b_1.iter().map(|b| r * b).collect();
        let m = est
            .estimate_given_rotation(&s.b_1, &b_2, &s.cam, &r, 1e-8)
            .unwrap();
        assert!(m.pure_rotation && m.num_inliers == n, "{m:?}");
        assert!(est
            .estimate_given_rotation(&s.b_1[..5], &b_2[..5], &s.cam[..5], &r, 1e-8)
            .is_err());
    }

    #[test]
    fn each_camera_takes_its_own_focal_for_the_threshold() {
        // A wide (200 px, front) and a narrow (800 px, side) lens: 1.5 px
        // is 7.5 mrad in the first and 1.9 mrad in the second. An offset
        // `a` is an inlier when `a^2 (1 + rho^2) <= (2 tau)^2`, `rho` in
        // (0, 1] (1 for the side camera, which looks across the motion).
        // The rig's mean focal (500 px, 3 mrad) would reject the wide
        // camera's 1.4 px offsets (7 mrad > 2 tau) and accept the narrow
        // camera's 2.6 px ones (3.25 mrad < sqrt(2) tau).
        let rig = two_camera_rig(200.0, 800.0);
        let mut est = RigMotionEstimator::new(&config(), &rig);
        let angles = est.thresholds_rad().to_vec();
        assert!((angles[0] - 1.5 / 200.0).abs() < 1e-15, "{angles:?}");
        assert!((angles[1] - 1.5 / 800.0).abs() < 1e-15, "{angles:?}");
        let s = scene(&rig, [1.4, 2.6], 3);
        let m = est.estimate(&s.b_1, &s.b_2, &s.cam).unwrap();
        assert!(!m.pure_rotation);
        let mask = est.inliers();
        assert_eq!(mask.len(), s.b_1.len());
        assert_eq!(m.num_inliers, mask.iter().filter(|&&v| v).count());
        for (i, &inlier) in mask.iter().enumerate() {
            let (k, off) = (s.cam[i], s.offset_rad[i]);
            let expected = !(k == 1 && off > 0.0);
            assert_eq!(
                inlier, expected,
                "correspondence {i}, camera {k}, offset {off} rad"
            );
        }
        assert_eq!(m.num_inliers, 240 - 12);
    }

    #[test]
    fn equal_focals_keep_the_central_inliers() {
        // One angle (1.5 px / 400 px = 3.75 mrad) for both cameras: the
        // mask is the central RANSAC's, offsets of 1.2 px (3 mrad) stay
        // and 4 px (10 mrad) go in either camera.
        let rig = two_camera_rig(400.0, 400.0);
        let mut est = RigMotionEstimator::new(&config(), &rig);
        assert!(!est.per_camera);
        for (offset_px, inlier) in [(1.2, true), (4.0, false)] {
            let s = scene(&rig, [offset_px, offset_px], 5);
            let m = est.estimate(&s.b_1, &s.b_2, &s.cam).unwrap();
            assert_eq!(est.inliers(), est.central.inliers());
            for (i, &v) in est.inliers().iter().enumerate() {
                let expected = s.offset_rad[i] == 0.0 || inlier;
                assert_eq!(v, expected, "{offset_px} px, correspondence {i}");
            }
            assert_eq!(m.num_inliers, if inlier { 240 } else { 240 - 24 });
        }
    }

    #[test]
    fn generalized_reclassification_tests_each_camera_at_its_own_angle() {
        // Offsets in both cameras (3 px = 15 mrad wide, 8 px = 10 mrad
        // narrow); the last re-classification is at twice the angle, so an
        // offset stays when `a <= 4 tau / sqrt(1 + rho^2)`. Each camera's
        // own angle keeps the wide camera's (bound >= 21 mrad) and drops the
        // narrow camera's (bound <= 7.5 mrad); one common angle at the mean
        // focal (bound <= 12 mrad) drops the wide camera's as well.
        let rig = two_camera_rig(200.0, 800.0);
        let s = scene(&rig, [3.0, 8.0], 9);
        let angles = camera_angles_rad(1.5, &rig);
        let centres = rig.centres_rig();
        let start = RelPose {
            rotation: Rotation3::from_euler_angles(0.01, 0.03, -0.02),
            translation: Vector3::new(0.1, -0.05, 0.28).normalize(),
        };
        let opts = GeneralizedRefineOptions::default();
        let mut mask = vec![true; s.b_1.len()];
        let rays = RayPairs::new(&s.b_1, &s.b_2, &s.cam, &centres).unwrap();
        refine_generalized_reclassify_per_camera(&start, &rays, &mut mask, &angles, 2, &opts)
            .unwrap();
        let mut common = vec![true; s.b_1.len()];
        refine_generalized_reclassify(
            &start,
            &rays,
            &mut common,
            1.5 / rig.mean_focal_px(),
            2,
            &opts,
        )
        .unwrap();
        for i in 0..s.b_1.len() {
            let offset = s.offset_rad[i] > 0.0;
            assert_eq!(mask[i], !(offset && s.cam[i] == 1), "per camera, {i}");
            if s.cam[i] == 0 {
                assert_eq!(common[i], !offset, "common angle, {i}");
            }
        }
    }
}
