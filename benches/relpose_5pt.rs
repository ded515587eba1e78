//! Five-point solver timings on pre-generated random problems (points at
//! 2..20 m all around the sphere, rotations up to 30 degrees), cycled through.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use spherevo::geometry::relpose_5pt::{essential_5pt, relpose_5pt, MAX_SOLUTIONS};
use spherevo::geometry::RelPose;

type Problem = ([Vector3<f64>; 5], [Vector3<f64>; 5]);

fn unit(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    Vector3::new(
        rng.sample(StandardNormal),
        rng.sample(StandardNormal),
        rng.sample(StandardNormal),
    )
    .normalize()
}

fn problems(n: usize) -> Vec<Problem> {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    (0..n)
        .map(|_| {
            let angle = rng.gen_range(0.0..30.0_f64).to_radians();
            let rotation = Rotation3::from_scaled_axis(unit(&mut rng) * angle);
            let translation = unit(&mut rng) * rng.gen_range(0.1..1.0);
            let mut b_1 = [Vector3::zeros(); 5];
            let mut b_2 = [Vector3::zeros(); 5];
            for k in 0..5 {
                let x_1 = unit(&mut rng) * rng.gen_range(2.0..20.0);
                b_1[k] = x_1.normalize();
                b_2[k] = (rotation * x_1 + translation).normalize();
            }
            (b_1, b_2)
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let probs = problems(1024);
    let mut i = 0;
    c.bench_function("essential_5pt", |b| {
        let mut out = [Matrix3::zeros(); MAX_SOLUTIONS];
        b.iter(|| {
            let (b_1, b_2) = &probs[i % probs.len()];
            i += 1;
            black_box(essential_5pt(black_box(b_1), black_box(b_2), &mut out))
        })
    });
    let mut i = 0;
    c.bench_function("relpose_5pt", |b| {
        let mut out = [RelPose::identity(); MAX_SOLUTIONS];
        b.iter(|| {
            let (b_1, b_2) = &probs[i % probs.len()];
            i += 1;
            black_box(relpose_5pt(black_box(b_1), black_box(b_2), &mut out))
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
