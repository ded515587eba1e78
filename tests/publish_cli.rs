//! `spherevo replay --realtime --ipc --mavlink URL --json` end to end: the
//! Python iceoryx2 subscriber and pymavlink receive the poses the replay
//! writes to `--tum`; the same over a serial pty; a missing serial device.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const FRAMES: &str = "45";

fn spherevo() -> Command {
    Command::new(env!("CARGO_BIN_EXE_spherevo"))
}

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("spherevo-pubcli-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn python(script: &str, args: &[&str]) -> Child {
    Command::new("python3")
        .arg(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("scripts")
                .join(script),
        )
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3 runs (CI installs pymavlink and iceoryx2)")
}

fn wait_ready(p: &Path) {
    let t0 = Instant::now();
    while !p.exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "{} never appeared",
            p.display()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn last_json(child: Child) -> serde_json::Value {
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(stdout.lines().last().unwrap_or_default())
        .unwrap_or_else(|e| panic!("{e}: {stdout}\n{}", String::from_utf8_lossy(&out.stderr)))
}

fn tum_rows(p: &Path) -> Vec<Vec<f64>> {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .map(|l| l.split_whitespace().map(|v| v.parse().unwrap()).collect())
        .collect()
}

#[test]
fn realtime_replay_reaches_ipc_and_mavlink_subscribers() {
    let dir = temp_dir("udp");
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let (ipc_ready, mav_ready) = (dir.join("ipc-ready"), dir.join("mav-ready"));
    let (est, got) = (dir.join("est.tum"), dir.join("ipc.tum"));
    let n: u64 = FRAMES.parse().unwrap();
    let sub = python(
        "pose_subscriber.py",
        &[
            "--count",
            FRAMES,
            "--timeout",
            "60",
            "--idle",
            "3",
            "--quiet",
            "--json",
            "--ready",
            ipc_ready.to_str().unwrap(),
            "--tum",
            got.to_str().unwrap(),
        ],
    );
    let mav = python(
        "mavlink_check.py",
        &[
            &format!("udpin:127.0.0.1:{port}"),
            "--count",
            FRAMES,
            "--timeout",
            "60",
            "--idle",
            "3",
            "--json",
            "--ready",
            mav_ready.to_str().unwrap(),
            "--min-count",
            FRAMES,
        ],
    );
    wait_ready(&ipc_ready);
    wait_ready(&mav_ready);
    let out = spherevo()
        .args([
            "replay",
            "--frames",
            FRAMES,
            "--realtime",
            "--ipc",
            "--json",
        ])
        .args(["--mavlink", &format!("udpout:127.0.0.1:{port}")])
        .arg("--tum")
        .arg(&est)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    println!("replay: {report}");
    let ipc = last_json(sub);
    let mavs = last_json(mav);
    println!("ipc: {ipc}\nmavlink: {mavs}");
    let published = n - report["dropped"].as_u64().unwrap();
    let received = ipc["received"].as_u64().unwrap();
    assert!(received * 100 >= published * 99, "{ipc} of {published}");
    assert_eq!(ipc["in_order"], true);
    // A position for every pose once the metric scale is known: the poses
    // of the TUM file (it leaves out the ones before; README "Scale").
    let metric = tum_rows(&est).len() as u64;
    assert!(metric > 0 && metric < published, "{metric} of {published}");
    assert!(
        mavs["vision_position_estimate"].as_u64().unwrap() * 100 >= metric * 99,
        "{mavs} of {metric}"
    );
    assert_eq!(mavs["nan_messages"], 0);
    assert_eq!(mavs["covariance_missing"], 0);
    assert!(
        mavs["heartbeat_type18_comp197"].as_u64().unwrap() >= 1,
        "{mavs}"
    );
    // The subscriber's poses are the replay's TUM output (which starts at the
    // first pose with a known metric scale; the subscriber also had the ones before).
    let (a, b) = (tum_rows(&est), tum_rows(&got));
    assert!(
        b.iter().any(|r| r[0] < a[0][0]),
        "the subscriber had the earlier poses"
    );
    for row in b.iter().filter(|r| r[0] >= a[0][0]) {
        let m = a
            .iter()
            .find(|r| (r[0] - row[0]).abs() < 1e-9)
            .expect("same timestamps");
        for i in 1..4 {
            assert!((m[i] - row[i]).abs() < 1e-8, "{m:?} vs {row:?}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn replay_over_a_serial_pty() {
    let dir = temp_dir("pty");
    let (ours, theirs) = (dir.join("ours"), dir.join("theirs"));
    let mut socat = Command::new("socat")
        .arg(format!("pty,raw,echo=0,link={}", ours.display()))
        .arg(format!("pty,raw,echo=0,link={}", theirs.display()))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("socat runs (CI installs it)");
    wait_ready(&ours);
    wait_ready(&theirs);
    let est = dir.join("est.tum");
    let ready = dir.join("ready");
    let mav = python(
        "mavlink_check.py",
        &[
            theirs.to_str().unwrap(),
            "--count",
            FRAMES,
            "--timeout",
            "60",
            "--idle",
            "3",
            "--json",
            "--ready",
            ready.to_str().unwrap(),
            "--min-count",
            FRAMES,
        ],
    );
    wait_ready(&ready);
    let out = spherevo()
        .args(["replay", "--frames", FRAMES, "--json"])
        .args(["--mavlink", &format!("serial:{}:921600", ours.display())])
        .arg("--tum")
        .arg(&est)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = last_json(mav);
    let _ = socat.kill();
    let _ = socat.wait();
    // One VISION_POSITION_ESTIMATE per pose once the metric scale is known
    // (the TUM file's poses), none before.
    let metric = tum_rows(&est).len() as u64;
    assert!(
        metric > 0 && metric < FRAMES.parse::<u64>().unwrap(),
        "{metric}"
    );
    assert_eq!(s["vision_position_estimate"].as_u64(), Some(metric), "{s}");
    assert_eq!(s["nan_messages"], 0, "{s}");
    assert!(s["heartbeat_type18_comp197"].as_u64().unwrap() >= 1, "{s}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn missing_serial_device_fails_naming_it() {
    let out = spherevo()
        .args([
            "replay",
            "--frames",
            "2",
            "--mavlink",
            "serial:/dev/ttyNOPE-spherevo:921600",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/dev/ttyNOPE-spherevo"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}
