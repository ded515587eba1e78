//! Exports the image pairs of the front-end bench (`spherevo bench`, `frontend`) for an
//! outside tracker to run on: the PNGs of the built-in flight's frame sets that the bench uses,
//! named as `spherevo sim --out DIR` names them (`cam{i}/{n:06}.png`), and `pairs.csv` with
//! the bench's own Shi-Tomasi corners of every first image and their ground-truth positions in
//! the second image (the renderer's correspondences; empty when the point is not visible).
//!
//! `cargo run --release --example frontend_pairs -- DIR [SEED]` (seed 1, as `spherevo bench`).
//! `scripts/opencv_frontend.py` runs OpenCV on the result.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use spherevo::bench::{bench_corner_options, flight_pairs, ground_truth, PAIRS};
use spherevo::sim::texture::write_png_mono8;
use spherevo::track::{CornerDetector, GrayImage};

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("frontend_pairs: error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn write_png(dir: &Path, camera: usize, frame: u64, img: &GrayImage) -> Result<(), String> {
    let cam_dir = dir.join(format!("cam{camera}"));
    std::fs::create_dir_all(&cam_dir)
        .map_err(|e| format!("{}: cannot create: {e}", cam_dir.display()))?;
    let path = cam_dir.join(format!("{frame:06}.png"));
    let (w, h) = (img.width(), img.height());
    let mut pixels = Vec::with_capacity(w * h);
    for y in 0..h {
        pixels.extend_from_slice(img.row(y));
    }
    write_png_mono8(&path, w as u32, h as u32, &pixels).map_err(|e| e.to_string())
}

fn run() -> Result<(), String> {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(args.next().ok_or("usage: frontend_pairs DIR [SEED]")?);
    let seed: u64 = match args.next() {
        Some(s) => s.parse().map_err(|e| format!("seed {s:?}: {e}"))?,
        None => 1,
    };
    let (renderer, pairs) = flight_pairs(seed, PAIRS);
    let mut csv = String::from("camera,frame_a,frame_b,x,y,x_gt,y_gt\n");
    for pair in &pairs {
        let (w, h) = (pair.image_a.width(), pair.image_a.height());
        let mut det =
            CornerDetector::new(w, h, bench_corner_options()).map_err(|e| e.to_string())?;
        let pts: Vec<[f32; 2]> = det
            .detect(pair.image_a.view(), &[], usize::MAX)
            .map_err(|e| e.to_string())?
            .iter()
            .map(|c| c.pos)
            .collect();
        for (p, t) in pts.iter().zip(ground_truth(&renderer, pair, &pts)) {
            let (gx, gy) = t.map_or((String::new(), String::new()), |t| {
                (format!("{:.6}", t[0]), format!("{:.6}", t[1]))
            });
            let _ = writeln!(
                csv,
                "{},{},{},{},{},{gx},{gy}",
                pair.camera, pair.frame_a, pair.frame_b, p[0], p[1]
            );
        }
        write_png(&dir, pair.camera, pair.frame_a, &pair.image_a)?;
        write_png(&dir, pair.camera, pair.frame_b, &pair.image_b)?;
    }
    let path = dir.join("pairs.csv");
    std::fs::write(&path, csv).map_err(|e| format!("{}: cannot write: {e}", path.display()))?;
    println!(
        "{} image pairs (seed {seed}) written to {}",
        pairs.len(),
        dir.display()
    );
    Ok(())
}
