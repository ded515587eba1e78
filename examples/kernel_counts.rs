//! Runs one hot kernel `N` times after a fixed set-up, on the CPU's own SIMD
//! path or (with `--portable`) the portable one, for instruction counting:
//! `scripts/insn-count-aarch64` runs it under `qemu-aarch64` with a counting
//! plugin for `N = 0` and `N > 0`, so that the difference divided by `N` is
//! the kernel's cost alone (set-up, start-up and exit cancel out).
//!
//! `cargo run --release --example kernel_counts -- KERNEL N [--portable]`
//!
//! Kernels (single thread):
//! - `five-point`: one `essential_5pt` call (random problems of
//!   `benches/relpose_5pt.rs`'s kind, cycled through 64 of them);
//! - `klt`: one KLT frame, 300 features, 21x21, 3 levels, including the new
//!   image's pyramid (`benches/frontend.rs`'s `klt_300_..._small_2px`);
//! - `render-band`: one image of the built-in rig rendered as one band
//!   (camera 0 at a pose of the built-in flight, no blur, with noise).
//!
//! Prints the path taken and a checksum of the results, so that a run can be
//! compared with another (the paths compute the same thing).
//!
//! Measured (qemu-aarch64 7.2, Rust 1.95, aarch64 instructions per call):
//! five-point 21,519 portable / 18,220 with `fmadd` (0.85x); KLT frame
//! 16.68 M on both (the tracker has one path: LLVM vectorises its loops to
//! NEON itself); render band 83.77 M portable / 83.48 M with the NEON ray
//! stage (272 / 271 per pixel: the ray stage's lane code was NEON already,
//! and the texture filter, the same code on both paths, dominates).

use std::hint::black_box;
use std::process::ExitCode;

use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use spherevo::config::Rig;
use spherevo::geometry::relpose_5pt::{essential_5pt, MAX_SOLUTIONS};
use spherevo::sim::flight::Flight;
use spherevo::sim::hallway::Hallway;
use spherevo::sim::render::{RenderOptions, Renderer, Scene};
use spherevo::track::synth::{BlobTexture, RigidMotion};
use spherevo::track::{CornerDetector, CornerOptions, Klt, KltOptions, KltResult};

const USAGE: &str = "usage: kernel_counts five-point|klt|render-band N [--portable]";

fn unit(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    Vector3::new(
        rng.sample(StandardNormal),
        rng.sample(StandardNormal),
        rng.sample(StandardNormal),
    )
    .normalize()
}

type Problem = ([Vector3<f64>; 5], [Vector3<f64>; 5]);

fn five_point_problems(n: usize) -> Vec<Problem> {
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

/// Solutions found over `n` calls.
fn five_point(n: u64) -> f64 {
    let probs = five_point_problems(64);
    let mut out = [Matrix3::zeros(); MAX_SOLUTIONS];
    let mut found = 0usize;
    for i in 0..n as usize {
        let (b_1, b_2) = &probs[i % probs.len()];
        found += essential_5pt(black_box(b_1), black_box(b_2), &mut out);
    }
    found as f64
}

/// Sum of the tracked positions over `n` frames.
fn klt(n: u64) -> Result<f64, String> {
    let (w, h) = (640, 480);
    let tex = BlobTexture::new(2024, w, h, 80.0);
    let (prev_img, curr_img) = tex.render_pair(w, h, &RigidMotion::translation(1.43, -1.37));
    let mut det = CornerDetector::new(w, h, CornerOptions::default()).map_err(|e| e.to_string())?;
    let pts: Vec<[f32; 2]> = det
        .detect(prev_img.view(), &[], 300)
        .map_err(|e| e.to_string())?
        .iter()
        .map(|c| c.pos)
        .collect();
    let opts = KltOptions::default();
    let mut prev = opts.pyramid(w, h).map_err(|e| e.to_string())?;
    let mut curr = opts.pyramid(w, h).map_err(|e| e.to_string())?;
    prev.build(prev_img.view()).map_err(|e| e.to_string())?;
    let mut klt = Klt::new(opts).map_err(|e| e.to_string())?;
    let mut out = vec![KltResult::default(); pts.len()];
    let mut sum = 0.0;
    for _ in 0..n {
        curr.build(black_box(curr_img.view()))
            .map_err(|e| e.to_string())?;
        klt.track(&prev, &curr, &pts, None, &mut out)
            .map_err(|e| e.to_string())?;
        sum += out
            .iter()
            .map(|r| f64::from(r.pos[0] + r.pos[1]))
            .sum::<f64>();
    }
    Ok(sum)
}

/// Sum of the pixels over `n` renders.
fn render_band(n: u64) -> f64 {
    let scene = Scene::procedural(&Hallway::default(), 0);
    let opts = RenderOptions {
        threads: 1,
        ..RenderOptions::default()
    };
    let r = Renderer::new(&Rig::builtin_uav(), scene, opts);
    let pose = Flight::builtin(0).pose_at(2.0);
    let mut out = r.new_buffers();
    out.truncate(1);
    let mut sum = 0u64;
    for i in 0..n {
        r.render(black_box(&pose), i, &mut out);
        sum += out[0].iter().map(|&p| u64::from(p)).sum::<u64>();
    }
    sum as f64
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let portable = args.iter().any(|a| a == "--portable");
    let pos: Vec<&String> = args.iter().filter(|a| !a.starts_with("--")).collect();
    let (Some(kernel), Some(n)) = (pos.first(), pos.get(1).and_then(|s| s.parse::<u64>().ok()))
    else {
        eprintln!("{USAGE}");
        return ExitCode::from(2);
    };
    spherevo::simd::force_portable(portable);
    let check = match kernel.as_str() {
        "five-point" => Ok(five_point(n)),
        "klt" => klt(n),
        "render-band" => Ok(render_band(n)),
        other => Err(format!("unknown kernel {other:?}; {USAGE}")),
    };
    match check {
        Ok(c) => {
            println!(
                "kernel {kernel} x {n}, path {}: checksum {c}",
                spherevo::simd::active_path()
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("kernel_counts: {e}");
            ExitCode::FAILURE
        }
    }
}
