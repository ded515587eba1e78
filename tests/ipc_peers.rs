//! The iceoryx2 publisher among peers it does not control: a Python
//! subscriber that created the service first with iceoryx2's default
//! settings, a subscriber killed by SIGKILL mid-run, and services that
//! cannot be opened (another payload type under the name, the publisher
//! slots taken). In every case `spherevo replay --realtime --ipc --mavlink`
//! exits 0 with every pose on MAVLink, and the iceoryx2 sink is degraded,
//! never failed (the health line says `ipc`).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use nalgebra::Isometry3;
use spherevo::config::BUILTIN_UAV_RIG;
use spherevo::pipeline::{PoseEstimate, PoseSink, PoseStatus};
use spherevo::publish::ipc::{IpcService, RETRY_INTERVAL};
use spherevo::publish::{IpcConfig, IpcSink, IpcState, IpcSubscriber};
use spherevo::service::Health;

fn spherevo() -> Command {
    Command::new(env!("CARGO_BIN_EXE_spherevo"))
}

fn unique_service(tag: &str) -> String {
    format!("spherevo/test/peers/{tag}/{}", std::process::id())
}

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("spherevo-peers-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The built-in rig with `[publish.ipc] service = service`.
fn config_file(dir: &Path, service: &str) -> PathBuf {
    let p = dir.join("spherevo.toml");
    std::fs::write(
        &p,
        format!("{BUILTIN_UAV_RIG}\n[publish.ipc]\nservice = \"{service}\"\n"),
    )
    .unwrap();
    p
}

fn python(script: &Path, args: &[&str]) -> Child {
    Command::new("python3")
        .arg(script)
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3 runs (scripts/test installs pymavlink and iceoryx2)")
}

fn peer(args: &[&str]) -> Child {
    python(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/ipc_peer.py"),
        args,
    )
}

/// pymavlink reading `udpin:127.0.0.1:port` until `frames` poses or idle.
fn mavlink_reader(port: u16, frames: &str, ready: &Path) -> Child {
    python(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/mavlink_check.py"),
        &[
            &format!("udpin:127.0.0.1:{port}"),
            "--count",
            frames,
            "--timeout",
            "90",
            "--idle",
            "3",
            "--json",
            "--ready",
            ready.to_str().unwrap(),
        ],
    )
}

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn wait_for(p: &Path, child: &mut Child) {
    let t0 = Instant::now();
    while !p.exists() {
        if let Ok(Some(status)) = child.try_wait() {
            let mut err = String::new();
            if let Some(mut e) = child.stderr.take() {
                let _ = std::io::Read::read_to_string(&mut e, &mut err);
            }
            panic!("{} never appeared: exited {status}: {err}", p.display());
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "{} never appeared",
            p.display()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn last_json(out: &Output) -> serde_json::Value {
    let stdout = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(stdout.lines().last().unwrap_or_default())
        .unwrap_or_else(|e| panic!("{e}: {stdout}\n{}", String::from_utf8_lossy(&out.stderr)))
}

/// `spherevo replay --realtime --ipc --mavlink udpout --json` with the
/// service of `config`.
fn replay(frames: &str, config: &Path, port: u16) -> Command {
    let mut c = spherevo();
    c.args([
        "replay",
        "--frames",
        frames,
        "--realtime",
        "--ipc",
        "--json",
    ])
    .arg("--config")
    .arg(config)
    .arg("--tum")
    .arg(tum_of(config))
    .args(["--mavlink", &format!("udpout:127.0.0.1:{port}")])
    .env("RUST_LOG", "info")
    .stdout(Stdio::piped())
    .stderr(Stdio::piped());
    c
}

/// The replay's TUM output next to `config`.
fn tum_of(config: &Path) -> PathBuf {
    config.with_extension("tum")
}

/// Poses sent to the autopilot as positions: one per pose once the metric
/// scale is known, which are the TUM file's (README "Scale").
fn metric_poses(config: &Path) -> u64 {
    std::fs::read_to_string(tum_of(config))
        .unwrap()
        .lines()
        .count() as u64
}

/// One VISION_POSITION_ESTIMATE per pose with a known metric scale (of the
/// `n` published), as pymavlink counted them in `mavs`.
fn assert_every_metric_pose_reached_mavlink(config: &Path, n: u64, mavs: &serde_json::Value) {
    let metric = metric_poses(config);
    assert!(metric > 0 && metric <= n, "{metric} of {n}");
    assert_eq!(
        mavs["vision_position_estimate"].as_u64(),
        Some(metric),
        "{mavs}"
    );
}

/// Poses the replay published: frame sets read less those dropped (its
/// JSON report, last line of stdout).
fn published(out: &Output) -> u64 {
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "exit {:?}\n{stdout}\n{stderr}",
        out.status
    );
    let report = last_json(out);
    let n = report["frames"]
        .as_u64()
        .unwrap_or_else(|| panic!("{report}"));
    n - report["dropped"]
        .as_u64()
        .unwrap_or_else(|| panic!("{report}"))
}

#[test]
fn subscriber_first_with_iceoryx2_defaults() {
    let dir = temp_dir("first");
    let service = unique_service("first");
    let config = config_file(&dir, &service);
    let port = free_udp_port();
    let (ipc_ready, mav_ready) = (dir.join("ipc-ready"), dir.join("mav-ready"));
    let frames = "45";
    let mut sub = peer(&[
        "--service",
        &service,
        "--ready",
        ipc_ready.to_str().unwrap(),
        "--idle",
        "3",
        "--timeout",
        "90",
        "--json",
    ]);
    wait_for(&ipc_ready, &mut sub);
    let mut mav = mavlink_reader(port, frames, &mav_ready);
    wait_for(&mav_ready, &mut mav);
    let out = replay(frames, &config, port).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    let n = published(&out);
    println!("{stderr}");
    assert!(n > 0);
    // The log names the settings that were taken: iceoryx2's defaults.
    assert!(
        stderr.contains(
            "opened with the existing ones: history 0, subscriber_buffer 2, \
             max_subscribers 8, max_publishers 2"
        ),
        "{stderr}"
    );
    assert!(
        stderr.contains("ipc=\"ok\"") || stderr.contains("ipc=ok"),
        "{stderr}"
    );
    assert!(!stderr.contains("ipc=\"degraded\""), "{stderr}");
    assert!(!stderr.contains("publisher degraded"), "{stderr}");
    let mavs = last_json(&mav.wait_with_output().unwrap());
    let ipc = last_json(&sub.wait_with_output().unwrap());
    println!("ipc: {ipc}\nmavlink: {mavs}");
    assert_every_metric_pose_reached_mavlink(&config, n, &mavs);
    assert_eq!(mavs["nan_messages"], 0, "{mavs}");
    // A subscriber buffer of 2 may lose poses if Python falls behind, but
    // it receives from the publisher it let in.
    let received = ipc["received"].as_u64().unwrap();
    assert!(received > 0 && received <= n, "{ipc} of {n}");
    assert_eq!(ipc["in_order"], true, "{ipc}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn killed_subscriber_stops_nothing() {
    let dir = temp_dir("killed");
    let service = unique_service("killed");
    let config = config_file(&dir, &service);
    let port = free_udp_port();
    let (a_ready, a_got, b_ready) = (dir.join("a-ready"), dir.join("a-got"), dir.join("b-ready"));
    let mav_ready = dir.join("mav-ready");
    let frames = "150";
    let mut a = peer(&[
        "--service",
        &service,
        "--ready",
        a_ready.to_str().unwrap(),
        "--got",
        a_got.to_str().unwrap(),
        "--timeout",
        "90",
    ]);
    wait_for(&a_ready, &mut a);
    let mut mav = mavlink_reader(port, frames, &mav_ready);
    wait_for(&mav_ready, &mut mav);
    let mut run = replay(frames, &config, port).spawn().unwrap();
    // A receives, then dies without a word mid-run.
    wait_for(&a_got, &mut a);
    a.kill().unwrap(); // SIGKILL
    let _ = a.wait();
    assert!(
        run.try_wait().unwrap().is_none(),
        "the replay ended before the subscriber was killed; more frames needed"
    );
    // A new subscriber afterwards still receives.
    let mut b = peer(&[
        "--service",
        &service,
        "--ready",
        b_ready.to_str().unwrap(),
        "--idle",
        "2",
        "--timeout",
        "90",
        "--json",
    ]);
    wait_for(&b_ready, &mut b);
    let out = run.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    let n = published(&out);
    println!("{stderr}");
    let ipc = last_json(&b.wait_with_output().unwrap());
    let mavs = last_json(&mav.wait_with_output().unwrap());
    println!("new subscriber: {ipc}\nmavlink: {mavs}");
    assert_every_metric_pose_reached_mavlink(&config, n, &mavs);
    assert!(ipc["received"].as_u64().unwrap() > 0, "{ipc}");
    assert_eq!(ipc["in_order"], true, "{ipc}");
    assert!(!stderr.contains("ipc=\"degraded\""), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

fn pose(k: u64) -> PoseEstimate {
    PoseEstimate {
        sequence: k,
        timestamp_ns: 1_000_000_000 + k * 33_333_333,
        t_world_rig: Isometry3::identity(),
        status: PoseStatus::OK,
        inliers: 100,
        cameras_used: 3,
        reset_counter: 0,
        covariance: [1e-4; 21],
    }
}

fn node() -> Node<IpcService> {
    NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<IpcService>()
        .unwrap()
}

/// Publishes (through `PoseSink`, which must not fail) until the sink is
/// open again or `timeout` passes.
fn publish_until_ok(sink: &mut IpcSink, from: u64, timeout: Duration) -> u64 {
    let t0 = Instant::now();
    let mut k = from;
    while sink.state() != IpcState::Ok && t0.elapsed() < timeout {
        sink.publish(&pose(k))
            .expect("the iceoryx2 sink never fails");
        k += 1;
        std::thread::sleep(Duration::from_millis(20));
    }
    k
}

#[test]
fn wrong_payload_type_degrades_then_recovers() {
    let cfg = IpcConfig {
        service: unique_service("wrongtype"),
        ..IpcConfig::default()
    };
    let other = node();
    let name: ServiceName = cfg.service.as_str().try_into().unwrap();
    let wrong = other
        .service_builder(&name)
        .publish_subscribe::<u64>()
        .create()
        .unwrap();
    // The strict open names the service and why.
    let e = IpcSink::open(&cfg).unwrap_err().to_string();
    assert!(
        e.contains(&cfg.service) && e.contains("IncompatibleTypes"),
        "{e}"
    );
    let mut sink = IpcSink::open_or_degraded(&cfg).unwrap();
    assert_eq!(sink.state(), IpcState::Degraded);
    let mut health = Health::new(Duration::from_secs(1), None);
    health.watch_ipc(sink.status());
    for k in 0..5 {
        sink.publish(&pose(k))
            .expect("a degraded sink does not fail");
    }
    let e = sink.send(&pose(5)).unwrap_err().to_string();
    assert!(e.contains(&cfg.service) && e.contains("degraded"), "{e}");
    assert_eq!((sink.published(), sink.dropped()), (0, 6));
    // A due attempt (still failing) costs the publishing path one open
    // attempt, once per RETRY_INTERVAL; between attempts a clock check.
    std::thread::sleep(RETRY_INTERVAL + Duration::from_millis(20));
    let t0 = Instant::now();
    sink.publish(&pose(6)).unwrap();
    let attempt = t0.elapsed();
    let t0 = Instant::now();
    sink.publish(&pose(7)).unwrap();
    let between = t0.elapsed();
    println!("degraded publish: {attempt:?} with a due attempt, {between:?} between attempts");
    assert!(attempt < Duration::from_millis(250), "{attempt:?}");
    assert!(between < Duration::from_millis(1), "{between:?}");
    assert_eq!((sink.state(), sink.dropped()), (IpcState::Degraded, 8));
    let line = health.take(Instant::now());
    assert_eq!(line.ipc, IpcState::Degraded);
    assert!(line.status_text().contains("ipc degraded"), "{line:?}");
    // The other payload type goes away: the next due attempt opens it.
    drop(wrong);
    drop(other);
    let k = publish_until_ok(&mut sink, 8, RETRY_INTERVAL * 5);
    assert_eq!(sink.state(), IpcState::Ok, "{sink:?}");
    let sub = IpcSubscriber::open(&cfg.service, 16).unwrap();
    assert_eq!(sink.send(&pose(k)).unwrap(), 1);
    // History 1: the pose before `k` arrives first, on connect.
    let mut last = None;
    while let Some(p) = sub.receive_timeout(Duration::from_millis(200)).unwrap() {
        last = Some(p.sequence);
    }
    assert_eq!(last, Some(k));
    let line = health.take(Instant::now());
    assert_eq!(line.ipc, IpcState::Ok);
    assert!(!line.status_text().contains("ipc"), "{line:?}");
}

#[test]
fn publisher_slots_taken_degrades_until_one_is_free() {
    let cfg = IpcConfig {
        service: unique_service("slots"),
        ..IpcConfig::default()
    };
    let other = node();
    let name: ServiceName = cfg.service.as_str().try_into().unwrap();
    let svc = other
        .service_builder(&name)
        .publish_subscribe::<spherevo::publish::RigPose>()
        .max_publishers(1)
        .create()
        .unwrap();
    let taken = svc.publisher_builder().create().unwrap();
    let mut sink = IpcSink::open_or_degraded(&cfg).unwrap();
    assert_eq!(sink.state(), IpcState::Degraded);
    let e = sink.send(&pose(0)).unwrap_err().to_string();
    assert!(e.contains("ExceedsMaxSupportedPublishers"), "{e}");
    // Still degraded on the next due attempt while the slot is taken.
    std::thread::sleep(RETRY_INTERVAL + Duration::from_millis(50));
    sink.publish(&pose(1)).unwrap();
    assert_eq!(sink.state(), IpcState::Degraded);
    drop(taken);
    publish_until_ok(&mut sink, 2, RETRY_INTERVAL * 5);
    assert_eq!(sink.state(), IpcState::Ok, "{sink:?}");
    // The settings taken are the service's, not [publish.ipc]'s.
    let s = sink.settings().unwrap();
    assert_eq!(
        (s.max_publishers, s.subscriber_buffer, s.history),
        (1, 2, 0)
    );
    drop(svc);
}
