//! `spherevo feed BAG --devices A,B,C [--loop] [--rate X]`: plays a bag's
//! camera images into V4L2 output devices (v4l2loopback) at the recorded
//! pace, so `spherevo run` / `record` can capture them as live cameras.
//!
//! Camera `i` of the bag goes to the `i`-th device; `-` skips a camera (one
//! feeder per camera can then be stopped and restarted on its own).
//!
//! # Pace
//! Frame `i` of loop `l` is due at
//! `start + (l * loop_len + (t_i - t_0)) / rate` on `CLOCK_MONOTONIC`, where
//! `loop_len` is the bag's span plus one frame interval. The schedule is
//! absolute: a frame more than two intervals late is skipped (counted), never
//! written late, so a slow machine keeps the recorded timing. Feeders given
//! the same `--start-ns` play in step; one started later (or restarted)
//! joins the others at the frame that is due.
//!
//! # Outages (fault injection for tests)
//! `--outage CAM:FROM:TO` closes camera `CAM`'s device from `FROM` to `TO`
//! seconds after the start and reopens it then, as a camera (or its
//! feeder) that vanishes and comes back; the report gives the actual close
//! and reopen times on `CLOCK_MONOTONIC`, the time base of the captures.
//!
//! # The autopilot's IMU (`--mavlink URL`)
//! With `--mavlink serial:DEV[:BAUD]|udpout:HOST:PORT|udpin:ADDR:PORT` the
//! feeder also plays the autopilot on that link
//! ([`crate::publish::autopilot_tx`]): HIGHRES_IMU at `--imu-rate` Hz paced
//! with the frames (a sample at bag time `t` is sent when a frame at `t`
//! would be due, stamped with that due time on this process's
//! `CLOCK_MONOTONIC`), TIMESYNC answered on the same clock, a 1 Hz
//! HEARTBEAT. A bag played at its recorded pace (`--rate 1`) that has an
//! `/imu` channel plays its own samples. Otherwise (no `/imu`, or another
//! rate: a flight played faster turns faster, which recorded samples cannot
//! show) the samples are synthesised (`sim::imu::synthesize`, ideal sensor)
//! from the bag's ground truth (`/rig/ground_truth`, simulated bags): positions by a
//! Catmull-Rom spline through the frame sets', rotations by slerp, played at
//! `--rate` (the flight played twice as fast turns twice as fast), the IMU
//! frame the body FRD frame of `[publish.mavlink]`'s default mounting
//! unless the bag's rig file has an `[imu]` block. `--devices` may then skip
//! every camera (`-,-,-`): the IMU alone, from the host of a HIL guest.
//!
//! # Damaged bags
//! A bag cut off or with damaged chunks is salvaged (every intact frame set
//! is fed, each skipped part is a warning on stderr) unless `--strict`.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use clap::Args;

use super::CliError;
use nalgebra::{Isometry3, Rotation3, Translation3};

use crate::bag::{BagReader, Recovery};
use crate::camera::V4l2Output;
use crate::publish::autopilot_tx::{AutopilotTx, AutopilotTxStats};
use crate::publish::MavlinkConfig;
use crate::sim::imu::{synthesize, ImuNoise, ImuSpec};
use crate::sim::trajectory::Trajectory;
use crate::stream::{monotonic_ns, ImuSample};
use crate::track::GrayImage;

/// Largest amount of image data held in memory (the bag is preloaded so a
/// loop costs no decoding).
const MAX_PRELOAD_BYTES: usize = 1 << 30;

#[derive(Args, Debug, Clone)]
pub struct FeedArgs {
    /// The bag to play (`/cam{i}/image` topics).
    pub bag: PathBuf,
    /// Output devices, one per camera of the bag, comma-separated; `-` skips a camera.
    #[arg(long, value_delimiter = ',', required = true)]
    pub devices: Vec<String>,
    /// Play the bag again and again.
    #[arg(long = "loop")]
    pub looped: bool,
    /// Speed factor (2 = twice the recorded rate).
    #[arg(long, default_value_t = 1.0)]
    pub rate: f64,
    /// CLOCK_MONOTONIC time (ns) at which the bag's first frame plays, so
    /// several feeders play in step (default: now).
    #[arg(long)]
    pub start_ns: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Close camera CAM's device from FROM to TO seconds after the start
    /// (`CAM:FROM:TO`, repeatable): a camera that vanishes and comes back.
    #[arg(long, value_parser = parse_outage)]
    pub outage: Vec<Outage>,
    /// Print a JSON summary as the last line of stdout.
    #[arg(long)]
    pub json: bool,
    /// Refuses a damaged bag (no footer, a chunk failing its CRC) instead
    /// of salvaging what can be read of it.
    #[arg(long)]
    pub strict: bool,
    /// Also play the autopilot on this MAVLink link: the IMU as HIGHRES_IMU,
    /// TIMESYNC answers, HEARTBEAT (`serial:DEV[:BAUD]`, `udpout:HOST:PORT`,
    /// `udpin:ADDR:PORT`).
    #[arg(long)]
    pub mavlink: Option<String>,
    /// HIGHRES_IMU rate with `--mavlink`, Hz.
    #[arg(long, default_value_t = 200.0)]
    pub imu_rate: f64,
}

/// `--outage CAM:FROM:TO`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outage {
    pub camera: usize,
    pub from_s: f64,
    pub to_s: f64,
}

/// Parses `CAM:FROM:TO` (camera index, seconds after the start).
pub fn parse_outage(text: &str) -> Result<Outage, String> {
    let bad = || format!("`{text}`: expected CAM:FROM:TO, e.g. 1:8:14 (camera, seconds)");
    let f: Vec<&str> = text.split(':').collect();
    let [cam, from, to] = f.as_slice() else {
        return Err(bad());
    };
    let camera = cam.trim().parse().map_err(|_| bad())?;
    let from_s: f64 = from.trim().parse().map_err(|_| bad())?;
    let to_s: f64 = to.trim().parse().map_err(|_| bad())?;
    if !(from_s.is_finite() && to_s.is_finite() && from_s >= 0.0 && to_s > from_s) {
        return Err(bad());
    }
    Ok(Outage {
        camera,
        from_s,
        to_s,
    })
}

/// What a feed wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct FeedReport {
    pub devices: Vec<String>,
    /// Frames written per camera (0 for skipped cameras).
    pub written: Vec<u64>,
    /// Frame sets skipped because they were already late.
    pub skipped_late: u64,
    pub loops: u64,
    pub wall_s: f64,
    /// `CLOCK_MONOTONIC` ns at which bag time `t0_ns` played (loop 0).
    pub start_ns: u64,
    /// The bag's first timestamp and the loop length (span + one interval).
    pub t0_ns: u64,
    pub loop_len_ns: u64,
    pub rate: f64,
    /// `(camera, closed_ns, reopened_ns)` of each outage that happened.
    pub outages: Vec<(usize, u64, Option<u64>)>,
    /// With `--mavlink`: what the fake autopilot sent and heard.
    pub imu: Option<AutopilotTxStats>,
    /// IMU samples skipped because they were already late.
    pub imu_skipped_late: u64,
}

impl FeedReport {
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "devices": self.devices,
            "written": self.written,
            "skipped_late": self.skipped_late,
            "loops": self.loops,
            "wall_s": self.wall_s,
            "start_ns": self.start_ns,
            "t0_ns": self.t0_ns,
            "loop_len_ns": self.loop_len_ns,
            "rate": self.rate,
            "imu": self.imu.map(|s| serde_json::json!({
                "sent": s.imu_sent,
                "skipped_late": self.imu_skipped_late,
                "timesync_answered": s.timesync_answered,
                "interval_requests": s.interval_requests,
                "highres_interval_us": s.highres_interval_us,
            })),
            "outages": self.outages.iter().map(|&(camera, closed_ns, reopened_ns)| {
                serde_json::json!({
                    "camera": camera,
                    "closed_ns": closed_ns,
                    "reopened_ns": reopened_ns,
                })
            }).collect::<Vec<_>>(),
        })
    }
}

/// When frame `offset_ns` (since the bag's first frame) of loop `l` is due.
pub fn due_ns(start_ns: u64, loop_index: u64, loop_len_ns: u64, offset_ns: u64, rate: f64) -> u64 {
    let bag_ns = loop_index as f64 * loop_len_ns as f64 + offset_ns as f64;
    start_ns.saturating_add((bag_ns / rate) as u64)
}

pub fn run(args: &FeedArgs) -> Result<FeedReport, CliError> {
    if !(args.rate.is_finite() && args.rate > 0.0 && args.rate <= 100.0) {
        return Err(format!("--rate: expected a factor in (0, 100], got {}", args.rate).into());
    }
    let recovery = super::replay::recovery(args.strict);
    let reader = BagReader::open_with(&args.bag, recovery)?;
    if let Some(note) = reader.salvage_note() {
        eprintln!("spherevo: warning: {}: {note}", args.bag.display());
    }
    let rig = reader.rig().clone();
    if args.devices.len() != rig.cameras.len() {
        return Err(format!(
            "--devices: {} has {} cameras ({}), {} devices given (use `-` to skip a camera)",
            args.bag.display(),
            rig.cameras.len(),
            rig.cameras
                .iter()
                .map(|c| c.name.as_str())
                .collect::<Vec<_>>()
                .join(", "),
            args.devices.len()
        )
        .into());
    }
    let active: Vec<bool> = args.devices.iter().map(|d| d.trim() != "-").collect();
    if let Some(o) = args
        .outage
        .iter()
        .find(|o| !active.get(o.camera).copied().unwrap_or(false))
    {
        return Err(format!("--outage: camera {} is not fed", o.camera).into());
    }
    if !active.iter().any(|&a| a) && args.mavlink.is_none() {
        return Err("--devices: every camera is skipped (`-`) and no --mavlink".into());
    }
    if !(args.imu_rate.is_finite() && args.imu_rate >= 1.0 && args.imu_rate <= 2000.0) {
        return Err(format!("--imu-rate: expected 1..=2000 Hz, got {}", args.imu_rate).into());
    }
    // Preload the active cameras' images.
    let mut times: Vec<u64> = Vec::new();
    let mut frames: Vec<Vec<GrayImage>> = Vec::new();
    let mut truth: Vec<Option<Isometry3<f64>>> = Vec::new();
    let mut recorded_imu: Vec<ImuSample> = Vec::new();
    let mut bytes = 0usize;
    let mut sets = reader.frame_sets()?;
    for rec in sets.by_ref() {
        let rec = match rec {
            Err(e) if recovery == Recovery::Salvage && e.is_recoverable() => {
                eprintln!("spherevo: warning: {e}");
                continue;
            }
            r => r?,
        };
        let imgs: Vec<GrayImage> = rec
            .images
            .into_iter()
            .zip(&active)
            .map(|(img, &a)| if a { img } else { GrayImage::new(0, 0) })
            .collect();
        bytes += imgs.iter().map(|i| i.data().len()).sum::<usize>();
        if bytes > MAX_PRELOAD_BYTES {
            return Err(format!(
                "{}: the active cameras' images exceed {} MiB; feed fewer cameras per process",
                args.bag.display(),
                MAX_PRELOAD_BYTES >> 20
            )
            .into());
        }
        times.push(rec.timestamp_ns);
        truth.push(rec.ground_truth);
        recorded_imu.extend_from_slice(&rec.imu);
        frames.push(imgs);
    }
    if sets.skipped_frame_sets() > 0 {
        eprintln!(
            "spherevo: warning: {}: recovered {} frame sets, {} lost to damage",
            args.bag.display(),
            times.len(),
            sets.skipped_frame_sets()
        );
    }
    if times.is_empty() {
        return Err(format!("{}: the bag has no frame sets", args.bag.display()).into());
    }
    let t0 = times[0];
    let span = times[times.len() - 1] - t0;
    let interval = if times.len() > 1 {
        (span / (times.len() as u64 - 1)).max(1)
    } else {
        (1e9 / rig.cameras[0].fps) as u64
    };
    let loop_len = span + interval;
    let late_ns = (2.0 * interval as f64 / args.rate) as u64;
    let imu_samples = match &args.mavlink {
        None => Vec::new(),
        Some(_) => imu_of_bag(
            &args.bag,
            &rig,
            &times,
            &truth,
            &recorded_imu,
            loop_len,
            args,
        )?,
    };

    let mut outputs: Vec<Option<V4l2Output>> = Vec::with_capacity(active.len());
    for (k, dev) in args.devices.iter().enumerate() {
        outputs.push(if active[k] {
            let c = &rig.cameras[k];
            Some(V4l2Output::open(
                std::path::Path::new(dev.trim()),
                c.width,
                c.height,
            )?)
        } else {
            None
        });
    }

    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(sig, stop.clone())
            .map_err(|e| format!("cannot install the signal handler: {e}"))?;
    }
    let started = Instant::now();
    let start_ns = args.start_ns.unwrap_or_else(monotonic_ns);
    let end = args
        .duration
        .map(|d| started + Duration::from_secs_f64(d.max(0.0)));
    let imu_thread = match &args.mavlink {
        None => None,
        Some(url) => {
            let tx = AutopilotTx::open(url).map_err(|e| format!("--mavlink: {e}"))?;
            let plan = ImuPlan {
                samples: imu_samples,
                start_ns,
                loop_len_ns: (loop_len as f64 / args.rate) as u64,
                looped: args.looped,
                end,
            };
            let stop = stop.clone();
            Some(std::thread::spawn(move || plan.play(tx, &stop)))
        }
    };
    eprintln!(
        "spherevo feed: {} frame sets, start_ns={start_ns}, rate {}",
        times.len(),
        args.rate
    );
    let mut report = FeedReport {
        devices: args.devices.clone(),
        written: vec![0; active.len()],
        skipped_late: 0,
        loops: 0,
        wall_s: 0.0,
        start_ns,
        t0_ns: t0,
        loop_len_ns: loop_len,
        rate: args.rate,
        outages: Vec::new(),
        imu: None,
        imu_skipped_late: 0,
    };
    let outage_ns = |o: &Outage| {
        (
            start_ns + (o.from_s * 1e9) as u64,
            start_ns + (o.to_s * 1e9) as u64,
        )
    };
    // A feeder started after `start_ns` (a restart) joins at the current loop.
    let now = monotonic_ns();
    let mut loop_index = if now > start_ns && args.looped {
        ((now - start_ns) as f64 * args.rate / loop_len as f64) as u64
    } else {
        0
    };
    'outer: loop {
        for (i, &t) in times.iter().enumerate() {
            if stop.load(Ordering::Relaxed) || end.is_some_and(|e| Instant::now() >= e) {
                break 'outer;
            }
            let due = due_ns(start_ns, loop_index, loop_len, t - t0, args.rate);
            let now = monotonic_ns();
            if now > due + late_ns {
                report.skipped_late += 1;
                continue;
            }
            if due > now {
                // Sleep in slices so a signal stops the feeder promptly.
                let mut left = Duration::from_nanos(due - now);
                while !left.is_zero() && !stop.load(Ordering::Relaxed) {
                    let s = left.min(Duration::from_millis(50));
                    std::thread::sleep(s);
                    left -= s;
                }
                if stop.load(Ordering::Relaxed) {
                    break 'outer;
                }
            }
            let now = monotonic_ns();
            for (k, out) in outputs.iter_mut().enumerate() {
                if !active[k] {
                    continue;
                }
                let down = args.outage.iter().any(|o| {
                    let (a, b) = outage_ns(o);
                    o.camera == k && (a..b).contains(&now)
                });
                if down {
                    if out.take().is_some() {
                        eprintln!("spherevo feed: camera {k}: outage, device closed");
                        report.outages.push((k, monotonic_ns(), None));
                    }
                    continue;
                }
                if out.is_none() {
                    let c = &rig.cameras[k];
                    let dev = std::path::Path::new(args.devices[k].trim());
                    *out = Some(V4l2Output::open(dev, c.width, c.height)?);
                    if let Some(o) = report.outages.iter_mut().rev().find(|o| o.0 == k) {
                        o.2 = Some(monotonic_ns());
                    }
                    eprintln!("spherevo feed: camera {k}: device reopened");
                }
                if let Some(out) = out {
                    out.write_frame(frames[i][k].view())?;
                    report.written[k] += 1;
                }
            }
        }
        report.loops += 1;
        loop_index += 1;
        if !args.looped {
            break;
        }
    }
    if let Some(t) = imu_thread {
        // The frames are done: the IMU stops with them.
        stop.store(true, Ordering::Relaxed);
        let (stats, late) = t
            .join()
            .map_err(|_| "the IMU thread of --mavlink panicked".to_string())?;
        report.imu = Some(stats);
        report.imu_skipped_late = late;
    }
    report.wall_s = started.elapsed().as_secs_f64();
    println!(
        "fed {} frame sets of {} into {} ({} loops, {} skipped late, {:.1} s)",
        report.written.iter().max().copied().unwrap_or(0),
        args.bag.display(),
        args.devices.join(","),
        report.loops,
        report.skipped_late,
        report.wall_s
    );
    if args.json {
        println!("{}", report.to_json());
    }
    Ok(report)
}

/// The flight of the bag's ground truth, in played time (`--rate`):
/// Catmull-Rom positions, slerped rotations, extrapolated at both ends.
struct GroundTruthFlight {
    /// Played seconds since the first frame set.
    times_s: Vec<f64>,
    poses: Vec<Isometry3<f64>>,
}

impl Trajectory for GroundTruthFlight {
    fn pose_at(&self, t_s: f64) -> Isometry3<f64> {
        let n = self.times_s.len();
        let i = match self.times_s.partition_point(|&x| x <= t_s) {
            0 => 0,
            k => (k - 1).min(n - 2),
        };
        let (t0, t1) = (self.times_s[i], self.times_s[i + 1]);
        let u = if t1 > t0 { (t_s - t0) / (t1 - t0) } else { 0.0 };
        let p = |k: usize| self.poses[k].translation.vector;
        let (p1, p2) = (p(i), p(i + 1));
        let r = |u: f64| {
            let (a, b) = (self.poses[i].rotation, self.poses[i + 1].rotation);
            a * (a.inverse() * b).powf(u)
        };
        if !(0.0..=1.0).contains(&u) {
            // Beyond the ends: on at the end segment's velocity and rate,
            // so the loop's tail (one frame interval) has no false jolt.
            return Isometry3::from_parts(Translation3::from(p1 + (p2 - p1) * u), r(u));
        }
        // Catmull-Rom; the end tangents match the extrapolation above.
        let p0 = if i == 0 { 2.0 * p1 - p2 } else { p(i - 1) };
        let p3 = if i + 2 >= n { 2.0 * p2 - p1 } else { p(i + 2) };
        let (u2, u3) = (u * u, u * u * u);
        let pos = 0.5
            * ((2.0 * p1)
                + (p2 - p0) * u
                + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * u2
                + (3.0 * p1 - p0 - 3.0 * p2 + p3) * u3);
        Isometry3::from_parts(Translation3::from(pos), r(u))
    }

    fn duration_s(&self) -> Option<f64> {
        self.times_s.last().copied()
    }
}

/// The IMU samples of one loop, stamped in played ns since the first frame
/// set: the bag's own `/imu` when it has one and plays at its recorded pace,
/// else synthesised from the ground truth (module doc).
fn imu_of_bag(
    bag: &std::path::Path,
    rig: &crate::rig_file::RigConfig,
    times: &[u64],
    truth: &[Option<Isometry3<f64>>],
    recorded: &[ImuSample],
    loop_len_ns: u64,
    args: &FeedArgs,
) -> Result<Vec<ImuSample>, CliError> {
    if !recorded.is_empty() && args.rate == 1.0 {
        let t0 = times[0];
        return Ok(recorded
            .iter()
            .filter(|s| s.timestamp_ns >= t0 && s.timestamp_ns - t0 < loop_len_ns)
            .map(|s| ImuSample {
                timestamp_ns: s.timestamp_ns - t0,
                ..*s
            })
            .collect());
    }
    let poses: Option<Vec<Isometry3<f64>>> = truth.iter().copied().collect();
    let poses = match poses {
        Some(p) if p.len() >= 2 => p,
        _ => {
            return Err(format!(
                "--mavlink: {} has no ground truth on every frame set to synthesise the IMU from                  (a simulated bag has it)",
                bag.display()
            )
            .into())
        }
    };
    let t0 = times[0];
    let flight = GroundTruthFlight {
        times_s: times
            .iter()
            .map(|&t| (t - t0) as f64 * 1e-9 / args.rate)
            .collect(),
        poses,
    };
    let r_rig_imu = match &rig.imu {
        Some(m) => m.r_rig_imu(),
        None => {
            let rows = MavlinkConfig::default().rotation_body_rig;
            Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_fn(|r, c| rows[r][c]))
                .transpose()
        }
    };
    let spec = ImuSpec {
        rate_hz: args.imu_rate,
        r_rig_imu,
        noise: ImuNoise::ideal(),
        time_offset_s: 0.0,
        seed: 1,
    };
    let end_s = loop_len_ns as f64 * 1e-9 / args.rate;
    let mut samples = synthesize(&flight, &spec, 0.0, end_s);
    // One loop: [0, loop_len) in played time.
    samples.retain(|s| (s.timestamp_ns as f64) < end_s * 1e9);
    Ok(samples)
}

/// The IMU's schedule (played ns since `start_ns`, looped).
struct ImuPlan {
    samples: Vec<ImuSample>,
    start_ns: u64,
    loop_len_ns: u64,
    looped: bool,
    end: Option<Instant>,
}

impl ImuPlan {
    /// Sends every sample when due; the stats and the count skipped late.
    fn play(self, mut tx: AutopilotTx, stop: &AtomicBool) -> (AutopilotTxStats, u64) {
        let mut late = 0u64;
        let mut errors = 0u64;
        let now = monotonic_ns();
        let mut loop_index = if now > self.start_ns && self.looped && self.loop_len_ns > 0 {
            (now - self.start_ns) / self.loop_len_ns
        } else {
            0
        };
        'outer: loop {
            for s in &self.samples {
                if stop.load(Ordering::Relaxed) || self.end.is_some_and(|e| Instant::now() >= e) {
                    break 'outer;
                }
                let due = self.start_ns + loop_index * self.loop_len_ns + s.timestamp_ns;
                let now = monotonic_ns();
                if now > due + 50_000_000 {
                    late += 1;
                    continue;
                }
                // Sleep in slices so a stop is prompt.
                let mut now = now;
                while now < due && !stop.load(Ordering::Relaxed) {
                    std::thread::sleep(
                        Duration::from_nanos(due - now).min(Duration::from_millis(50)),
                    );
                    now = monotonic_ns();
                }
                if tx.send_imu(s, due).is_err() {
                    errors += 1;
                }
            }
            loop_index += 1;
            if !self.looped {
                break;
            }
        }
        if errors > 0 {
            eprintln!("spherevo feed: --mavlink: {errors} IMU messages could not be queued");
        }
        tx.close();
        (tx.stats(), late)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_follows_the_recorded_pace_and_rate() {
        let s = 1_000_000_000;
        assert_eq!(due_ns(s, 0, 10_000, 0, 1.0), s);
        assert_eq!(due_ns(s, 0, 10_000, 3_000, 1.0), s + 3_000);
        assert_eq!(due_ns(s, 2, 10_000, 3_000, 1.0), s + 23_000);
        assert_eq!(due_ns(s, 0, 10_000, 3_000, 2.0), s + 1_500);
    }

    #[test]
    fn outages_parse_and_reject_garbage() {
        assert_eq!(
            parse_outage("1:8:14.5"),
            Ok(Outage {
                camera: 1,
                from_s: 8.0,
                to_s: 14.5
            })
        );
        for bad in ["1:8", "x:1:2", "1:5:4", "1:-1:2", "1:2:nan", ""] {
            assert!(parse_outage(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn errors_name_the_bag_and_the_flag() {
        let args = FeedArgs {
            bag: PathBuf::from("/nonexistent/flight.mcap"),
            devices: vec!["/dev/video0".into()],
            looped: false,
            rate: 1.0,
            start_ns: None,
            duration: None,
            outage: vec![],
            json: false,
            strict: false,
            mavlink: None,
            imu_rate: 200.0,
        };
        let e = run(&args).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/flight.mcap"), "{e}");
        let e = run(&FeedArgs { rate: 0.0, ..args })
            .unwrap_err()
            .to_string();
        assert!(e.contains("--rate"), "{e}");
    }
}
