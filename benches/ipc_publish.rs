//! Criterion bench of the iceoryx2 publish path: loan a sample, write the
//! pose into it in place, send it to one connected subscriber
//! ([`IpcSink::send`]).
//!
//! Before the criterion group, the bench times `SAMPLES` single publishes
//! with `Instant` and prints their median and 99th percentile (criterion
//! reports means and medians of batches, not tails).

use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{Isometry3, Vector3};
use spherevo::pipeline::{PoseEstimate, PoseStatus};
use spherevo::publish::{IpcConfig, IpcSink, IpcSubscriber};

const SAMPLES: usize = 20_000;

fn pose(k: u64) -> PoseEstimate {
    PoseEstimate {
        sequence: k,
        timestamp_ns: k * 33_333_333,
        t_world_rig: Isometry3::new(
            Vector3::new(0.1, 0.2, k as f64 * 0.01),
            Vector3::new(0.0, 0.01, 0.0),
        ),
        status: PoseStatus::OK,
        inliers: 300,
        cameras_used: 3,
        reset_counter: 0,
        covariance: [1e-4; 21],
    }
}

fn bench(c: &mut Criterion) {
    let cfg = IpcConfig {
        service: format!("spherevo/bench/{}", std::process::id()),
        ..IpcConfig::default()
    };
    let mut sink = match IpcSink::open(&cfg) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("ipc_publish: cannot open the service: {e}");
            return;
        }
    };
    let sub = match IpcSubscriber::open(&cfg.service, 16) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("ipc_publish: cannot subscribe: {e}");
            return;
        }
    };
    let mut times_ns = Vec::with_capacity(SAMPLES);
    let mut k = 0u64;
    for _ in 0..SAMPLES {
        let p = pose(k);
        k += 1;
        let t0 = Instant::now();
        let sent = sink.send(&p);
        times_ns.push(t0.elapsed().as_nanos() as u64);
        if sent.is_err() {
            eprintln!("ipc_publish: send failed");
            return;
        }
        // Keep the subscriber's queue short, as a live reader would.
        while let Ok(Some(_)) = sub.try_receive() {}
    }
    times_ns.sort_unstable();
    let q = |f: f64| times_ns[((times_ns.len() - 1) as f64 * f).round() as usize];
    println!(
        "ipc_publish: loan+write+send over {SAMPLES} publishes: median {:.2} us, p99 {:.2} us, max {:.2} us",
        q(0.5) as f64 * 1e-3,
        q(0.99) as f64 * 1e-3,
        *times_ns.last().unwrap_or(&0) as f64 * 1e-3
    );

    c.bench_function("ipc_publish_loan_write_send", |b| {
        b.iter(|| {
            let p = pose(k);
            k += 1;
            let r = sink.send(&p);
            while let Ok(Some(_)) = sub.try_receive() {}
            r.is_ok()
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
