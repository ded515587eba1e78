//! Linear 17-point relative pose of a generalized camera (Pless 2003), the
//! hypothesis generator of the `generalized` baseline (run in the RANSAC
//! engine, then `refine_generalized`).
//!
//! # Linear system
//! For rays `(c_1, b_1)` (frame 1) and `(c_2, b_2)` (frame 2) with Plücker
//! moments `m_k = c_k x b_k` and `X_2 = R X_1 + t` (metric `t`), the
//! generalized epipolar constraint
//! `b_2^T E b_1 + b_2^T R m_1 + m_2^T R b_1 = 0`, `E = [t]_x R`,
//! is linear in the 18 entries of `(E, R)`: the coefficient of `E_ij` is
//! `b_2,i b_1,j` and that of `R_ij` is `K_ij = b_2,i m_1,j + m_2,i b_1,j`.
//!
//! # The degeneracy of intra-camera correspondences
//! When each correspondence is seen by the same camera in both frame sets
//! (`c_1 = c_2 = c`, our rig), `trace(K) = b_2 . (c x b_1) + (c x b_2) . b_1 = 0`
//! identically, so `(E, R) = (0, I)` satisfies every equation: the linear
//! system always contains this spurious solution and its null space is at
//! least two-dimensional, `{a (E, R) + b (0, I)}` (Li, Hartley, Kim, CVPR
//! 2008). Measured (test `spurious_solution_and_null_space_dimension`): on
//! exact 17-point samples from three offset cameras the 18-column system has
//! exactly two zero singular values (the third is clearly non-zero), and the
//! usual "smallest singular vector" is an arbitrary mix of the two, so its
//! `R` part is not a rotation and its `E` part is scaled arbitrarily.
//!
//! Handling: write `R = R_0 + (tau / sqrt 3) I` with `R_0` traceless (8
//! orthonormal coordinates). `tau` multiplies `trace(K) / sqrt 3`, which is
//! zero for intra-camera rows, so it is dropped; the remaining 17 unknowns
//! `(E, R_0)` have a one-dimensional null space (16 points suffice, we use
//! 17 in least squares). The `E` part of every null vector is `a E_true`,
//! the spurious direction has no `E` part, so `E` is recovered exactly up to
//! scale. `R` then comes from the decomposition of `E` (the two rotations of
//! `essential::motion_from_essential`), which is far better conditioned for
//! small rotations than recovering `R` from `R_0` (whose trace part is
//! lost and whose symmetric part is second order in the angle). For each
//! rotation the translation is `t = s d` with `d` the left null vector of
//! `E` and `s` the least-squares scale of the (linear in `t`) constraint
//! (solved for `1/s`, see `refine_generalized`); `t` or `-t` is kept; the
//! physical candidate is the one with the most sample points in front of
//! both rays (triangulated with the true offsets), ties broken by the
//! residual. (The unconstrained least-squares 3-vector `t` was tried first:
//! with noise its tiny, noisy component along `d` made its direction
//! arbitrary.) If the rows do contain a trace part (cross-camera
//! correspondences), the full 18-column system is solved instead.
//!
//! The null vector is the eigenvector of the smallest eigenvalue of the
//! normal matrix `A^T A` (fixed-size, no allocation). Hand-written because
//! no Rust crate provides generalized relative pose solvers.
use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use crate::geometry::essential::motion_from_essential;
use crate::geometry::triangulate::closest_points_on_rays;
use crate::geometry::{bearing_is_valid, RelPose};

/// Correspondences per minimal sample.
pub const SAMPLE_SIZE: usize = 17;
/// At most one pose is returned.
pub const MAX_SOLUTIONS: usize = 1;

const SQRT_2: f64 = std::f64::consts::SQRT_2;

/// The generalized epipolar row in natural coordinates: `(vec E, vec R)`,
/// both row-major (`v[3i + j] = E_ij`, `v[9 + 3i + j] = R_ij`).
pub fn generalized_epipolar_row(
    b_1: &Vector3<f64>,
    c_1: &Vector3<f64>,
    b_2: &Vector3<f64>,
    c_2: &Vector3<f64>,
) -> SVector<f64, 18> {
    let m_1 = c_1.cross(b_1);
    let m_2 = c_2.cross(b_2);
    let mut row = SVector::<f64, 18>::zeros();
    for i in 0..3 {
        for j in 0..3 {
            row[3 * i + j] = b_2[i] * b_1[j];
            row[9 + 3 * i + j] = b_2[i] * m_1[j] + m_2[i] * b_1[j];
        }
    }
    row
}

/// The row in `(vec E, R_0 (8), tau)` coordinates (module doc).
fn traceless_row(natural: &SVector<f64, 18>) -> SVector<f64, 18> {
    let k = |i: usize, j: usize| natural[9 + 3 * i + j];
    let mut row = SVector::<f64, 18>::zeros();
    row.fixed_rows_mut::<9>(0)
        .copy_from(&natural.fixed_rows::<9>(0));
    row[9] = k(0, 1);
    row[10] = k(0, 2);
    row[11] = k(1, 0);
    row[12] = k(1, 2);
    row[13] = k(2, 0);
    row[14] = k(2, 1);
    row[15] = (k(0, 0) - k(1, 1)) / SQRT_2;
    row[16] = (k(0, 0) + k(1, 1) - 2.0 * k(2, 2)) / 6f64.sqrt();
    row[17] = (k(0, 0) + k(1, 1) + k(2, 2)) / 3f64.sqrt();
    row
}

/// Eigenvector of the smallest eigenvalue of a symmetric matrix.
fn smallest_eigenvector<const N: usize>(m: SMatrix<f64, N, N>) -> Option<SVector<f64, N>>
where
    nalgebra::Const<N>: nalgebra::DimMin<nalgebra::Const<N>, Output = nalgebra::Const<N>>
        + nalgebra::DimSub<nalgebra::U1>,
    nalgebra::DefaultAllocator:
        nalgebra::allocator::Allocator<nalgebra::DimDiff<nalgebra::Const<N>, nalgebra::U1>>,
{
    if !m.iter().all(|v| v.is_finite()) {
        return None;
    }
    let eig = m.symmetric_eigen();
    let k = eig.eigenvalues.imin();
    Some(eig.eigenvectors.column(k).into_owned())
}

/// Relative pose (metric translation) from `n >= 17` generalized
/// correspondences: rays `(c_1[i], b_1[i])` in frame 1 and `(c_2[i], b_2[i])`
/// in frame 2 (rig frame; bearings unit). Returns the number of poses written
/// (0 or 1): 0 on invalid input, mismatched lengths, or a degenerate
/// configuration (e.g. a single camera, where the metric translation is not
/// observable).
pub fn gen_relpose_17pt(
    b_1: &[Vector3<f64>],
    c_1: &[Vector3<f64>],
    b_2: &[Vector3<f64>],
    c_2: &[Vector3<f64>],
    out: &mut [RelPose; MAX_SOLUTIONS],
) -> usize {
    let n = b_1.len();
    if n < SAMPLE_SIZE || b_2.len() != n || c_1.len() != n || c_2.len() != n {
        return 0;
    }
    if !(b_1.iter().chain(b_2).all(bearing_is_valid)
        && c_1
            .iter()
            .chain(c_2)
            .all(|c| c.iter().all(|v| v.is_finite())))
    {
        return 0;
    }
    let mut ata = SMatrix::<f64, 18, 18>::zeros();
    for i in 0..n {
        let row = traceless_row(&generalized_epipolar_row(
            &b_1[i], &c_1[i], &b_2[i], &c_2[i],
        ));
        ata.ger(1.0, &row, &row, 1.0);
    }
    let scale = ata.trace();
    if !(scale > 0.0 && scale.is_finite()) {
        return 0;
    }
    let v_e: SVector<f64, 9> = if ata[(17, 17)] <= 1e-20 * scale {
        // Intra-camera rows: tau is unobservable, solve the 17 others.
        let sub: SMatrix<f64, 17, 17> = ata.fixed_view::<17, 17>(0, 0).into_owned();
        match smallest_eigenvector(sub) {
            Some(v) => v.fixed_rows::<9>(0).into_owned(),
            None => return 0,
        }
    } else {
        match smallest_eigenvector(ata) {
            Some(v) => v.fixed_rows::<9>(0).into_owned(),
            None => return 0,
        }
    };
    let e = Matrix3::new(
        v_e[0], v_e[1], v_e[2], v_e[3], v_e[4], v_e[5], v_e[6], v_e[7], v_e[8],
    );
    let mut cands = [RelPose::identity(); 4];
    if motion_from_essential(&e, &mut cands) != 4 {
        return 0;
    }
    let mut best: Option<(usize, f64, RelPose)> = None;
    // Candidates 0 and 2 carry the two distinct rotations; the direction is
    // E's left null vector, the scale the inverse-scale least squares of
    // `refine_generalized::scale_given_direction`, the sign by cheirality.
    for cand in [cands[0], cands[2]] {
        let r = cand.rotation.matrix();
        let d = cand.translation;
        let (mut num, mut den) = (0.0, 0.0);
        for i in 0..n {
            let p = r * b_1[i];
            let ad = p.cross(&b_2[i]).dot(&d);
            let k = b_2[i].dot(&(r * c_1[i]).cross(&p)) + c_2[i].cross(&b_2[i]).dot(&p);
            let w2 = 1.0 / d.cross(&p).norm_squared() + 1.0 / b_2[i].cross(&d).norm_squared();
            if w2.is_finite() {
                num -= w2 * ad * k;
                den += w2 * k * k;
            }
        }
        let scale = 1.0 / (num / den).abs();
        if !(den > 0.0 && scale.is_finite() && scale > 0.0) {
            continue;
        }
        for t_s in [d * scale, -d * scale] {
            let pose = RelPose {
                rotation: cand.rotation,
                translation: t_s,
            };
            let mut in_front = 0;
            let mut res = 0.0;
            for i in 0..n {
                let p = r * b_1[i];
                let g = t_s.dot(&p.cross(&b_2[i]))
                    + b_2[i].dot(&(r * c_1[i]).cross(&p))
                    + c_2[i].cross(&b_2[i]).dot(&p);
                res += g * g;
                let o_1 = r * c_1[i] + t_s;
                if let Some((l_1, l_2)) = closest_points_on_rays(&o_1, &p, &c_2[i], &b_2[i]) {
                    in_front += usize::from(l_1 > 0.0 && l_2 > 0.0);
                }
            }
            let better = match &best {
                None => true,
                Some((f, r_best, _)) => in_front > *f || (in_front == *f && res < *r_best),
            };
            if better {
                best = Some((in_front, res, pose));
            }
        }
    }
    match best {
        Some((_, _, pose)) => {
            out[0] = pose;
            1
        }
        None => 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::refine_generalized::tests::{gen_scene, random_motion, rot_err_deg, unit};
    use nalgebra::Rotation3;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn centres_of(s: &crate::geometry::refine_generalized::tests::GenScene) -> Vec<Vector3<f64>> {
        s.cam.iter().map(|&k| s.centres[usize::from(k)]).collect()
    }

    #[test]
    fn spurious_solution_and_null_space_dimension() {
        let mut rng = ChaCha8Rng::seed_from_u64(30);
        for _ in 0..5 {
            let truth = random_motion(&mut rng);
            let s = gen_scene(&mut rng, SAMPLE_SIZE, 0.0, truth);
            let c = centres_of(&s);
            let e = truth.translation.cross_matrix() * truth.rotation.matrix();
            let mut v_true = SVector::<f64, 18>::zeros();
            let mut v_spur = SVector::<f64, 18>::zeros();
            for i in 0..3 {
                for j in 0..3 {
                    v_true[3 * i + j] = e[(i, j)];
                    v_true[9 + 3 * i + j] = truth.rotation[(i, j)];
                }
                v_spur[9 + 4 * i] = 1.0;
            }
            let mut a = SMatrix::<f64, 18, 18>::zeros(); // 17 rows + a zero row
            for (i, c_i) in c.iter().enumerate() {
                let row = generalized_epipolar_row(&s.b_1[i], c_i, &s.b_2[i], c_i);
                assert!(row.dot(&v_true).abs() < 1e-14);
                // (E, R) = (0, I) solves every intra-camera equation.
                assert!(row.dot(&v_spur).abs() < 1e-15);
                a.set_row(i, &row.transpose());
            }
            let mut sv: Vec<f64> = a.singular_values().iter().copied().collect();
            sv.sort_by(f64::total_cmp);
            // 17 equations in 18 unknowns (padded with a zero row): rank 16,
            // two zero singular values (true motion and spurious (0, I)).
            assert!(sv[0] < 1e-12 && sv[1] < 1e-12, "{sv:?}");
            assert!(sv[2] > 1e-6, "null space larger than 2: {sv:?}");
            // Traceless parameterisation: the 17-column system has a 1-D
            // null space.
            let mut a17 = SMatrix::<f64, 17, 17>::zeros();
            for (i, c_i) in c.iter().enumerate() {
                let row = traceless_row(&generalized_epipolar_row(&s.b_1[i], c_i, &s.b_2[i], c_i));
                assert!(row[17].abs() < 1e-15);
                a17.set_row(i, &row.fixed_rows::<17>(0).transpose());
            }
            let mut sv17: Vec<f64> = a17.singular_values().iter().copied().collect();
            sv17.sort_by(f64::total_cmp);
            assert!(sv17[0] < 1e-12, "{sv17:?}");
            assert!(
                sv17[1] > 1e-6,
                "reduced system must have a 1-D null space: {sv17:?}"
            );
        }
    }

    #[test]
    fn noise_free_exact() {
        let mut rng = ChaCha8Rng::seed_from_u64(31);
        for _ in 0..20 {
            let truth = random_motion(&mut rng);
            let s = gen_scene(&mut rng, SAMPLE_SIZE, 0.0, truth);
            let c = centres_of(&s);
            let mut out = [RelPose::identity(); MAX_SOLUTIONS];
            assert_eq!(gen_relpose_17pt(&s.b_1, &c, &s.b_2, &c, &mut out), 1);
            assert!(
                rot_err_deg(&out[0].rotation, &truth.rotation) < 1e-7,
                "{:?} {truth:?}",
                out[0]
            );
            assert!((out[0].translation - truth.translation).norm() < 1e-7);
        }
    }

    #[test]
    fn cross_camera_rows_use_full_system() {
        // Correspondences seen by different cameras in the two frame sets:
        // the trace is observable, the 18-column system is used.
        let mut rng = ChaCha8Rng::seed_from_u64(32);
        let truth = random_motion(&mut rng);
        let cs = crate::geometry::refine_generalized::tests::centres();
        let (mut b_1, mut b_2, mut c_1, mut c_2) = (vec![], vec![], vec![], vec![]);
        for i in 0..20 {
            let (k1, k2) = (cs[i % 3], cs[(i + 1) % 3]);
            let x = unit(&mut rng) * 6.0;
            b_1.push((x - k1).normalize());
            b_2.push((truth.transform(&x) - k2).normalize());
            c_1.push(k1);
            c_2.push(k2);
        }
        let mut out = [RelPose::identity(); MAX_SOLUTIONS];
        assert_eq!(gen_relpose_17pt(&b_1, &c_1, &b_2, &c_2, &mut out), 1);
        assert!(rot_err_deg(&out[0].rotation, &truth.rotation) < 1e-6);
        assert!((out[0].translation - truth.translation).norm() < 1e-6);
    }

    #[test]
    fn noisy_samples_are_close() {
        let mut rng = ChaCha8Rng::seed_from_u64(33);
        let mut rot = Vec::new();
        for _ in 0..30 {
            let truth = random_motion(&mut rng);
            let s = gen_scene(&mut rng, 40, 0.5 / 380.0, truth);
            let c = centres_of(&s);
            let mut out = [RelPose::identity(); MAX_SOLUTIONS];
            if gen_relpose_17pt(&s.b_1, &c, &s.b_2, &c, &mut out) == 1 {
                rot.push(out[0].rotation_error_deg(&truth));
            } else {
                rot.push(180.0);
            }
        }
        rot.sort_by(f64::total_cmp);
        assert!(rot[15] < 0.5, "median rotation error {rot:?}");
    }

    #[test]
    fn degenerate_inputs() {
        let mut rng = ChaCha8Rng::seed_from_u64(34);
        let truth = random_motion(&mut rng);
        let s = gen_scene(&mut rng, SAMPLE_SIZE, 0.0, truth);
        let c = centres_of(&s);
        let mut out = [RelPose::identity(); MAX_SOLUTIONS];
        // Too few, mismatched, NaN.
        assert_eq!(
            gen_relpose_17pt(&s.b_1[..16], &c[..16], &s.b_2[..16], &c[..16], &mut out),
            0
        );
        assert_eq!(gen_relpose_17pt(&s.b_1, &c, &s.b_2[..16], &c, &mut out), 0);
        let mut nan = s.b_1.clone();
        nan[3] = Vector3::new(f64::NAN, 0.0, 0.0);
        assert_eq!(gen_relpose_17pt(&nan, &c, &s.b_2, &c, &mut out), 0);
        // All the same correspondence.
        let same = vec![s.b_1[0]; SAMPLE_SIZE];
        let same2 = vec![s.b_2[0]; SAMPLE_SIZE];
        let n = gen_relpose_17pt(&same, &c, &same2, &c, &mut out);
        assert!(n <= 1);
        // Pure translation-free rotation with one camera: no panic.
        let r = Rotation3::from_scaled_axis(Vector3::new(0.0, 0.1, 0.0));
        let b2: Vec<_> = s.b_1.iter().map(|b| r * b).collect();
        let z = vec![Vector3::zeros(); SAMPLE_SIZE];
        let _ = gen_relpose_17pt(&s.b_1, &z, &b2, &z, &mut out);
    }
}
