//! Drift of the frame-to-frame tracks along their life on the built-in flight:
//! each feature's wall point is fixed where it was detected, and its tracked
//! pixel is compared with the true projection of that point at every later
//! frame. Prints the error (median norm, mean vector) per track age.
//!
//! `cargo run --release --example track_drift -- [FRAMES] [SEED]`

use std::collections::HashMap;

use nalgebra::{Vector2, Vector3};
use spherevo::pipeline::PipelineOptions;
use spherevo::sim::flight::Flight;
use spherevo::sim::render::builtin_renderer;
use spherevo::track::{GrayImage, TrackStatus, Tracker};

fn main() {
    let mut args = std::env::args().skip(1);
    let frames: usize = args.next().map_or(150, |s| s.parse().expect("FRAMES"));
    let seed: u64 = args.next().map_or(0, |s| s.parse().expect("SEED"));
    let renderer = builtin_renderer(seed);
    let flight = Flight::builtin(seed);
    let sets = renderer.render_flight(&flight, frames, 30.0);
    let opts = PipelineOptions::default().tracker.tracker_options();
    // errors[age] = list of (dx, dy)
    let mut errors: Vec<Vec<[f64; 2]>> = vec![Vec::new(); frames];
    for cam in 0..renderer.camera_count() {
        let (w, h) = renderer.image_size(cam).unwrap();
        let mut tracker = Tracker::new(w, h, opts).unwrap();
        let mut anchor: HashMap<u64, (Vector3<f64>, usize)> = HashMap::new();
        for (f, set) in sets.iter().enumerate() {
            let img = GrayImage::from_vec(w, h, w, set.images[cam].clone()).unwrap();
            let results = tracker.process(img.view()).unwrap().to_vec();
            for r in &results {
                if r.status != TrackStatus::Tracked {
                    continue;
                }
                let Some(&(x_w, f0)) = anchor.get(&r.id) else {
                    continue;
                };
                if let Some(px) = renderer.project_world(cam, &set.t_world_rig, &x_w) {
                    let age = f - f0;
                    errors[age].push([r.curr[0] as f64 - px[0], r.curr[1] as f64 - px[1]]);
                }
            }
            for feat in tracker.features() {
                if feat.age == 0 && !anchor.contains_key(&feat.id) {
                    let p = Vector2::new(feat.pos[0] as f64, feat.pos[1] as f64);
                    if let Some(hit) = renderer.hit(cam, &p, &set.t_world_rig) {
                        anchor.insert(feat.id, (hit.point_world, f));
                    }
                }
            }
        }
    }
    println!("age  n  median|e|  mean_dx  mean_dy");
    for (age, e) in errors.iter().enumerate() {
        if e.len() < 20 || !(age <= 10 || age % 10 == 0) {
            continue;
        }
        let mut n: Vec<f64> = e.iter().map(|v| v[0].hypot(v[1])).collect();
        n.sort_by(f64::total_cmp);
        let mx = e.iter().map(|v| v[0]).sum::<f64>() / e.len() as f64;
        let my = e.iter().map(|v| v[1]).sum::<f64>() / e.len() as f64;
        println!(
            "{age:3} {:5} {:.4} {mx:+.4} {my:+.4}",
            e.len(),
            n[n.len() / 2]
        );
    }
}
