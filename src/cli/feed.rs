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
//! # Damaged bags
//! A bag cut off or with damaged chunks is salvaged (every intact frame set
//! is fed, each skipped part is a warning on stderr) unless `--strict`.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use clap::Args;

use super::CliError;
use crate::bag::{BagReader, Recovery};
use crate::camera::V4l2Output;
use crate::stream::monotonic_ns;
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
    if !active.iter().any(|&a| a) {
        return Err("--devices: every camera is skipped (`-`)".into());
    }
    // Preload the active cameras' images.
    let mut times: Vec<u64> = Vec::new();
    let mut frames: Vec<Vec<GrayImage>> = Vec::new();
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
    eprintln!(
        "spherevo feed: {} frame sets, start_ns={start_ns}, rate {}",
        times.len(),
        args.rate
    );
    let end = args
        .duration
        .map(|d| started + Duration::from_secs_f64(d.max(0.0)));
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
        };
        let e = run(&args).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/flight.mcap"), "{e}");
        let e = run(&FeedArgs { rate: 0.0, ..args })
            .unwrap_err()
            .to_string();
        assert!(e.contains("--rate"), "{e}");
    }
}
