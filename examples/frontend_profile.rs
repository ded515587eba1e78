//! A small, fixed workload for profilers (callgrind, perf): `klt DIR` tracks the corners of the
//! image pairs exported by the `frontend_pairs` example with the bench's KLT options (new
//! image's pyramid included) and detects the corners again; `render N` renders `N` frame sets
//! of the built-in flight on one thread. Prints the wall time; instruction counts come from the
//! profiler (`valgrind --tool=callgrind ...`, then `callgrind_annotate --inclusive=yes`).

use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

use spherevo::bench::{bench_corner_options, bench_klt_options};
use spherevo::sim::flight::Flight;
use spherevo::sim::render::{builtin_renderer, Renderer, BUILTIN_FPS};
use spherevo::sim::texture::read_png_luma;
use spherevo::track::{CornerDetector, GrayImage, Klt, KltResult, TrackStatus};

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let r = match args.first().map(String::as_str) {
        Some("klt") => args
            .get(1)
            .ok_or("usage: klt DIR".to_string())
            .and_then(|d| klt(Path::new(d))),
        Some("render") => {
            let n = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(3);
            render(n);
            Ok(())
        }
        _ => Err("usage: frontend_profile klt DIR | render N".into()),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("frontend_profile: error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn load(path: &Path) -> Result<GrayImage, String> {
    let (w, h, luma) = read_png_luma(path).map_err(|e| e.to_string())?;
    let px = luma
        .iter()
        .map(|v| v.round().clamp(0.0, 255.0) as u8)
        .collect();
    GrayImage::from_vec(w, h, w, px).map_err(|e| format!("{}: {e}", path.display()))
}

fn klt(dir: &Path) -> Result<(), String> {
    let csv_path = dir.join("pairs.csv");
    let csv =
        std::fs::read_to_string(&csv_path).map_err(|e| format!("{}: {e}", csv_path.display()))?;
    let mut keys: Vec<(usize, u64, u64)> = Vec::new();
    for line in csv.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() < 3 {
            continue;
        }
        let k = (
            f[0].parse().map_err(|_| "bad camera")?,
            f[1].parse().map_err(|_| "bad frame")?,
            f[2].parse().map_err(|_| "bad frame")?,
        );
        if keys.last() != Some(&k) {
            keys.push(k);
        }
    }
    let opts = bench_klt_options();
    let mut klt = Klt::new(opts).map_err(|e| e.to_string())?;
    let (mut total, mut tracked, mut n) = (0.0, 0, 0);
    for (cam, a, b) in keys {
        let ia = load(&dir.join(format!("cam{cam}/{a:06}.png")))?;
        let ib = load(&dir.join(format!("cam{cam}/{b:06}.png")))?;
        let (w, h) = (ia.width(), ia.height());
        let mut det =
            CornerDetector::new(w, h, bench_corner_options()).map_err(|e| e.to_string())?;
        let pts: Vec<[f32; 2]> = det
            .detect(ia.view(), &[], 300)
            .map_err(|e| e.to_string())?
            .iter()
            .map(|c| c.pos)
            .collect();
        let mut prev = opts.pyramid(w, h).map_err(|e| e.to_string())?;
        let mut curr = opts.pyramid(w, h).map_err(|e| e.to_string())?;
        prev.build(ia.view()).map_err(|e| e.to_string())?;
        let mut out = vec![KltResult::default(); pts.len()];
        let t0 = Instant::now();
        curr.build(ib.view()).map_err(|e| e.to_string())?;
        klt.track(&prev, &curr, &pts, None, &mut out)
            .map_err(|e| e.to_string())?;
        total += t0.elapsed().as_secs_f64() * 1e3;
        tracked += out
            .iter()
            .filter(|r| r.status == TrackStatus::Tracked)
            .count();
        n += 1;
    }
    println!(
        "klt: {n} image pairs, {:.3} ms per image (mean), {tracked} tracked",
        total / n.max(1) as f64
    );
    Ok(())
}

fn render(frames: u64) {
    let r: Renderer = builtin_renderer(1);
    let single = Renderer::new(
        r.rig(),
        r.scene().clone(),
        spherevo::sim::render::RenderOptions {
            threads: 1,
            ..*r.options()
        },
    );
    let flight = Flight::builtin(1);
    let mut out = single.new_buffers();
    let t0 = Instant::now();
    for i in 0..frames {
        single.render_frame_set(&flight, i * 7, BUILTIN_FPS, &mut out);
    }
    println!(
        "render: {frames} frame sets, {:.1} ms each (1 thread)",
        t0.elapsed().as_secs_f64() * 1e3 / frames.max(1) as f64
    );
}
