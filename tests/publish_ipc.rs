//! The iceoryx2 publisher for real: publisher and subscriber in this process,
//! the pipeline driving it, and the Python subscriber (iceoryx2's own
//! bindings) in a child process.

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Vector3};
use spherevo::config::{Config, Rig, RigConfig};
use spherevo::pipeline::{run_offline, PoseEstimate, PoseSink, PoseStatus, TumWriter, VecSink};
use spherevo::publish::{IpcConfig, IpcSink, IpcSubscriber, RigPose};
use spherevo::sim::sources::RotatingSky;

fn unique_service(tag: &str) -> IpcConfig {
    IpcConfig {
        service: format!("spherevo/test/{tag}/{}", std::process::id()),
        subscriber_buffer: 64,
        ..IpcConfig::default()
    }
}

fn pose(k: u64) -> PoseEstimate {
    let mut cov = [0.0; 21];
    for (i, c) in cov.iter_mut().enumerate() {
        *c = 1e-4 * (i as f64 + 1.0) + k as f64 * 1e-6;
    }
    PoseEstimate {
        sequence: k,
        timestamp_ns: 1_000_000_000 + k * 33_333_333,
        t_world_rig: Isometry3::new(
            Vector3::new(0.01 * k as f64, -0.002 * k as f64, 0.05 * k as f64),
            Vector3::new(0.0, 0.003 * k as f64, 0.001),
        ),
        status: if k.is_multiple_of(7) {
            PoseStatus::OK | PoseStatus::SCALE_UNOBSERVED
        } else {
            PoseStatus::OK
        },
        inliers: 200 + k as u32,
        cameras_used: 3,
        reset_counter: (k / 20) as u32,
        covariance: cov,
    }
}

#[test]
fn round_trip_in_process_equal_values_in_order() {
    let cfg = unique_service("roundtrip");
    let mut sink = IpcSink::open(&cfg).unwrap();
    let sub = IpcSubscriber::open(&cfg.service, 64).unwrap();
    let mut got = Vec::new();
    for k in 0..50 {
        let reached = sink.send(&pose(k)).unwrap();
        assert_eq!(reached, 1, "one subscriber connected");
        while let Some(p) = sub.try_receive().unwrap() {
            got.push(p);
        }
    }
    assert_eq!(got.len(), 50);
    for (k, p) in got.iter().enumerate() {
        assert_eq!(*p, RigPose::from_estimate(&pose(k as u64)), "pose {k}");
    }
}

#[test]
fn survives_subscribers_coming_and_going() {
    let cfg = unique_service("churn");
    let mut sink = IpcSink::open(&cfg).unwrap();
    // No subscriber: publishing is fine.
    for k in 0..5 {
        assert_eq!(sink.send(&pose(k)).unwrap(), 0);
    }
    {
        let a = IpcSubscriber::open(&cfg.service, 8).unwrap();
        // history = 1: the last pose is delivered on connect.
        sink.send(&pose(5)).unwrap();
        let first = a
            .receive_timeout(Duration::from_millis(500))
            .unwrap()
            .unwrap();
        assert!(
            first.sequence == 4 || first.sequence == 5,
            "{}",
            first.sequence
        );
        // A subscriber that does not read loses its oldest samples, the
        // publisher never blocks.
        for k in 6..200 {
            sink.send(&pose(k)).unwrap();
        }
        let mut last = 0;
        while let Some(p) = a.try_receive().unwrap() {
            assert!(p.sequence > last || last == 0);
            last = p.sequence;
        }
        assert_eq!(last, 199);
    } // a goes away
    for k in 200..210 {
        sink.send(&pose(k)).unwrap();
    }
    let b = IpcSubscriber::open(&cfg.service, 8).unwrap();
    sink.send(&pose(210)).unwrap();
    let mut seqs = Vec::new();
    while let Some(p) = b.try_receive().unwrap() {
        seqs.push(p.sequence);
    }
    assert_eq!(seqs.last(), Some(&210), "{seqs:?}");
    assert_eq!(sink.published(), 211);
}

/// The built-in rig at half resolution (fast image tests).
fn small_config() -> Config {
    let mut rig = RigConfig::builtin_uav();
    for c in &mut rig.cameras {
        c.width /= 2;
        c.height /= 2;
        c.fx *= 0.5;
        c.fy *= 0.5;
        c.cx = (c.cx + 0.5) * 0.5 - 0.5;
        c.cy = (c.cy + 0.5) * 0.5 - 0.5;
    }
    Config::with_rig(rig)
}

#[test]
fn pipeline_drives_the_publisher() {
    let mut cfg = small_config();
    cfg.publish.ipc = unique_service("pipeline");
    let rig = Rig::from_cameras(&cfg.cameras);
    let source = RotatingSky::new(&rig, Vector3::new(0.0, 0.2, 0.05), 30, 3);
    let mut sinks = spherevo::publish::sinks(&cfg.publish, None, true).unwrap();
    let sub = IpcSubscriber::open(&cfg.publish.ipc.service, 64).unwrap();
    assert_eq!(sinks.len(), 1);
    let mut poses = VecSink::default();
    let receiver = std::thread::spawn(move || {
        let mut got = Vec::new();
        while let Ok(Some(p)) = sub.receive_timeout(Duration::from_secs(3)) {
            got.push(p);
            if got.len() == 30 {
                break;
            }
        }
        got
    });
    {
        let ipc: &mut (dyn PoseSink + Send) = sinks[0].as_mut();
        let all: &mut [&mut (dyn PoseSink + Send)] = &mut [ipc, &mut poses];
        let report = run_offline(&cfg, &rig, source, all).unwrap();
        assert_eq!(report.published, 30);
    }
    let got = receiver.join().unwrap();
    assert_eq!(got.len(), 30);
    for (p, e) in got.iter().zip(&poses.poses) {
        assert_eq!(*p, RigPose::from_estimate(e));
    }
}

fn temp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("spherevo-ipc-{}-{name}", std::process::id()))
}

#[test]
fn python_subscriber_receives_every_pose() {
    let cfg = unique_service("python");
    let mut sink = IpcSink::open(&cfg).unwrap();
    let ready = temp("ready");
    let tum = temp("py.tum");
    let _ = std::fs::remove_file(&ready);
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/pose_subscriber.py");
    let child = Command::new("python3")
        .arg(script)
        .args([
            "--service",
            &cfg.service,
            "--count",
            "100",
            "--timeout",
            "20",
            "--quiet",
            "--json",
        ])
        .arg("--ready")
        .arg(&ready)
        .arg("--tum")
        .arg(&tum)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3 runs (CI installs iceoryx2 for it)");
    let t0 = Instant::now();
    while !ready.exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the Python subscriber never got ready"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    // The subscriber is created before `ready`; give it a moment to be seen.
    std::thread::sleep(Duration::from_millis(50));
    let mut expected = Vec::new();
    for k in 0..100 {
        let p = pose(k);
        sink.send(&p).unwrap();
        expected.push(p);
        std::thread::sleep(Duration::from_millis(1));
    }
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(summary["received"], 100, "{summary}");
    assert_eq!(summary["in_order"], true);
    assert_eq!(summary["missing"], 0);
    assert_eq!(summary["non_finite"], 0);
    // Values: the TUM lines the subscriber wrote are the ones spherevo writes.
    let mut w = TumWriter::new(Vec::new());
    for p in &expected {
        w.write(p.timestamp_ns, &p.t_world_rig).unwrap();
    }
    let ours = String::from_utf8(w.into_inner()).unwrap();
    let theirs = std::fs::read_to_string(&tum).unwrap();
    let (ours, theirs): (Vec<&str>, Vec<&str>) = (ours.lines().collect(), theirs.lines().collect());
    assert_eq!(ours.len(), theirs.len());
    for (a, b) in ours.iter().zip(&theirs) {
        let pa: Vec<f64> = a.split_whitespace().map(|v| v.parse().unwrap()).collect();
        let pb: Vec<f64> = b.split_whitespace().map(|v| v.parse().unwrap()).collect();
        // Same position; the quaternion may differ in sign only.
        for i in 0..4 {
            assert!((pa[i] - pb[i]).abs() < 1e-8, "{a} vs {b}");
        }
        let dot: f64 = (4..8).map(|i| pa[i] * pb[i]).sum();
        assert!(dot.abs() > 1.0 - 1e-8, "{a} vs {b}");
    }
    let _ = std::fs::remove_file(&ready);
    let _ = std::fs::remove_file(&tum);
}
