//! `spherevo record --config FILE --out BAG`: records the configured cameras
//! (V4L2, assembled into frame sets by `[trigger]`) into a bag that
//! `spherevo replay` reads; the config's cameras become the bag's `rig.toml`.
//!
//! Only complete sets are written (a bag's frame set has every camera);
//! sets missing a camera are counted. Stops on SIGINT/SIGTERM, after
//! `--frames` sets or `--duration` seconds, and always finishes the bag
//! (summary and indexes) so it opens.
//!
//! Crash safety: the bag's writer puts the rig and channels at the start and
//! syncs every frame set as its own chunk before taking the next one
//! ([`BagWriter`]), so a recorder killed without finishing (SIGKILL, power
//! loss) leaves a bag that `replay`, `calibrate` and `feed` salvage: every
//! frame set but the one being written. Measured cost: one `fdatasync` per
//! frame set, 92 us each on the build machine's ext4 (virtio disk), no
//! change in `sim --out` throughput within noise.

use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use clap::Args;

use super::CliError;
use crate::bag::BagWriter;
use crate::camera::{CameraSource, CaptureOptions};
use crate::config::{Config, RigConfig};
use crate::pipeline::FrameSource;
use crate::track::ImageView;

#[derive(Args, Debug, Clone)]
pub struct RecordArgs {
    /// Service configuration (cameras and `[trigger]`).
    #[arg(long)]
    pub config: PathBuf,
    /// The bag to write (MCAP).
    #[arg(long)]
    pub out: PathBuf,
    /// Stop after this many frame sets.
    #[arg(long)]
    pub frames: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Print a JSON summary as the last line of stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: &RecordArgs) -> Result<serde_json::Value, CliError> {
    let cfg = Config::load(&args.config)?;
    let rig = RigConfig {
        cameras: cfg.cameras.clone(),
        imu: None,
    };
    let mut writer = BagWriter::create(&args.out, &rig)?;
    let mut source = CameraSource::start(
        &cfg.cameras,
        &cfg.trigger,
        CaptureOptions::from_trigger(&cfg.trigger),
    )
    .map_err(|e| format!("{}: {e}", args.config.display()))?;
    let stop = source.stop_handle();
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(sig, stop.clone())
            .map_err(|e| format!("cannot install the signal handler: {e}"))?;
    }
    // The source blocks until a set is ready: a timer sets the stop flag.
    let started = Instant::now();
    if let Some(d) = args.duration {
        let stop = stop.clone();
        let d = Duration::from_secs_f64(d.max(0.0));
        std::thread::spawn(move || {
            std::thread::sleep(d);
            stop.store(true, Ordering::Relaxed);
        });
    }
    let mut written = 0u64;
    let mut incomplete = 0u64;
    let mut error: Option<CliError> = None;
    while args.frames.is_none_or(|n| written < n) {
        let Some(next) = source.next_frame_set() else {
            break;
        };
        let set = match next {
            Ok(s) => s,
            Err(e) => {
                error = Some(e.to_string().into());
                break;
            }
        };
        let complete = set
            .images
            .iter()
            .zip(&rig.cameras)
            .all(|(i, c)| i.width() == c.width as usize && i.height() == c.height as usize);
        if complete {
            let views: Vec<ImageView<'_>> = set.images.iter().map(|i| i.view()).collect();
            if let Err(e) = writer.write_frame_set(set.timestamp_ns, &views, None) {
                error = Some(e.into());
                break;
            }
            written += 1;
        } else {
            incomplete += 1;
        }
        for (k, img) in set.images.into_iter().enumerate() {
            source.recycle(k, img);
        }
    }
    source.shutdown();
    let cameras = source.camera_stats();
    let assembly = source.assembly_stats();
    let finished = writer.finish();
    if let Some(e) = error {
        return Err(e);
    }
    finished?;
    let summary = serde_json::json!({
        "bag": args.out.display().to_string(),
        "frame_sets": written,
        "incomplete_skipped": incomplete,
        "wall_s": started.elapsed().as_secs_f64(),
        "assembly": {
            "complete": assembly.complete,
            "degraded": assembly.degraded,
            "dropped": assembly.dropped,
            "frames_discarded": assembly.frames_discarded,
        },
        "cameras": cameras.iter().map(|c| c.to_json()).collect::<Vec<_>>(),
    });
    println!(
        "recorded {written} frame sets into {} ({incomplete} incomplete sets skipped)",
        args.out.display()
    );
    for c in &cameras {
        println!(
            "  {} ({}): captured {}, dropped {}, opens {}, failures {}",
            c.name,
            c.device,
            c.captured,
            c.driver_dropped + c.queue_dropped,
            c.opens,
            c.failures
        );
    }
    if args.json {
        println!("{summary}");
    }
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_config_is_an_error_naming_it() {
        let args = RecordArgs {
            config: PathBuf::from("/nonexistent/spherevo.toml"),
            out: std::env::temp_dir().join("spherevo-record-test.mcap"),
            frames: Some(1),
            duration: Some(0.1),
            json: false,
        };
        let e = run(&args).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/spherevo.toml"), "{e}");
    }
}
