//! Tests of the five-point solver and its root finder: solution tables on
//! random and degenerate scenes, both code paths (fused multiply-adds and
//! portable), the Sturm sequences and the polynomial evaluation.

use super::roots::*;
use super::*;
use crate::geometry::essential::essential_from_motion;
use nalgebra::Rotation3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

type Solver =
    fn(&[Vector3<f64>; 5], &[Vector3<f64>; 5], &mut [Matrix3<f64>; MAX_SOLUTIONS]) -> usize;

/// Both code paths: the dispatched one (fused multiply-adds on CPUs with
/// AVX2 and FMA) and the portable one, which must stay tested on such
/// CPUs too.
const SOLVERS: [(&str, Solver); 2] = [("dispatched", essential_5pt), ("portable", solve::<false>)];

/// [`relpose_5pt`] with the given essential-matrix solver.
fn relpose_with(
    solver: Solver,
    b_1: &[Vector3<f64>; 5],
    b_2: &[Vector3<f64>; 5],
    out: &mut [RelPose; MAX_SOLUTIONS],
) -> usize {
    let mut essentials = [Matrix3::zeros(); MAX_SOLUTIONS];
    let n_e = solver(b_1, b_2, &mut essentials);
    poses_from_essentials(&essentials[..n_e], b_1, b_2, out)
}

use crate::geometry::test_support::unit;

fn random_pose(rng: &mut ChaCha8Rng) -> RelPose {
    let angle = rng.gen_range(0.0..30.0_f64).to_radians();
    RelPose {
        rotation: Rotation3::from_scaled_axis(unit(rng) * angle),
        translation: unit(rng) * rng.gen_range(0.1..1.0),
    }
}

/// Five points at 2..20 m all around the sphere and their bearings.
fn random_problem(rng: &mut ChaCha8Rng, pose: &RelPose) -> ([Vector3<f64>; 5], [Vector3<f64>; 5]) {
    let mut b_1 = [Vector3::zeros(); 5];
    let mut b_2 = [Vector3::zeros(); 5];
    for k in 0..5 {
        let x_1 = unit(rng) * rng.gen_range(2.0..20.0);
        b_1[k] = x_1.normalize();
        b_2[k] = pose.transform(&x_1).normalize();
    }
    (b_1, b_2)
}

/// Rotation angle between two poses in degrees, accurate for tiny angles
/// (`||R_a - R_b||_F = 2 sqrt(2) sin(angle / 2)`), never NaN for proper rotations.
fn rotation_error_deg(a: &RelPose, b: &RelPose) -> f64 {
    let d = (a.rotation.matrix() - b.rotation.matrix()).norm();
    (2.0 * (d / (2.0 * std::f64::consts::SQRT_2)).min(1.0).asin()).to_degrees()
}

/// (rotation error, translation direction error) in degrees of the best
/// of the returned poses.
fn best_error(poses: &[RelPose], truth: &RelPose) -> (f64, f64) {
    let truth = RelPose {
        rotation: truth.rotation,
        translation: truth.translation.normalize(),
    };
    poses
        .iter()
        .map(|p| {
            (
                rotation_error_deg(p, &truth),
                p.translation_dir_error_deg(&truth),
            )
        })
        .fold((f64::INFINITY, f64::INFINITY), |best, e| {
            if e.0.max(e.1) < best.0.max(best.1) {
                e
            } else {
                best
            }
        })
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

#[test]
fn explicit_products_match_index_tables() {
    let mut rng = ChaCha8Rng::seed_from_u64(19);
    for _ in 0..10 {
        let a: Lin = [0; 4].map(|_| rng.gen_range(-1.0..1.0));
        let b: Lin = [0; 4].map(|_| rng.gen_range(-1.0..1.0));
        let q: Quad = [0; 10].map(|_| rng.gen_range(-1.0..1.0));
        let mut want_q = [0.0; 10];
        let mut want_c = [0.0; 20];
        for i in 0..4 {
            for j in 0..4 {
                want_q[LIN_LIN[i][j]] += a[i] * b[j];
            }
        }
        for i in 0..10 {
            for j in 0..4 {
                want_c[QUAD_LIN[i][j]] += q[i] * b[j];
            }
        }
        for got_q in [mul_lin_lin::<false>(&a, &b), mul_lin_lin::<true>(&a, &b)] {
            for (g, w) in got_q.iter().zip(&want_q) {
                assert!((g - w).abs() < 1e-15);
            }
        }
        // Lane 1 carries (q, b), lane 0 zeros.
        let q2: Pair<10> = std::array::from_fn(|n| [0.0, q[n]]);
        let b2: Pair<4> = std::array::from_fn(|n| [0.0, b[n]]);
        let got_c = mul_quad_lin2::<false>(None, &q2, &b2);
        for (g, w) in got_c.iter().zip(&want_c) {
            assert!((g[1] - w).abs() < 1e-15 && g[0] == 0.0);
        }
        // The same with the products added to an accumulator.
        let acc: Pair<20> = std::array::from_fn(|c| [0.0, c as f64]);
        for got in [
            mul_quad_lin2::<false>(Some(&acc), &q2, &b2),
            mul_quad_lin2::<true>(Some(&acc), &q2, &b2),
        ] {
            for (c, (g, w)) in got.iter().zip(&want_c).enumerate() {
                assert!((g[1] - w - c as f64).abs() < 1e-14 && g[0] == 0.0);
            }
        }
    }
}

#[test]
fn refinement_converges_to_the_true_essential_matrix() {
    let mut rng = ChaCha8Rng::seed_from_u64(18);
    for _ in 0..100 {
        let pose = random_pose(&mut rng);
        let (b_1, b_2) = random_problem(&mut rng, &pose);
        let Some(basis) = null_space::<false>(&b_1, &b_2) else {
            panic!("no null space");
        };
        // The true E lies in the null space: its unit coefficients.
        let e_true = essential_from_motion(&pose).normalize();
        let a_true = Vector4::from_fn(|n, _| {
            (0..9)
                .map(|k| basis[n][k] * e_true[(k / 3, k % 3)])
                .sum::<f64>()
        });
        assert!((a_true.norm() - 1.0).abs() < 1e-12);
        let noise = Vector4::from_fn(|_, _| rng.gen_range(-1e-4..1e-4));
        let a = (a_true + noise).normalize();
        let e = combine::<false>(&basis, &a);
        let (a, _) = refine_coefficients(&basis, &a, &e, &essential_residual(&e));
        let err = (a - a_true).norm().min((a + a_true).norm());
        assert!(err < 1e-10, "refined coefficient error {err}");
        assert!(essential_residual(&combine::<false>(&basis, &a)).norm() < 1e-13);
    }
}

#[test]
fn index_tables_are_consistent() {
    for i in 0..4 {
        for j in 0..4 {
            assert_eq!(QUAD_EXP[LIN_LIN[i][j]], product_exp(LIN_EXP[i], LIN_EXP[j]));
        }
    }
    for i in 0..10 {
        for j in 0..4 {
            assert_eq!(
                CUBIC_EXP[QUAD_LIN[i][j]],
                product_exp(QUAD_EXP[i], LIN_EXP[j])
            );
        }
    }
}

#[test]
fn split_evaluation_matches_horner() {
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    for _ in 0..100 {
        let q: [f64; 11] = std::array::from_fn(|_| rng.gen_range(-1.0..1.0));
        let d: [f64; 10] = std::array::from_fn(|i| (i + 1) as f64 * q[i + 1]);
        let split = SplitPoly::new(&q);
        let x = rng.gen_range(-3.0..3.0);
        let scale = 3.0_f64.powi(10) * 10.0;
        let (f, df) = split.eval_with_derivative::<false>(x);
        assert!((f - horner::<false>(&q, x)).abs() < 1e-14 * scale);
        assert!((df - horner::<false>(&d, x)).abs() < 1e-14 * scale * 10.0);
        assert_eq!(f, split.eval::<false>(x));
        let (f, df) = split.eval_with_derivative::<true>(x);
        assert!((f - horner::<true>(&q, x)).abs() < 1e-14 * scale);
        assert!((df - horner::<true>(&d, x)).abs() < 1e-14 * scale * 10.0);
        assert_eq!(f, split.eval::<true>(x));
    }
}

#[test]
fn sturm_recurrence_counts_real_roots_in_intervals() {
    // Random degree-10 polynomials with 0..10 real roots (the rest in
    // complex pairs): the recurrence-evaluated sign counts must give the
    // number of real roots in every interval (a, b].
    let mut rng = ChaCha8Rng::seed_from_u64(16);
    let mut tested = 0;
    for trial in 0..200 {
        let n_real = 2 * (trial % 6);
        let mut p = [0.0; 11];
        p[0] = rng.gen_range(0.5..2.0);
        let mut deg = 0;
        let mut real = Vec::new();
        let mul = |p: &mut [f64; 11], r: &[f64], deg: &mut usize| {
            let mut out = [0.0; 11];
            for i in 0..=*deg {
                for (j, c) in r.iter().enumerate() {
                    out[i + j] += p[i] * c;
                }
            }
            *deg += r.len() - 1;
            *p = out;
        };
        for _ in 0..n_real {
            let r = rng.gen_range(-5.0..5.0);
            real.push(r);
            mul(&mut p, &[-r, 1.0], &mut deg);
        }
        while deg < 10 {
            // (z - u)^2 + v^2 with v > 0.
            let (u, v) = (rng.gen_range(-5.0..5.0), rng.gen_range(0.1..3.0));
            mul(&mut p, &[u * u + v * v, -2.0 * u, 1.0], &mut deg);
        }
        let Some(sturm) = Sturm10::new::<false>(&p) else {
            continue; // degree drop: the generic sequence handles it
        };
        let Some(sturm_fma) = Sturm10::new::<true>(&p) else {
            continue;
        };
        tested += 1;
        for _ in 0..10 {
            let (a, b) = (rng.gen_range(-6.0..6.0), rng.gen_range(-6.0..6.0));
            let (a, b) = if a < b { (a, b) } else { (b, a) };
            let want = real.iter().filter(|&&r| r > a && r <= b).count() as i32;
            let got = sturm.sign_changes::<false>(a) - sturm.sign_changes::<false>(b);
            let got_fma = sturm_fma.sign_changes::<true>(a) - sturm_fma.sign_changes::<true>(b);
            // Roots closer than 1e-9 to an end may go either way.
            if real
                .iter()
                .all(|r| (r - a).abs() > 1e-9 && (r - b).abs() > 1e-9)
            {
                assert_eq!(got, want, "trial {trial}: ({a}, {b}], roots {real:?}");
                assert_eq!(got_fma, want, "FMA, trial {trial}: ({a}, {b}]");
            }
        }
    }
    assert!(
        tested > 150,
        "generic Sturm sequence in {tested} of 200 trials"
    );
}

#[test]
fn real_roots_of_known_polynomials() {
    real_roots_of_known_polynomials_with::<false>();
    real_roots_of_known_polynomials_with::<true>();
}

fn real_roots_of_known_polynomials_with<const FMA: bool>() {
    // (z - 1)(z + 2)(z - 0.5)(z - 3)(z + 7)(z^2 + 1)(z - 10)(z + 0.1)(z - 0.1001)
    let real = [1.0, -2.0, 0.5, 3.0, -7.0, 10.0, -0.1, 0.1001];
    let mut p = [0.0; 11];
    p[0] = 1.0;
    let mut deg = 0;
    let mut mul = |r: &[f64]| {
        // Multiply p by (sum r_i z^i).
        let mut out = [0.0; 11];
        for i in 0..=deg {
            for (j, c) in r.iter().enumerate() {
                out[i + j] += p[i] * c;
            }
        }
        deg += r.len() - 1;
        p = out;
    };
    for &r in &real {
        mul(&[-r, 1.0]);
    }
    mul(&[1.0, 0.0, 1.0]);
    let mut roots = [0.0; 10];
    let n = real_roots::<FMA>(&p, &mut roots);
    assert_eq!(n, real.len());
    let mut got = roots[..n].to_vec();
    got.sort_by(f64::total_cmp);
    let mut want = real.to_vec();
    want.sort_by(f64::total_cmp);
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() < 1e-10 * w.abs().max(1.0), "{g} vs {w}");
    }
    // No real roots.
    let mut p = [0.0; 11];
    p[0] = 1.0;
    p[10] = 1.0;
    assert_eq!(real_roots::<FMA>(&p, &mut roots), 0);
    // Zero polynomial and NaN.
    assert_eq!(real_roots::<FMA>(&[0.0; 11], &mut roots), 0);
    assert_eq!(real_roots::<FMA>(&[f64::NAN; 11], &mut roots), 0);
}

#[test]
fn returned_essentials_satisfy_all_constraints() {
    for (path, solver) in SOLVERS {
        let mut rng = ChaCha8Rng::seed_from_u64(20);
        let mut out = [Matrix3::zeros(); MAX_SOLUTIONS];
        let mut counts = [0_usize; MAX_SOLUTIONS + 1];
        let mut residuals = Vec::new();
        for _ in 0..1000 {
            let pose = random_pose(&mut rng);
            let (b_1, b_2) = random_problem(&mut rng, &pose);
            let n = solver(&b_1, &b_2, &mut out);
            counts[n] += 1;
            for e in &out[..n] {
                assert!((e.norm() - std::f64::consts::SQRT_2).abs() < 1e-12);
                // In the null space by construction.
                for (p, q) in b_1.iter().zip(&b_2) {
                    assert!(q.dot(&(e * p)).abs() < 1e-12, "epipolar residual");
                }
                let trace = 2.0 * e * e.transpose() * e - (e * e.transpose()).trace() * e;
                residuals.push(e.determinant().abs().max(trace.norm()));
            }
        }
        let (r50, r99, rmax) = (
            quantile(&mut residuals, 0.5),
            quantile(&mut residuals, 0.99),
            quantile(&mut residuals, 1.0),
        );
        eprintln!("{path}: solution counts {counts:?}; essential residual median {r50:.1e} p99 {r99:.1e} max {rmax:.1e}");
        // Real roots come in even numbers (0, 2, ..., 10).
        assert!(
            counts.iter().skip(1).step_by(2).sum::<usize>() < 10,
            "{path}: odd counts {counts:?}"
        );
        assert!(
            counts[0] < 10,
            "{path}: no solution in {} trials",
            counts[0]
        );
        assert!(
            r50 < 1e-13 && r99 < 1e-9 && rmax < 1e-4,
            "{path}: {r50} {r99} {rmax}"
        );
    }
}

#[test]
fn exact_on_noise_free_data_10000_trials() {
    for (path, solver) in SOLVERS {
        let trials = if cfg!(debug_assertions) { 500 } else { 10_000 };
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let mut poses = [RelPose::identity(); MAX_SOLUTIONS];
        let mut essentials = [Matrix3::zeros(); MAX_SOLUTIONS];
        let (mut rot_err, mut tr_err, mut e_err) = (Vec::new(), Vec::new(), Vec::new());
        let mut backward = 0;
        for _ in 0..trials {
            let pose = random_pose(&mut rng);
            let (b_1, b_2) = random_problem(&mut rng, &pose);
            backward += b_1.iter().chain(&b_2).filter(|b| b.z < 0.0).count();
            let n = relpose_with(solver, &b_1, &b_2, &mut poses);
            let (r, t) = best_error(&poses[..n], &pose);
            rot_err.push(r);
            tr_err.push(t);
            // The true E is among the essential matrices.
            let e_true = essential_from_motion(&pose).normalize();
            let n_e = solver(&b_1, &b_2, &mut essentials);
            let best_e = essentials[..n_e]
                .iter()
                .map(|e| {
                    let e = e.normalize();
                    (e - e_true).norm().min((e + e_true).norm())
                })
                .fold(f64::INFINITY, f64::min);
            e_err.push(best_e);
        }
        let ok = rot_err
            .iter()
            .zip(&tr_err)
            .filter(|(r, t)| **r < 1e-6 && **t < 1e-6)
            .count();
        let rate = ok as f64 / trials as f64;
        eprintln!(
            "{path}: exactness: {ok}/{trials} = {:.4}; rotation err deg median {:.2e} p99 {:.2e} max {:.2e}; \
             translation err deg median {:.2e} p99 {:.2e} max {:.2e}; E err median {:.2e} max {:.2e}",
            rate,
            quantile(&mut rot_err, 0.5),
            quantile(&mut rot_err, 0.99),
            quantile(&mut rot_err, 1.0),
            quantile(&mut tr_err, 0.5),
            quantile(&mut tr_err, 0.99),
            quantile(&mut tr_err, 1.0),
            quantile(&mut e_err, 0.5),
            quantile(&mut e_err, 1.0),
        );
        assert!(rate >= 0.999, "{path}: success rate {rate}");
        assert!(quantile(&mut rot_err, 0.5) < 1e-9);
        assert!(backward > trials * 4, "backward bearings exercised");
    }
}

#[test]
fn backward_looking_cameras() {
    for (path, solver) in SOLVERS {
        // Both cameras look backwards (all bearings have z < 0), moving
        // forward along +z and sideways.
        let mut rng = ChaCha8Rng::seed_from_u64(22);
        let mut poses = [RelPose::identity(); MAX_SOLUTIONS];
        let mut ok = 0;
        for _ in 0..200 {
            let pose = RelPose {
                rotation: Rotation3::from_scaled_axis(unit(&mut rng) * 0.2),
                translation: Vector3::new(rng.gen_range(-0.3..0.3), 0.1, 1.0),
            };
            let mut b_1 = [Vector3::zeros(); 5];
            let mut b_2 = [Vector3::zeros(); 5];
            let mut k = 0;
            while k < 5 {
                let dir = Vector3::new(rng.gen_range(-0.5..0.5), rng.gen_range(-0.5..0.5), -1.0);
                let x_1 = dir.normalize() * rng.gen_range(4.0..20.0);
                let x_2 = pose.transform(&x_1);
                if x_2.z / x_2.norm() > -0.3 {
                    continue;
                }
                b_1[k] = x_1.normalize();
                b_2[k] = x_2.normalize();
                k += 1;
            }
            let n = relpose_with(solver, &b_1, &b_2, &mut poses);
            let (r, t) = best_error(&poses[..n], &pose);
            if r < 1e-6 && t < 1e-6 {
                ok += 1;
            }
        }
        assert!(ok >= 196, "{path}: backward cameras: {ok}/200 exact");
    }
}

#[test]
fn noisy_accuracy() {
    for (path, solver) in SOLVERS {
        // Bearing noise of 0.1 and 1 mrad (1 mrad ~ 0.06 deg, about half a
        // pixel). The best solution's error must be small and scale linearly
        // with the noise (the solver adds no error of its own).
        let trials = if cfg!(debug_assertions) { 200 } else { 2000 };
        let mut poses = [RelPose::identity(); MAX_SOLUTIONS];
        let mut medians = Vec::new();
        for sigma in [1e-4, 1e-3] {
            let mut rng = ChaCha8Rng::seed_from_u64(23);
            let (mut rot_err, mut tr_err) = (Vec::new(), Vec::new());
            let mut empty = 0;
            for _ in 0..trials {
                let pose = RelPose {
                    rotation: Rotation3::from_scaled_axis(unit(&mut rng) * 0.3),
                    translation: unit(&mut rng),
                };
                let (mut b_1, mut b_2) = random_problem(&mut rng, &pose);
                for b in b_1.iter_mut().chain(b_2.iter_mut()) {
                    let n: Vector3<f64> = Vector3::new(
                        rng.sample(StandardNormal),
                        rng.sample(StandardNormal),
                        rng.sample(StandardNormal),
                    );
                    *b = (*b + n * sigma).normalize();
                }
                let n = relpose_with(solver, &b_1, &b_2, &mut poses);
                if n == 0 {
                    // Noise can push a low-parallax point behind a camera.
                    empty += 1;
                    continue;
                }
                let (r, t) = best_error(&poses[..n], &pose);
                rot_err.push(r);
                tr_err.push(t);
            }
            let empty_rate = empty as f64 / trials as f64;
            assert!(
                empty_rate < 0.15,
                "no solution in {empty} of {trials} trials"
            );
            let (r50, t50) = (quantile(&mut rot_err, 0.5), quantile(&mut tr_err, 0.5));
            let (r90, t90) = (quantile(&mut rot_err, 0.9), quantile(&mut tr_err, 0.9));
            eprintln!(
                "{path}: noisy ({sigma} rad): rotation deg median {r50:.4} p90 {r90:.4}; \
                 translation deg median {t50:.3} p90 {t90:.3}; no solution {empty_rate:.3}"
            );
            medians.push((r50, t50));
            // Limits at about twice the observed values (the tail comes from
            // ill-conditioned random five-point configurations).
            let (r_lim, t_lim) = (1000.0 * sigma, 4000.0 * sigma);
            assert!(r50 < r_lim && r90 < 10.0 * r_lim, "rotation {r50} {r90}");
            assert!(t50 < t_lim && t90 < 10.0 * t_lim, "translation {t50} {t90}");
        }
        let (rot_ratio, tr_ratio) = (medians[1].0 / medians[0].0, medians[1].1 / medians[0].1);
        assert!(
            (5.0..20.0).contains(&rot_ratio),
            "rotation error scaling {rot_ratio}"
        );
        assert!(
            (5.0..20.0).contains(&tr_ratio),
            "translation error scaling {tr_ratio}"
        );
    }
}

#[test]
fn degenerate_input_returns_no_solution_without_panicking() {
    for (path, solver) in SOLVERS {
        let mut rng = ChaCha8Rng::seed_from_u64(24);
        let mut poses = [RelPose::identity(); MAX_SOLUTIONS];
        let mut es = [Matrix3::zeros(); MAX_SOLUTIONS];
        let pose = random_pose(&mut rng);
        let (b_1, b_2) = random_problem(&mut rng, &pose);

        let mut nan = b_1;
        nan[2].x = f64::NAN;
        assert_eq!(solver(&nan, &b_2, &mut es), 0);
        assert_eq!(relpose_with(solver, &b_1, &nan, &mut poses), 0);
        let mut inf = b_2;
        inf[4].z = f64::INFINITY;
        assert_eq!(relpose_with(solver, &b_1, &inf, &mut poses), 0);
        let mut zero = b_1;
        zero[0] = Vector3::zeros();
        assert_eq!(relpose_with(solver, &zero, &b_2, &mut poses), 0);
        // All five points identical, and two coincident correspondences.
        assert_eq!(
            relpose_with(solver, &[b_1[0]; 5], &[b_2[0]; 5], &mut poses),
            0
        );
        let (mut c_1, mut c_2) = (b_1, b_2);
        c_1[3] = c_1[1];
        c_2[3] = c_2[1];
        assert_eq!(solver(&c_1, &c_2, &mut es), 0);
        // Pure rotation (t = 0): any result is acceptable, but no panic and
        // bounded output; and the same with tiny translations.
        for scale in [0.0, 1e-12, 1e-6] {
            for _ in 0..50 {
                let pose = RelPose {
                    rotation: Rotation3::from_scaled_axis(unit(&mut rng) * 0.4),
                    translation: unit(&mut rng) * scale,
                };
                let (b_1, b_2) = random_problem(&mut rng, &pose);
                assert!(relpose_with(solver, &b_1, &b_2, &mut poses) <= MAX_SOLUTIONS);
                let n = solver(&b_1, &b_2, &mut es);
                assert!(es[..n].iter().all(|e| e.iter().all(|v| v.is_finite())));
            }
        }
        // Non-unit bearings are fine (scale does not matter).
        let scaled_1 = b_1.map(|b| b * 3.0);
        let n = relpose_with(solver, &scaled_1, &b_2, &mut poses);
        let (r, t) = best_error(&poses[..n], &pose);
        assert!(r < 1e-6 && t < 1e-6, "{path}: scaled bearings");
    }
}

#[test]
fn arbitrary_input_never_panics() {
    for (path, solver) in SOLVERS {
        // Random directions with extreme scales, repeated and antipodal
        // points, collinear and coplanar bearings: bounded, finite output.
        let mut rng = ChaCha8Rng::seed_from_u64(25);
        let mut poses = [RelPose::identity(); MAX_SOLUTIONS];
        let mut es = [Matrix3::zeros(); MAX_SOLUTIONS];
        let trials = if cfg!(debug_assertions) { 300 } else { 3000 };
        for trial in 0..trials {
            let mut b = [Vector3::zeros(); 10];
            for (k, v) in b.iter_mut().enumerate() {
                let scale = 10f64.powi(rng.gen_range(-11..150));
                *v = match (trial + k) % 7 {
                    0 => unit(&mut rng) * scale,
                    1 => Vector3::new(1.0, 0.0, 0.0) * scale,
                    2 => Vector3::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), 0.0),
                    _ => unit(&mut rng),
                };
            }
            if trial % 5 == 0 {
                b[3] = -b[1];
            }
            let b_1 = [b[0], b[1], b[2], b[3], b[4]];
            let b_2 = [b[5], b[6], b[7], b[8], b[9]];
            let n = solver(&b_1, &b_2, &mut es);
            assert!(n <= MAX_SOLUTIONS, "{path}");
            assert!(es[..n].iter().all(|e| e.iter().all(|v| v.is_finite())));
            let n = relpose_with(solver, &b_1, &b_2, &mut poses);
            assert!(poses[..n].iter().all(|p| {
                p.translation.iter().all(|v| v.is_finite())
                    && p.rotation.matrix().iter().all(|v| v.is_finite())
            }));
        }
    }
}
