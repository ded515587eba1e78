//! Times the renderer alone on the built-in flight: the setup (procedural
//! textures, per-camera ray tables) and the rendering of `N` frame sets
//! (default 300, the built-in flight) with the default options, on all
//! cores and on one.
//!
//! `cargo run --release --example render_time [N]`

use std::time::Instant;

use spherevo::config::Rig;
use spherevo::sim::flight::Flight;
use spherevo::sim::hallway::Hallway;
use spherevo::sim::render::{RenderOptions, Renderer, Scene, BUILTIN_FPS, BUILTIN_FRAMES};

fn main() {
    let n: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(BUILTIN_FRAMES as u64);
    let t0 = Instant::now();
    let scene = Scene::procedural(&Hallway::default(), 0);
    let t_tex = t0.elapsed().as_secs_f64();
    let flight = Flight::builtin(0);
    let variants: Vec<(&str, RenderOptions)> = {
        let d = RenderOptions::default();
        let mut v = vec![
            ("default", d),
            ("1 thread", RenderOptions { threads: 1, ..d }),
        ];
        if std::env::var_os("RENDER_TIME_VARIANTS").is_some() {
            v.push((
                "aniso 1, 1 thread",
                RenderOptions {
                    threads: 1,
                    max_anisotropy: 1,
                    ..d
                },
            ));
            v.push((
                "aniso 2, 1 thread",
                RenderOptions {
                    threads: 1,
                    max_anisotropy: 2,
                    ..d
                },
            ));
            v.push((
                "no noise, 1 thread",
                RenderOptions {
                    threads: 1,
                    noise_sigma: 0.0,
                    ..d
                },
            ));
        }
        v
    };
    for (name, opts) in variants {
        let t1 = Instant::now();
        let r = Renderer::new(&Rig::builtin_uav(), scene.clone(), opts);
        let t_rays = t1.elapsed().as_secs_f64();
        let mut out = r.new_buffers();
        let t2 = Instant::now();
        for i in 0..n {
            r.render_frame_set(&flight, i, BUILTIN_FPS, &mut out);
        }
        let t = t2.elapsed().as_secs_f64();
        println!(
            "{name}: textures {t_tex:.2} s, rays {t_rays:.2} s, {n} frame sets in {t:.2} s ({:.1} ms each, {:.1} ns per pixel)",
            t * 1e3 / n as f64,
            t * 1e9 / (n as f64 * 3.0 * 640.0 * 480.0)
        );
    }
}
