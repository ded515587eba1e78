//! The service machinery for real: thread affinity read back from inside the
//! pipeline's threads, SCHED_FIFO granted (root here) and refused (a child
//! without CAP_SYS_NICE), systemd notifications received on a real unix
//! datagram socket by a parent process, SIGTERM to a child in a long run,
//! and `systemd-analyze verify` of the shipped unit.
//!
//! Child processes are this test binary run again on one `child_*` test
//! with `SPHEREVO_SERVICE_CHILD` set; without it those tests return at once.

use std::io::Read;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use spherevo::config::{Config, Rig, RigConfig};
use spherevo::pipeline::{
    FrameSet, FrameSource, Mode, PipelineBuilder, PoseEstimate, PoseSink, SinkError, SourceError,
    Stage, TumFileSink,
};
use spherevo::service::threads::{current_affinity, current_scheduling};
use spherevo::service::{logging, Notifier, Service, ThreadPlan};
use spherevo::track::GrayImage;

const CHILD_ENV: &str = "SPHEREVO_SERVICE_CHILD";

/// The built-in rig at a quarter resolution: black frames track in no time.
fn tiny_config() -> Config {
    let mut rig = RigConfig::builtin_uav();
    for c in &mut rig.cameras {
        c.width /= 4;
        c.height /= 4;
        c.fx *= 0.25;
        c.fy *= 0.25;
        c.cx = (c.cx + 0.5) * 0.25 - 0.5;
        c.cy = (c.cy + 0.5) * 0.25 - 0.5;
    }
    Config::with_rig(rig)
}

fn temp_path(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("spherevo-service-{}-{name}", std::process::id()))
}

/// Sends a datagram to `NOTIFY_SOCKET` (test markers in the child).
fn mark(text: &str) {
    if let Some(p) = std::env::var_os("NOTIFY_SOCKET") {
        if let Ok(s) = UnixDatagram::unbound() {
            let _ = s.send_to(text.as_bytes(), p);
        }
    }
}

/// Black frame sets at a fixed period, like a camera that paces itself;
/// optionally stalls once; records the affinity of the thread it runs on.
struct BlackCamera {
    sizes: Vec<(usize, usize)>,
    n: u64,
    total: u64,
    period: Duration,
    next_due: Option<Instant>,
    stall: Option<(u64, Duration)>,
    thread_cpus: Arc<Mutex<Option<Vec<u32>>>>,
}

impl BlackCamera {
    fn new(rig: &Rig, total: u64, period: Duration) -> Self {
        Self {
            sizes: rig
                .cameras
                .iter()
                .map(|c| (c.model.width as usize, c.model.height as usize))
                .collect(),
            n: 0,
            total,
            period,
            next_due: None,
            stall: None,
            thread_cpus: Arc::default(),
        }
    }
}

impl FrameSource for BlackCamera {
    fn next_frame_set(&mut self) -> Option<Result<FrameSet, SourceError>> {
        if self.n >= self.total {
            return None;
        }
        if self.n == 0 {
            *self.thread_cpus.lock().unwrap() = current_affinity().ok();
        }
        if let Some((at, d)) = self.stall {
            if self.n == at {
                mark("X_TEST=stall");
                std::thread::sleep(d);
                mark("X_TEST=resume");
                self.next_due = None;
            }
        }
        let due = *self.next_due.get_or_insert_with(Instant::now);
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
        self.next_due = Some(due + self.period);
        let fs = FrameSet {
            sequence: self.n,
            timestamp_ns: self.n * self.period.as_nanos() as u64,
            images: self
                .sizes
                .iter()
                .map(|&(w, h)| GrayImage::new(w, h))
                .collect(),
            ground_truth: None,
            imu: Vec::new(),
        };
        self.n += 1;
        Some(Ok(fs))
    }
}

/// Records the publish thread's affinity and scheduling, and whether it was
/// finished.
#[derive(Default)]
struct SpySink {
    poses: u64,
    cpus: Option<Vec<u32>>,
    scheduling: Option<(i32, i32)>,
    finished_marker: Option<PathBuf>,
}

impl PoseSink for SpySink {
    fn publish(&mut self, _pose: &PoseEstimate) -> Result<(), SinkError> {
        if self.poses == 0 {
            self.cpus = current_affinity().ok();
            self.scheduling = current_scheduling().ok();
        }
        self.poses += 1;
        Ok(())
    }

    fn finish(&mut self) -> Result<(), SinkError> {
        if let Some(p) = &self.finished_marker {
            std::fs::write(p, format!("{}\n", self.poses))?;
        }
        Ok(())
    }
}

/// Runs `child_<name>` of this binary with extra environment.
fn child(name: &str, env: &[(&str, &str)], wrapper: &[&str]) -> Command {
    let exe = std::env::current_exe().unwrap();
    let mut cmd = if let Some((first, rest)) = wrapper.split_first() {
        let mut c = Command::new(first);
        c.args(rest).arg(exe);
        c
    } else {
        Command::new(exe)
    };
    cmd.args([
        "--exact",
        &format!("child_{name}"),
        "--nocapture",
        "--test-threads=1",
    ])
    .env(CHILD_ENV, name)
    .env_remove("NOTIFY_SOCKET")
    .env_remove("WATCHDOG_USEC")
    .env_remove("WATCHDOG_PID")
    .env_remove("INVOCATION_ID")
    .env_remove("JOURNAL_STREAM")
    .env("RUST_LOG", "info")
    .stdin(Stdio::null())
    .stdout(Stdio::piped())
    .stderr(Stdio::piped());
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd
}

fn is_child(name: &str) -> bool {
    std::env::var(CHILD_ENV).is_ok_and(|v| v == name)
}

/// Waits for a child with a deadline; kills it past the deadline.
fn wait_with_deadline(
    mut c: std::process::Child,
    deadline: Duration,
) -> (std::process::ExitStatus, String, String, Duration) {
    let t0 = Instant::now();
    loop {
        if let Some(status) = c.try_wait().unwrap() {
            let (mut out, mut err) = (String::new(), String::new());
            c.stdout.take().unwrap().read_to_string(&mut out).unwrap();
            c.stderr.take().unwrap().read_to_string(&mut err).unwrap();
            return (status, out, err, t0.elapsed());
        }
        if t0.elapsed() > deadline {
            let _ = c.kill();
            let _ = c.wait();
            panic!("child still running after {deadline:?}");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn affinity_is_applied_in_every_pipeline_thread() {
    let allowed = current_affinity().unwrap();
    let (a, b) = (allowed[0], *allowed.last().unwrap());
    let mut cfg = tiny_config();
    cfg.threads.cpus_tracking = vec![a, b];
    cfg.threads.cpu_estimation = Some(b);
    cfg.threads.cpu_publish = Some(a);
    cfg.threads.cpu_bundle_adjustment = Some(a);
    let rig = Rig::from_cameras(&cfg.cameras);

    // 1. The plan as a plain on_thread_start hook, read back in the hook.
    type Seen = Vec<(Stage, Vec<u32>)>;
    let seen: Arc<Mutex<Seen>> = Arc::default();
    let seen_hook = Arc::clone(&seen);
    let plan = ThreadPlan::from_config(&cfg.threads);
    let mut pipeline = PipelineBuilder::from_config(&cfg, &rig)
        .on_thread_start(move |stage| {
            plan.apply_logged(spherevo::service::Role::Stage(stage));
            seen_hook
                .lock()
                .unwrap()
                .push((stage, current_affinity().unwrap()));
        })
        .build()
        .unwrap();
    let report = pipeline
        .run(
            BlackCamera::new(&rig, 5, Duration::ZERO),
            &mut [&mut SpySink::default()],
        )
        .unwrap();
    assert_eq!(report.published, 5);
    let mut seen = seen.lock().unwrap().clone();
    seen.sort_by_key(|(s, _)| format!("{s:?}"));
    assert_eq!(
        seen,
        [
            (Stage::BundleAdjustment, vec![a]),
            (Stage::Estimation, vec![b]),
            (Stage::Publish, vec![a]),
            (Stage::Tracking(0), vec![a]),
            (Stage::Tracking(1), vec![b]),
            (Stage::Tracking(2), vec![a]),
        ]
    );

    // 2. Through the Service: the source thread too, restored after the run.
    cfg.threads.cpu_source = Some(b);
    let mut svc = Service::builder()
        .pipeline(PipelineBuilder::from_config(&cfg, &rig).mode(Mode::Realtime))
        .handle_signals(false)
        .notifier(Notifier::disabled())
        .build()
        .unwrap();
    let cam = BlackCamera::new(&rig, 5, Duration::from_millis(2));
    let source_cpus = Arc::clone(&cam.thread_cpus);
    let mut spy = SpySink::default();
    let before = current_affinity().unwrap();
    svc.run(cam, &mut [&mut spy]).unwrap();
    assert_eq!(spy.cpus, Some(vec![a]), "publish thread");
    assert_eq!(*source_cpus.lock().unwrap(), Some(vec![b]), "source thread");
    assert_eq!(current_affinity().unwrap(), before, "caller restored");
}

#[test]
fn sched_fifo_is_granted_with_cap_sys_nice() {
    // Root with CAP_SYS_NICE here (and in CI): the priority is really set.
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let cap_eff = status
        .lines()
        .find_map(|l| l.strip_prefix("CapEff:"))
        .and_then(|v| u64::from_str_radix(v.trim(), 16).ok())
        .unwrap_or(0);
    let has_sys_nice = cap_eff & (1 << 23) != 0;
    let mut cfg = tiny_config();
    cfg.threads.rt_priority_publish = 1;
    let rig = Rig::from_cameras(&cfg.cameras);
    let mut svc = Service::builder()
        .pipeline(PipelineBuilder::from_config(&cfg, &rig))
        .handle_signals(false)
        .notifier(Notifier::disabled())
        .build()
        .unwrap();
    let mut spy = SpySink::default();
    svc.run(BlackCamera::new(&rig, 3, Duration::ZERO), &mut [&mut spy])
        .unwrap();
    let expected = if has_sys_nice {
        (libc::SCHED_FIFO, 1)
    } else {
        (libc::SCHED_OTHER, 0)
    };
    assert_eq!(
        spy.scheduling,
        Some(expected),
        "cap_sys_nice={has_sys_nice}"
    );
}

#[test]
fn child_fifo_refused() {
    if !is_child("fifo_refused") {
        return;
    }
    logging::init("info");
    let mut cfg = tiny_config();
    cfg.threads.rt_priority_source = 10;
    cfg.threads.rt_priority_tracking = 10;
    cfg.threads.rt_priority_estimation = 10;
    cfg.threads.rt_priority_publish = 10;
    let rig = Rig::from_cameras(&cfg.cameras);
    let mut svc = Service::builder()
        .pipeline(PipelineBuilder::from_config(&cfg, &rig))
        .build()
        .unwrap();
    let mut spy = SpySink::default();
    let report = svc
        .run(BlackCamera::new(&rig, 4, Duration::ZERO), &mut [&mut spy])
        .unwrap();
    assert_eq!(report.published, 4);
    assert_eq!(spy.scheduling, Some((libc::SCHED_OTHER, 0)));
}

#[test]
fn sched_fifo_refusal_is_a_warning_naming_the_thread() {
    // setpriv (util-linux) drops CAP_SYS_NICE; RLIMIT_RTPRIO is 0 here.
    let c = child(
        "fifo_refused",
        &[],
        &[
            "setpriv",
            "--inh-caps=-sys_nice",
            "--bounding-set=-sys_nice",
            "--",
        ],
    )
    .spawn()
    .expect("setpriv (util-linux) runs");
    let (status, out, err, _) = wait_with_deadline(c, Duration::from_secs(20));
    assert!(status.success(), "{status}\n{out}\n{err}");
    for thread in [
        "source",
        "tracking-0",
        "tracking-1",
        "tracking-2",
        "estimation",
        "publish",
    ] {
        let needle = format!("thread {thread}: SCHED_FIFO priority 10 refused");
        assert!(err.contains(&needle), "no `{needle}` in:\n{err}");
    }
    assert!(err.contains("WARN"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn child_notify() {
    if !is_child("notify") {
        return;
    }
    logging::init("info");
    let cfg = tiny_config();
    let rig = Rig::from_cameras(&cfg.cameras);
    let mut svc = Service::builder()
        .pipeline(PipelineBuilder::from_config(&cfg, &rig).mode(Mode::Realtime))
        .health_period(Duration::from_millis(250))
        .build()
        .unwrap();
    // 40 frame sets at 100 Hz, a 700 ms stall after the 25th.
    let mut cam = BlackCamera::new(&rig, 40, Duration::from_millis(10));
    cam.stall = Some((25, Duration::from_millis(700)));
    let report = svc.run(cam, &mut [&mut SpySink::default()]).unwrap();
    println!("REPORT published={}", report.published);
}

#[test]
fn systemd_notifications_follow_the_pipeline() {
    let sock_path = temp_path("notify.sock");
    let _ = std::fs::remove_file(&sock_path);
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let c = child(
        "notify",
        &[
            ("NOTIFY_SOCKET", sock_path.to_str().unwrap()),
            ("WATCHDOG_USEC", "200000"),
        ],
        &[],
    )
    .spawn()
    .unwrap();
    let t0 = Instant::now();
    let mut msgs: Vec<(Duration, String)> = Vec::new();
    let mut buf = [0u8; 4096];
    while t0.elapsed() < Duration::from_secs(20) {
        match sock.recv(&mut buf) {
            Ok(n) => {
                let m = String::from_utf8_lossy(&buf[..n]).trim().to_string();
                let stop = m == "STOPPING=1";
                msgs.push((t0.elapsed(), m));
                if stop {
                    break;
                }
            }
            Err(_) => continue,
        }
    }
    let (status, out, err, _) = wait_with_deadline(c, Duration::from_secs(10));
    let _ = std::fs::remove_file(&sock_path);
    assert!(status.success(), "{status}\n{out}\n{err}");
    assert!(out.contains("REPORT published="), "{out}");
    let names: Vec<&str> = msgs
        .iter()
        .map(|(_, m)| m.as_str())
        .filter(|m| !m.starts_with("STATUS="))
        .collect();
    assert_eq!(names.first(), Some(&"READY=1"), "{msgs:?}");
    assert_eq!(names.last(), Some(&"STOPPING=1"), "{msgs:?}");
    assert_eq!(names.iter().filter(|m| **m == "READY=1").count(), 1);
    let at = |m: &str| {
        msgs.iter()
            .find(|(_, x)| x == m)
            .map(|(t, _)| *t)
            .unwrap_or_else(|| panic!("no {m} in {msgs:?}"))
    };
    let (stall, resume) = (at("X_TEST=stall"), at("X_TEST=resume"));
    let pings: Vec<Duration> = msgs
        .iter()
        .filter(|(_, m)| m == "WATCHDOG=1")
        .map(|(t, _)| *t)
        .collect();
    let before = pings.iter().filter(|t| **t < stall).count();
    // Poses already in flight may still ping just after the stall began.
    let during = pings
        .iter()
        .filter(|t| **t > stall + Duration::from_millis(150) && **t < resume)
        .count();
    let after = pings.iter().filter(|t| **t > resume).count();
    assert!(before >= 2, "{msgs:?}");
    assert_eq!(during, 0, "pinged while no pose was fresh: {msgs:?}");
    assert!(after >= 1, "{msgs:?}");
    // One health line per period, structured, on stderr.
    let health: Vec<&str> = err.lines().filter(|l| l.contains(" health ")).collect();
    assert!(health.len() >= 3, "{err}");
    // ... one with no pose during the stall.
    assert!(health.iter().any(|l| l.contains(" fps=0.0 ")), "{err}");
    for key in ["fps=", "dropped=", "inliers=", "latency_p99_ms=", "resets="] {
        assert!(health[0].contains(key), "{key} missing: {}", health[0]);
    }
    // Health also goes to systemd as STATUS=.
    assert!(
        msgs.iter().any(|(_, m)| m.starts_with("STATUS=")),
        "{msgs:?}"
    );
}

#[test]
fn child_sigterm() {
    if !is_child("sigterm") {
        return;
    }
    logging::init("info");
    let cfg = tiny_config();
    let rig = Rig::from_cameras(&cfg.cameras);
    let mut svc = Service::builder()
        .pipeline(PipelineBuilder::from_config(&cfg, &rig).mode(Mode::Realtime))
        .build()
        .unwrap();
    let tum_path = PathBuf::from(std::env::var("TEST_TUM").unwrap());
    let mut tum = TumFileSink::create(&tum_path).unwrap();
    let mut spy = SpySink {
        finished_marker: Some(PathBuf::from(std::env::var("TEST_MARKER").unwrap())),
        ..SpySink::default()
    };
    // Long enough to never end by itself within the test: ~16 min.
    let cam = BlackCamera::new(&rig, 100_000, Duration::from_millis(10));
    let report = svc.run(cam, &mut [&mut tum, &mut spy]).unwrap();
    println!(
        "REPORT published={} signal={}",
        report.published,
        svc.stopped_by().unwrap_or("none")
    );
}

#[test]
fn sigterm_stops_a_long_run_flushes_the_sinks_and_exits_0() {
    let sock_path = temp_path("sigterm.sock");
    let tum = temp_path("sigterm.tum");
    let marker = temp_path("sigterm.finished");
    for p in [&sock_path, &tum, &marker] {
        let _ = std::fs::remove_file(p);
    }
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(15)))
        .unwrap();
    let c = child(
        "sigterm",
        &[
            ("NOTIFY_SOCKET", sock_path.to_str().unwrap()),
            ("TEST_TUM", tum.to_str().unwrap()),
            ("TEST_MARKER", marker.to_str().unwrap()),
        ],
        &[],
    )
    .spawn()
    .unwrap();
    // Running: READY=1 came after the first pose.
    let mut buf = [0u8; 512];
    let n = sock.recv(&mut buf).expect("READY=1 within 15 s");
    assert_eq!(&buf[..n], b"READY=1\n");
    std::thread::sleep(Duration::from_millis(300));
    // SAFETY: kill(2) on our own live child's pid, with a valid signal.
    let r = unsafe { libc::kill(c.id() as libc::pid_t, libc::SIGTERM) };
    assert_eq!(r, 0);
    let (status, out, err, took) = wait_with_deadline(c, Duration::from_secs(10));
    let _ = std::fs::remove_file(&sock_path);
    assert!(status.success(), "{status}\n{out}\n{err}");
    assert!(took < Duration::from_secs(1), "took {took:?} to stop");
    let published: u64 = out
        .lines()
        .find_map(|l| l.split_once("REPORT published=").map(|(_, r)| r))
        .and_then(|r| r.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no report in {out}"));
    assert!(out.contains("signal=SIGTERM"), "{out}");
    assert!(published > 5, "{published}");
    // Flushed: every published pose is in the TUM file, finish() ran.
    let text = std::fs::read_to_string(&tum).unwrap();
    assert_eq!(text.lines().count() as u64, published);
    assert!(text.ends_with('\n'));
    let finished = std::fs::read_to_string(&marker).unwrap();
    assert_eq!(finished.trim().parse::<u64>().unwrap(), published);
    assert!(err.contains("stopping"), "{err}");
    for p in [&tum, &marker] {
        let _ = std::fs::remove_file(p);
    }
}

/// The shipped unit, with ExecStart pointing at the built binary (verify
/// checks that the executable exists; /usr/bin/spherevo does only on
/// an installed system).
#[test]
fn systemd_unit_verifies_clean() {
    let unit = Path::new(env!("CARGO_MANIFEST_DIR")).join("systemd/spherevo.service");
    let text = std::fs::read_to_string(&unit).unwrap();
    assert!(text.contains("ExecStart=/usr/bin/spherevo run --config /etc/spherevo/spherevo.toml"));
    for must in [
        "Type=notify",
        "WatchdogSec=",
        "RemoveIPC=no",
        "Restart=on-failure",
        "SupplementaryGroups=video dialout",
        "AmbientCapabilities=CAP_SYS_NICE",
        "DeviceAllow=char-video4linux rw",
    ] {
        assert!(text.contains(must), "{must}");
    }
    assert!(!text.contains("DynamicUser=yes") && !text.contains("PrivateTmp=yes"));
    let dir = temp_path("unit");
    std::fs::create_dir_all(&dir).unwrap();
    let copy = dir.join("spherevo.service");
    std::fs::write(
        &copy,
        text.replace(
            "ExecStart=/usr/bin/spherevo",
            &format!("ExecStart={}", env!("CARGO_BIN_EXE_spherevo")),
        ),
    )
    .unwrap();
    let out = Command::new("systemd-analyze")
        .arg("verify")
        .arg(&copy)
        .output()
        .expect("systemd-analyze (Debian package systemd) is installed");
    let _ = std::fs::remove_dir_all(&dir);
    let printed = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{printed}");
    assert_eq!(printed.trim(), "", "systemd-analyze verify printed");
}

#[test]
fn install_script_parses() {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/install.sh");
    let st = Command::new("bash")
        .arg("-n")
        .arg(&script)
        .status()
        .unwrap();
    assert!(st.success());
}
