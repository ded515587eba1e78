//! The autopilot's IMU over MAVLink, end to end on a real UDP link: a fake
//! autopilot (real MAVLink 2 bytes from the `mavlink` crate) answers TIMESYNC
//! on a clock of its own (boot time, 50 ppm fast), honours
//! SET_MESSAGE_INTERVAL and streams HIGHRES_IMU at 200 Hz; the MAVLink sink
//! receives it, and the samples reach `FrameSet::imu` through
//! `ImuFillSource` with their stamps mapped onto `CLOCK_MONOTONIC`. The
//! health line says `ok`, then `stale` when the stream stops, and `absent`
//! on a link that never sends one (with the bounded rate requests).

use std::net::UdpSocket;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mavlink::ardupilotmega::{
    HighresImuUpdatedFlags, MavCmd, MavMessage, HIGHRES_IMU_DATA, TIMESYNC_DATA,
};
use mavlink::{MavHeader, MavlinkVersion};
use spherevo::publish::link::Framer;
use spherevo::publish::{ImuFillSource, ImuState, LinkStats, MavlinkConfig, MavlinkSink};
use spherevo::service::Health;
use spherevo::stream::{monotonic_ns, FrameSet, FrameSource, SourceError};

/// The fake autopilot's boot clock: starts at 1 s, runs 50 ppm fast.
#[derive(Clone, Copy)]
struct AutopilotClock {
    local0: u64,
}

impl AutopilotClock {
    fn remote_ns(&self, local_ns: u64) -> i64 {
        let dt = (local_ns - self.local0) as f64;
        1_000_000_000 + (dt * (1.0 + 50e-6)) as i64
    }
}

#[derive(Default)]
struct Seen {
    /// (message id, interval us) of every SET_MESSAGE_INTERVAL.
    interval_requests: Vec<(f32, f32)>,
    timesync_requests: u64,
    /// The local time at which sample `k` was taken (its gyro x is k / 1000).
    sample_local_ns: Vec<u64>,
}

struct FakeAutopilot {
    seen: Arc<Mutex<Seen>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    port: u16,
}

impl FakeAutopilot {
    /// Streams IMU for `imu_for` after the first rate request (never when
    /// `None`).
    fn start(imu_for: Option<Duration>) -> Self {
        let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
        sock.set_read_timeout(Some(Duration::from_millis(1)))
            .unwrap();
        let port = sock.local_addr().unwrap().port();
        let seen = Arc::new(Mutex::new(Seen::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let clock = AutopilotClock {
            local0: monotonic_ns(),
        };
        let (seen_t, stop_t) = (seen.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            let stats = LinkStats::default();
            let mut framer = Framer::default();
            let mut buf = [0u8; 2048];
            let mut peer = None;
            let mut streaming_since: Option<Instant> = None;
            let mut next_sample = Instant::now();
            let mut seq = 0u8;
            let mut k = 0u64;
            let send = |sock: &UdpSocket, peer, seq: &mut u8, msg: &MavMessage| {
                let mut out = Vec::with_capacity(280);
                let h = MavHeader {
                    system_id: 1,
                    component_id: 1,
                    sequence: *seq,
                };
                *seq = seq.wrapping_add(1);
                mavlink::write_versioned_msg(&mut out, MavlinkVersion::V2, h, msg).unwrap();
                let _ = sock.send_to(&out, peer);
            };
            while !stop_t.load(Ordering::Relaxed) {
                if let Ok((n, from)) = sock.recv_from(&mut buf) {
                    peer = Some(from);
                    let mut replies = Vec::new();
                    framer.push(&buf[..n], &stats, &mut |_, m| match m {
                        MavMessage::TIMESYNC(t) if t.tc1 == 0 => {
                            seen_t.lock().unwrap().timesync_requests += 1;
                            replies.push(MavMessage::TIMESYNC(TIMESYNC_DATA {
                                tc1: clock.remote_ns(monotonic_ns()),
                                ts1: t.ts1,
                                ..Default::default()
                            }));
                        }
                        MavMessage::COMMAND_LONG(c)
                            if c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL =>
                        {
                            seen_t
                                .lock()
                                .unwrap()
                                .interval_requests
                                .push((c.param1, c.param2));
                            if c.param1 == 105.0 && imu_for.is_some() && streaming_since.is_none() {
                                streaming_since = Some(Instant::now());
                            }
                        }
                        _ => {}
                    });
                    for r in &replies {
                        send(&sock, from, &mut seq, r);
                    }
                }
                let (Some(since), Some(p), Some(dur)) = (streaming_since, peer, imu_for) else {
                    continue;
                };
                let now = Instant::now();
                if now >= next_sample && now.duration_since(since) < dur {
                    // An absolute 200 Hz schedule (a busy machine sends late, not fewer).
                    next_sample = (next_sample + Duration::from_millis(5))
                        .max(now - Duration::from_millis(20));
                    let local = monotonic_ns();
                    let msg = MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
                        time_usec: (clock.remote_ns(local) / 1000) as u64,
                        xacc: 0.0,
                        yacc: 0.0,
                        zacc: -9.81,
                        xgyro: k as f32 * 1e-3,
                        ygyro: 0.0,
                        zgyro: 0.5,
                        fields_updated: HighresImuUpdatedFlags::from_bits_retain(0x3F),
                        ..Default::default()
                    });
                    seen_t.lock().unwrap().sample_local_ns.push(local);
                    k += 1;
                    send(&sock, p, &mut seq, &msg);
                }
            }
        });
        Self {
            seen,
            stop,
            thread: Some(thread),
            port,
        }
    }
}

impl Drop for FakeAutopilot {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Frame sets at 30 Hz stamped now, without images (the IMU part only).
struct Ticker {
    next: Instant,
    sequence: u64,
    left: u64,
}

impl FrameSource for Ticker {
    fn next_frame_set(&mut self) -> Option<Result<FrameSet, SourceError>> {
        if self.left == 0 {
            return None;
        }
        self.left -= 1;
        let now = Instant::now();
        if self.next > now {
            std::thread::sleep(self.next - now);
        }
        self.next += Duration::from_micros(33_333);
        self.sequence += 1;
        Some(Ok(FrameSet {
            sequence: self.sequence,
            timestamp_ns: monotonic_ns(),
            images: Vec::new(),
            ground_truth: None,
            imu: Vec::new(),
        }))
    }
}

fn sink_to(port: u16, cfg: &MavlinkConfig) -> MavlinkSink {
    MavlinkSink::open(cfg, &format!("udpout:127.0.0.1:{port}")).unwrap()
}

#[test]
fn autopilot_imu_reaches_the_frame_sets_on_the_camera_clock() {
    let ap = FakeAutopilot::start(Some(Duration::from_millis(2500)));
    let mut sink = sink_to(ap.port, &MavlinkConfig::default());
    let status = sink.imu_status().expect("the IMU is on by default");
    let mut health = Health::new(Duration::from_secs(1), None);
    health.watch_imu(status.clone());
    let t0 = Instant::now();
    let _ = health.poll(t0);
    let mut source = ImuFillSource::new(
        Ticker {
            next: Instant::now(),
            sequence: 0,
            left: 90, // 3 s
        },
        sink.take_imu(),
    );
    let mut prev_ns = 0u64;
    let mut samples = Vec::new();
    let mut with_imu = 0;
    while let Some(fs) = source.next_frame_set() {
        let fs = fs.unwrap();
        for s in &fs.imu {
            assert!(
                s.timestamp_ns > prev_ns && s.timestamp_ns <= fs.timestamp_ns,
                "sample {} outside ({prev_ns}, {}]",
                s.timestamp_ns,
                fs.timestamp_ns
            );
        }
        with_imu += usize::from(!fs.imu.is_empty());
        samples.extend_from_slice(&fs.imu);
        prev_ns = fs.timestamp_ns;
    }
    let line_ok = health.take(Instant::now());
    // The stream stopped at 2.5 s; wait for `stale`.
    std::thread::sleep(Duration::from_millis(900));
    let line_stale = health.take(Instant::now());
    let stats = status.stats();
    drop(sink);
    let seen = ap.seen.lock().unwrap();
    eprintln!(
        "autopilot_imu: {} samples in {with_imu} frame sets, stats {stats:?}, rate requests {:?}",
        samples.len(),
        seen.interval_requests
    );
    assert!(
        seen.interval_requests.contains(&(105.0, 5000.0)),
        "HIGHRES_IMU at 200 Hz asked"
    );
    assert!(
        seen.interval_requests.contains(&(31.0, 20000.0)),
        "ATTITUDE_QUATERNION at 50 Hz"
    );
    assert!(seen.timesync_requests >= 3);
    assert!(samples.len() > 150, "{} samples", samples.len());
    assert!(with_imu > 40, "{with_imu} frame sets carried samples");
    // Mapped stamps against the true local time of each sample.
    let mut worst = 0i64;
    for s in &samples {
        let k = (f64::from(s.gyro_rad_s.x as f32) * 1e3).round() as usize;
        let truth = seen.sample_local_ns[k] as i64;
        worst = worst.max((s.timestamp_ns as i64 - truth).abs());
        assert!((s.accel_m_s2.z + 9.81).abs() < 1e-5 && (s.gyro_rad_s.z - 0.5).abs() < 1e-6);
    }
    eprintln!(
        "autopilot_imu: worst mapped-stamp error {:.3} ms",
        worst as f64 * 1e-6
    );
    // Loopback under load: the link thread polls every millisecond, which makes
    // the round trips asymmetric by up to 1 ms (half of it is mapping error).
    assert!(worst < 2_000_000, "worst mapping error {worst} ns");
    assert_eq!(line_ok.imu, ImuState::Ok, "{line_ok:?}");
    assert!(line_ok.imu_hz > 40.0, "{line_ok:?}");
    assert_eq!(line_stale.imu, ImuState::Stale, "{line_stale:?}");
    assert!(line_stale.status_text().contains("imu stale"));
}

#[test]
fn a_link_without_imu_is_absent_and_asked_a_bounded_number_of_times() {
    let ap = FakeAutopilot::start(None);
    let mut cfg = MavlinkConfig::default();
    cfg.imu.request_retry_s = 0.2;
    cfg.imu.request_retries = 3;
    let sink = sink_to(ap.port, &cfg);
    let status = sink.imu_status().unwrap();
    let mut health = Health::new(Duration::from_secs(1), None);
    health.watch_imu(status.clone());
    std::thread::sleep(Duration::from_millis(1500));
    let line = health.take(Instant::now());
    drop(sink);
    let seen = ap.seen.lock().unwrap();
    let highres = seen
        .interval_requests
        .iter()
        .filter(|r| r.0 == 105.0)
        .count();
    assert_eq!(highres, 3, "{:?}", seen.interval_requests);
    assert_eq!(line.imu, ImuState::Absent);
    assert_eq!(line.imu_hz, 0.0);
    assert_eq!(status.stats().accepted, 0);

    // Switched off: nothing asked, the line says `off`.
    let ap = FakeAutopilot::start(None);
    let mut cfg = MavlinkConfig::default();
    cfg.imu.enabled = false;
    cfg.timesync_interval_s = 0.05;
    let mut sink = sink_to(ap.port, &cfg);
    assert!(sink.imu_status().is_none() && sink.take_imu().is_none());
    std::thread::sleep(Duration::from_millis(300));
    drop(sink);
    assert!(ap.seen.lock().unwrap().interval_requests.is_empty());
    assert_eq!(
        Health::new(Duration::from_secs(1), None)
            .take(Instant::now())
            .imu,
        ImuState::Off
    );
}

/// `spherevo feed --mavlink` plays a simulated bag's IMU as the autopilot:
/// the daemon's receiver asks for the rate, syncs, and gets gravity-sized
/// specific forces in its frame sets.
#[test]
fn feed_plays_the_bags_imu_as_an_autopilot() {
    let dir = std::env::temp_dir().join(format!("spherevo-feed-imu-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bag = dir.join("small.mcap");
    let bin = env!("CARGO_BIN_EXE_spherevo");
    let st = std::process::Command::new(bin)
        .args(["sim", "--frames", "12", "--fps", "10", "--out"])
        .arg(&bag)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let port = UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let feed = std::process::Command::new(bin)
        .arg("feed")
        .arg(&bag)
        .args([
            "--devices=-,-,-",
            "--loop",
            "--duration",
            "4",
            "--json",
            "--mavlink",
        ])
        .arg(format!("udpin:127.0.0.1:{port}"))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let mut sink = sink_to(port, &MavlinkConfig::default());
    let status = sink.imu_status().unwrap();
    let mut source = ImuFillSource::new(
        Ticker {
            next: Instant::now(),
            sequence: 0,
            left: 60,
        },
        sink.take_imu(),
    );
    let mut samples = Vec::new();
    while let Some(fs) = source.next_frame_set() {
        samples.extend_from_slice(&fs.unwrap().imu);
    }
    drop(sink);
    let out = feed.wait_with_output().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    let text = String::from_utf8_lossy(&out.stdout);
    let j: serde_json::Value = serde_json::from_str(text.lines().last().unwrap_or("{}")).unwrap();
    eprintln!(
        "feed_imu: {} samples, receiver {:?}, feeder {}",
        samples.len(),
        status.stats(),
        j["imu"]
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(j["imu"]["highres_interval_us"], 5000, "{j}");
    assert!(j["imu"]["timesync_answered"].as_u64().unwrap() >= 3, "{j}");
    assert!(samples.len() > 100, "{} samples", samples.len());
    // The simulated flight is gentle: the specific force is about gravity.
    let mut f: Vec<f64> = samples.iter().map(|s| s.accel_m_s2.norm()).collect();
    f.sort_by(|a, b| a.total_cmp(b));
    let median = f[f.len() / 2];
    eprintln!(
        "feed_imu: |f| median {median:.2}, min {:.2}, max {:.2} m/s^2",
        f[0],
        f[f.len() - 1]
    );
    assert!((8.8..10.8).contains(&median), "median |f| = {median}");
    assert!(f.iter().all(|&g| (1.0..30.0).contains(&g)));
    assert!(samples.iter().all(|s| s.gyro_rad_s.norm() < 5.0));
}
