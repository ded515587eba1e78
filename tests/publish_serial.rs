//! The MAVLink publisher over a serial line for real: a pty pair made by
//! socat, the far end read by the test (and by pymavlink); socat killed and
//! restarted mid-run; garbage injected from the far end; a missing device.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use mavlink::ardupilotmega::{MavMessage, TIMESYNC_DATA};
use mavlink::MavHeader;
use nalgebra::{Isometry3, Vector3};
use spherevo::pipeline::{PoseEstimate, PoseSink, PoseStatus};
use spherevo::publish::link::{Frame, Framer, LinkStats};
use spherevo::publish::{MavlinkSink, PublishConfig};
use spherevo::stream::monotonic_ns;

fn pose(k: u64) -> PoseEstimate {
    let mut cov = [0.0; 21];
    for i in [0usize, 6, 11, 15, 18, 20] {
        cov[i] = 1e-4;
    }
    PoseEstimate {
        sequence: k,
        timestamp_ns: monotonic_ns(),
        t_world_rig: Isometry3::new(Vector3::new(0.0, 0.0, 0.05 * k as f64), Vector3::zeros()),
        status: PoseStatus::OK,
        inliers: 250,
        cameras_used: 3,
        reset_counter: 0,
        covariance: cov,
    }
}

struct PtyPair {
    child: Child,
    ours: PathBuf,
    theirs: PathBuf,
}

impl PtyPair {
    fn start(dir: &Path) -> Self {
        let ours = dir.join("ours");
        let theirs = dir.join("theirs");
        let child = Command::new("socat")
            .arg("-d")
            .arg(format!("pty,raw,echo=0,link={}", ours.display()))
            .arg(format!("pty,raw,echo=0,link={}", theirs.display()))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("socat runs (CI installs it)");
        let t0 = Instant::now();
        while !(ours.exists() && theirs.exists()) {
            assert!(
                t0.elapsed() < Duration::from_secs(5),
                "socat made no pty pair"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        Self {
            child,
            ours,
            theirs,
        }
    }

    fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        // SIGKILL leaves the links dangling.
        let _ = std::fs::remove_file(&self.ours);
        let _ = std::fs::remove_file(&self.theirs);
    }
}

impl Drop for PtyPair {
    fn drop(&mut self) {
        self.kill();
    }
}

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("spherevo-serial-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn open_far(path: &Path) -> Box<dyn serialport::SerialPort> {
    serialport::new(path.to_string_lossy(), 921_600)
        .timeout(Duration::from_millis(20))
        .open()
        .unwrap()
}

/// Reads the far end for `dur`, returning the messages.
fn read_far(port: &mut dyn serialport::SerialPort, dur: Duration) -> (Vec<MavMessage>, LinkStats) {
    let stats = LinkStats::default();
    let mut framer = Framer::default();
    let mut out = Vec::new();
    let mut buf = [0u8; 1024];
    let t0 = Instant::now();
    while t0.elapsed() < dur {
        match port.read(&mut buf) {
            Ok(n) if n > 0 => framer.push(&buf[..n], &stats, &mut |_, m| out.push(m)),
            _ => {}
        }
    }
    (out, stats)
}

fn sink_on(path: &Path) -> MavlinkSink {
    let mut cfg = PublishConfig::default().mavlink;
    cfg.reconnect_min_s = 0.02;
    cfg.reconnect_max_s = 0.2;
    MavlinkSink::open(&cfg, &format!("serial:{}:921600", path.display())).unwrap()
}

#[test]
fn poses_cross_a_pty_and_the_port_is_reopened_after_socat_dies() {
    let dir = temp_dir("reopen");
    let mut pair = PtyPair::start(&dir);
    let mut sink = sink_on(&pair.ours);
    let mut far = open_far(&pair.theirs);
    for k in 0..20 {
        sink.publish(&pose(k)).unwrap();
    }
    let (msgs, stats) = read_far(far.as_mut(), Duration::from_millis(300));
    let vpe = msgs
        .iter()
        .filter(|m| matches!(m, MavMessage::VISION_POSITION_ESTIMATE(_)))
        .count();
    assert_eq!(vpe, 20);
    assert_eq!(stats.snapshot().rx_garbage_bytes, 0);
    drop(far);

    // The port vanishes: publishing goes on without blocking.
    pair.kill();
    let mut worst = Duration::ZERO;
    for k in 20..60 {
        let t0 = Instant::now();
        sink.publish(&pose(k)).unwrap();
        worst = worst.max(t0.elapsed());
        std::thread::sleep(Duration::from_millis(2));
    }
    assert!(
        worst < Duration::from_millis(20),
        "publish blocked for {worst:?}"
    );
    let s = sink.link_stats();
    assert!(s.disconnects >= 1, "{s:?}");
    assert!(!s.connected, "{s:?}");

    // It comes back (same link names): the link reopens it.
    let pair2 = PtyPair::start(&dir);
    let mut far = open_far(&pair2.theirs);
    let t0 = Instant::now();
    while !sink.link_stats().connected {
        assert!(
            t0.elapsed() < Duration::from_secs(3),
            "never reopened: {:?}",
            sink.link_stats()
        );
        sink.publish(&pose(60)).unwrap();
        std::thread::sleep(Duration::from_millis(10));
    }
    for k in 100..110 {
        sink.publish(&pose(k)).unwrap();
    }
    let (msgs, _) = read_far(far.as_mut(), Duration::from_millis(300));
    let seen_after: Vec<f32> = msgs
        .iter()
        .filter_map(|m| match m {
            MavMessage::VISION_POSITION_ESTIMATE(d) => Some(d.x),
            _ => None,
        })
        .collect();
    assert!(seen_after.len() >= 10, "{seen_after:?}");
    // The last one is pose 109: x = north = 0.05 * 109.
    assert!(
        (seen_after.last().unwrap() - 5.45).abs() < 1e-4,
        "{seen_after:?}"
    );
    let s = sink.link_stats();
    assert!(s.reconnects >= 1, "{s:?}");
    drop(pair2);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn garbage_from_the_autopilot_is_skipped_and_counted() {
    let dir = temp_dir("garbage");
    let pair = PtyPair::start(&dir);
    let mut sink = sink_on(&pair.ours);
    let mut far = open_far(&pair.theirs);
    // Junk, a TIMESYNC request in the middle, more junk.
    let request = Frame::encode(
        MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 9,
        },
        &MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1: 424242,
            ..Default::default()
        }),
    )
    .unwrap();
    let mut bytes = vec![0x55u8; 40];
    bytes.extend_from_slice(&[0xFD, 0x09, 0x00]); // a false start of frame
    bytes.extend_from_slice(request.as_bytes());
    bytes.extend_from_slice(&[0x00, 0xFE, 0x33, 0x99]);
    far.write_all(&bytes).unwrap();
    far.flush().unwrap();
    let t0 = Instant::now();
    while sink.link_stats().rx_frames < 1 {
        assert!(
            t0.elapsed() < Duration::from_secs(3),
            "{:?}",
            sink.link_stats()
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    // Our answer to the request reaches the far end.
    let (msgs, _) = read_far(far.as_mut(), Duration::from_millis(200));
    let answered = msgs
        .iter()
        .any(|m| matches!(m, MavMessage::TIMESYNC(d) if d.ts1 == 424242 && d.tc1 != 0));
    assert!(answered, "{msgs:?}");
    // Trailing junk needs the next bytes to be judged; send some.
    far.write_all(&[0x11; 300]).unwrap();
    far.flush().unwrap();
    std::thread::sleep(Duration::from_millis(100));
    let s = sink.link_stats();
    assert!(s.rx_garbage_bytes >= 40 + 3 + 4, "{s:?}");
    assert_eq!(s.rx_frames, 1, "{s:?}");
    // Publishing still works.
    sink.publish(&pose(0)).unwrap();
    let (msgs, _) = read_far(far.as_mut(), Duration::from_millis(200));
    assert!(msgs
        .iter()
        .any(|m| matches!(m, MavMessage::VISION_POSITION_ESTIMATE(_))));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn pymavlink_reads_poses_over_the_pty() {
    let dir = temp_dir("pymavlink");
    let pair = PtyPair::start(&dir);
    let ready = dir.join("ready");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/mavlink_check.py");
    let child = Command::new("python3")
        .arg(script)
        .arg(&pair.theirs)
        .args([
            "--baud",
            "921600",
            "--count",
            "40",
            "--timeout",
            "15",
            "--json",
            "--min-count",
            "40",
        ])
        .arg("--ready")
        .arg(&ready)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3 runs (CI installs pymavlink)");
    let t0 = Instant::now();
    while !ready.exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "mavlink_check.py never got ready"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let mut sink = sink_on(&pair.ours);
    for k in 0..40 {
        sink.publish(&pose(k)).unwrap();
        std::thread::sleep(Duration::from_millis(2));
    }
    sink.finish().unwrap();
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let s: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap_or_default())
        .unwrap_or_else(|e| panic!("{e}: {stdout} {}", String::from_utf8_lossy(&out.stderr)));
    assert_eq!(s["vision_position_estimate"], 40, "{s}");
    assert_eq!(s["heartbeat_type18_comp197"], 1, "{s}");
    assert_eq!(s["nan_messages"], 0, "{s}");
    assert_eq!(s["covariance_missing"], 0, "{s}");
    assert_eq!(s["ok"], true, "{s}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn missing_serial_device_is_a_clear_error() {
    let cfg = PublishConfig::default().mavlink;
    let e = MavlinkSink::open(&cfg, "serial:/dev/ttyNOPE-spherevo:921600").unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("/dev/ttyNOPE-spherevo"), "{msg}");
    assert!(msg.contains("no such device"), "{msg}");
}
