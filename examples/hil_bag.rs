//! Bag helpers of the hardware-in-the-loop harness (`hil-tests/run`):
//! - `hil_bag render OUT.mcap FRAMES`: the built-in rendered flight into a bag
//!   (`/cam{i}/image` plus `/rig/ground_truth`), for builds without `sim`;
//! - `hil_bag gt BAG OUT.tum`: a bag's ground truth as a TUM file (bag time).

use std::path::Path;
use std::process::ExitCode;

use spherevo::bag::{BagReader, BagWriter};
use spherevo::config::RigConfig;
use spherevo::pipeline::{FrameSource, RenderedSource, TumWriter};

type Error = Box<dyn std::error::Error>;

fn render(out: &Path, frames: u64) -> Result<(), Error> {
    let mut src = RenderedSource::builtin_flight(0, frames);
    let mut w = BagWriter::create(out, &RigConfig::builtin_uav())?;
    while let Some(set) = src.next_frame_set() {
        let set = set?;
        let views: Vec<_> = set.images.iter().map(|i| i.view()).collect();
        w.write_frame_set(set.timestamp_ns, &views, set.ground_truth.as_ref())?;
    }
    let n = w.finish()?;
    println!("wrote {n} frame sets into {}", out.display());
    Ok(())
}

fn ground_truth(bag: &Path, out: &Path) -> Result<(), Error> {
    let reader = BagReader::open(bag)?;
    let file = std::fs::File::create(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let mut tum = TumWriter::new(std::io::BufWriter::new(file));
    let mut n = 0;
    for rec in reader.frame_sets()? {
        let rec = rec?;
        if let Some(gt) = rec.ground_truth {
            tum.write(rec.timestamp_ns, &gt)?;
            n += 1;
        }
    }
    tum.flush()?;
    if n == 0 {
        return Err(format!("{}: no ground truth in the bag", bag.display()).into());
    }
    println!("wrote {n} ground-truth poses into {}", out.display());
    Ok(())
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let result = match args
        .iter()
        .map(String::as_str)
        .collect::<Vec<_>>()
        .as_slice()
    {
        ["render", out, frames] => match frames.parse::<u64>() {
            Ok(n) if n > 0 => render(Path::new(out), n),
            _ => Err("FRAMES must be a positive integer".into()),
        },
        ["gt", bag, out] => ground_truth(Path::new(bag), Path::new(out)),
        _ => Err("usage: hil_bag render OUT.mcap FRAMES | hil_bag gt BAG OUT.tum".into()),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("hil_bag: {e}");
            ExitCode::FAILURE
        }
    }
}
