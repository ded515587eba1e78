//! The MAVLink publisher over UDP for real: bytes parsed back by the
//! `mavlink` crate and by pymavlink (scripts/mavlink_check.py), TIMESYNC
//! against a Python "autopilot".

use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use mavlink::ardupilotmega::{MavMessage, MavType};
use mavlink::peek_reader::PeekReader;
use nalgebra::{Isometry3, Vector3};
use spherevo::pipeline::{PoseEstimate, PoseSink, PoseStatus, TumWriter};
use spherevo::publish::mavlink::vision_position_estimate;
use spherevo::publish::{MavlinkSink, MountFrames, PublishConfig};
use spherevo::stream::monotonic_ns;

fn pose(k: u64, t0_ns: u64) -> PoseEstimate {
    let mut cov = [0.0; 21];
    for (n, i) in [0usize, 6, 11, 15, 18, 20].iter().enumerate() {
        cov[*i] = 1e-4 * (n as f64 + 1.0);
    }
    cov[1] = 2e-5;
    PoseEstimate {
        sequence: k,
        timestamp_ns: t0_ns + k * 33_333_333,
        t_world_rig: Isometry3::new(
            Vector3::new(0.02 * k as f64, 0.001 * k as f64, 0.1 * k as f64),
            Vector3::new(0.0, 0.01 * k as f64, 0.0),
        ),
        status: PoseStatus::OK,
        inliers: 250,
        cameras_used: 3,
        reset_counter: 1,
        covariance: cov,
    }
}

fn free_udp_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn temp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("spherevo-mav-{}-{name}", std::process::id()))
}

#[test]
fn bytes_parse_back_with_the_mavlink_crate() {
    let rx = UdpSocket::bind("127.0.0.1:0").unwrap();
    rx.set_read_timeout(Some(Duration::from_millis(500)))
        .unwrap();
    let url = format!("udpout:{}", rx.local_addr().unwrap());
    let cfg = PublishConfig::default().mavlink;
    let mut sink = MavlinkSink::open(&cfg, &url).unwrap();
    let t0 = monotonic_ns();
    let poses: Vec<_> = (0..20).map(|k| pose(k, t0)).collect();
    for p in &poses {
        sink.publish(p).unwrap();
    }
    sink.finish().unwrap();
    let frames = MountFrames::from_config(&cfg).unwrap();
    let mut vpe = Vec::new();
    let mut heartbeats = 0;
    let mut buf = [0u8; 512];
    let deadline = Instant::now() + Duration::from_secs(3);
    while vpe.len() < 20 && Instant::now() < deadline {
        let Ok(n) = rx.recv(&mut buf) else { continue };
        let mut r = PeekReader::new(&buf[..n]);
        let (h, m) = mavlink::read_v2_msg::<MavMessage, _>(&mut r).unwrap();
        assert_eq!((h.system_id, h.component_id), (1, 197));
        match m {
            MavMessage::VISION_POSITION_ESTIMATE(d) => vpe.push(d),
            MavMessage::HEARTBEAT(d) => {
                assert_eq!(d.mavtype, MavType::MAV_TYPE_ONBOARD_CONTROLLER);
                heartbeats += 1;
            }
            _ => {}
        }
    }
    assert_eq!(vpe.len(), 20);
    assert_eq!(heartbeats, 1, "one heartbeat per second while healthy");
    for (d, p) in vpe.iter().zip(&poses) {
        let (want, _) = vision_position_estimate(&frames, p, p.timestamp_ns / 1000);
        assert_eq!(*d, want);
        // The extension fields survived: covariance and reset_counter.
        assert_eq!(d.reset_counter, 1);
        assert!(d.covariance[0] > 0.0 && d.covariance.iter().all(|v| v.is_finite()));
    }
    // North is the rig's forward axis.
    assert!((vpe[10].x - 1.0).abs() < 1e-5, "{:?}", vpe[10]);
}

fn spawn_check(args: &[&str]) -> Child {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/mavlink_check.py");
    Command::new("python3")
        .arg(script)
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3 runs (CI installs pymavlink)")
}

fn wait_ready(path: &Path) {
    let t0 = Instant::now();
    while !path.exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "mavlink_check.py never got ready"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn summary(child: Child) -> serde_json::Value {
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let last = stdout.lines().last().unwrap_or_default().to_string();
    serde_json::from_str(&last)
        .unwrap_or_else(|e| panic!("{e}: {stdout}\n{}", String::from_utf8_lossy(&out.stderr)))
}

#[test]
fn pymavlink_reads_every_pose_over_udp() {
    let port = free_udp_port();
    let ready = temp("udp-ready");
    let tum = temp("udp.tum");
    let _ = std::fs::remove_file(&ready);
    let t0 = monotonic_ns();
    let poses: Vec<_> = (0..60).map(|k| pose(k, t0)).collect();
    let mut w = TumWriter::new(std::fs::File::create(&tum).unwrap());
    for p in &poses {
        w.write(p.timestamp_ns, &p.t_world_rig).unwrap();
    }
    drop(w);
    let child = spawn_check(&[
        &format!("udpin:127.0.0.1:{port}"),
        "--count",
        "60",
        "--timeout",
        "15",
        "--json",
        "--ready",
        ready.to_str().unwrap(),
        "--tum",
        tum.to_str().unwrap(),
        "--min-count",
        "60",
    ]);
    wait_ready(&ready);
    let mut cfg = PublishConfig::default().mavlink;
    cfg.heartbeat_hz = 50.0; // several heartbeats in a short test
    let mut sink = MavlinkSink::open(&cfg, &format!("udpout:127.0.0.1:{port}")).unwrap();
    for p in &poses {
        sink.publish(p).unwrap();
        std::thread::sleep(Duration::from_millis(2));
    }
    sink.finish().unwrap();
    let s = summary(child);
    assert_eq!(s["vision_position_estimate"], 60, "{s}");
    assert_eq!(s["nan_messages"], 0, "{s}");
    assert_eq!(s["covariance_missing"], 0, "{s}");
    assert!(s["heartbeat_type18_comp197"].as_u64().unwrap() >= 1, "{s}");
    assert_eq!(s["heartbeat_other"], 0, "{s}");
    assert_eq!(s["tum_matched"], 60, "{s}");
    assert_eq!(s["usec_increasing"], true, "{s}");
    assert_eq!(s["ok"], true, "{s}");
    let _ = std::fs::remove_file(&tum);
    let _ = std::fs::remove_file(&ready);
}

#[test]
fn timesync_converges_against_a_python_autopilot() {
    let port = free_udp_port();
    let ready = temp("ts-ready");
    let _ = std::fs::remove_file(&ready);
    let child = spawn_check(&[
        &format!("udpin:127.0.0.1:{port}"),
        "--timesync-offset-ms",
        "5000",
        "--timeout",
        "15",
        "--idle",
        "0.5",
        "--json",
        "--ready",
        ready.to_str().unwrap(),
    ]);
    wait_ready(&ready);
    let mut cfg = PublishConfig::default().mavlink;
    cfg.timesync_interval_s = 0.01;
    let mut sink = MavlinkSink::open(&cfg, &format!("udpout:127.0.0.1:{port}")).unwrap();
    let t0 = Instant::now();
    let mut k = 0;
    while !sink
        .timesync()
        .converged
        .load(std::sync::atomic::Ordering::Relaxed)
    {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "TIMESYNC never converged"
        );
        sink.publish(&pose(k, monotonic_ns())).unwrap();
        k += 1;
        std::thread::sleep(Duration::from_millis(5));
    }
    let offset = sink
        .timesync()
        .offset_ns
        .load(std::sync::atomic::Ordering::Relaxed);
    assert!(
        (offset - 5_000_000_000).abs() < 5_000_000,
        "offset {offset} ns"
    );
    let ts = monotonic_ns();
    let usec = sink.usec(ts);
    assert!((usec as i64 - (ts / 1000) as i64 - 5_000_000).abs() < 5_000);
    sink.finish().unwrap();
    drop(sink);
    let s = summary(child);
    assert!(s["timesync_answered"].as_u64().unwrap() >= 5, "{s}");
}
