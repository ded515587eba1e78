//! `spherevo calibrate BAG`: estimates `R_rig_cam` of every camera from
//! motion alone (paper Sec. III-B; the method is in
//! [`crate::pipeline::calibrate`]).
//!
//! The bag's `rig.toml` supplies the intrinsics and camera 0's rotation (the
//! rig frame); the other rotations are estimated. When the bag is simulated
//! (it carries ground truth) its `rig.toml` rotations are the truth, and
//! `rotation_error_deg` compares the estimate with them; otherwise it is
//! `null`. `--out FILE` writes the bag's rig with the estimated rotations;
//! `--json` prints the calibrate object of `docs/contracts.md` as the last stdout line.
//! A damaged bag is salvaged (warnings name what was skipped) unless
//! `--strict`.

use std::path::PathBuf;

use clap::Args;

use crate::bag::BagSource;
use crate::config::Rig;
use crate::pipeline::calibrate::{calibrate, CalibrateOptions, CalibrationReport};

use super::CliError;

#[derive(Args, Debug, Clone)]
pub struct CalibrateArgs {
    /// MCAP bag (its rig.toml gives the intrinsics).
    pub bag: PathBuf,
    /// Writes the rig TOML with the estimated `rotation_rig_cam`.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Prints the calibrate JSON object as the last line of stdout.
    #[arg(long)]
    pub json: bool,
    /// Smallest rotation of a motion (frame pair), degrees.
    #[arg(long, default_value_t = CalibrateOptions::default().min_rotation_deg)]
    pub min_rotation_deg: f64,
    /// Refuses a damaged bag (no footer, a chunk failing its CRC) instead
    /// of salvaging what can be read of it.
    #[arg(long)]
    pub strict: bool,
}

pub fn run(args: &CalibrateArgs) -> Result<CalibrationReport, CliError> {
    if !(args.min_rotation_deg.is_finite() && args.min_rotation_deg > 0.0) {
        return Err(format!(
            "--min-rotation-deg {}: expected a positive angle",
            args.min_rotation_deg
        )
        .into());
    }
    let source = BagSource::open_with(&args.bag, super::replay::recovery(args.strict))?;
    let rig_cfg = source.rig().clone();
    let simulated = source.has_ground_truth();
    let rig = Rig::from_cameras(&rig_cfg.cameras);
    let opts = CalibrateOptions {
        min_rotation_deg: args.min_rotation_deg,
        ..CalibrateOptions::default()
    };
    let mut report =
        calibrate(source, &rig, &opts).map_err(|e| format!("{}: {e}", args.bag.display()))?;
    if simulated {
        report.compare_with(&rig);
    }
    if let Some(p) = &args.out {
        let text = report.calibrated_rig(&rig_cfg).to_toml_string();
        std::fs::write(p, text).map_err(|e| format!("{}: cannot write: {e}", p.display()))?;
    }
    print!("{}", report.to_table());
    if !simulated {
        println!("(no ground truth in the bag: rotation errors are not known)");
    }
    if let Some(p) = &args.out {
        println!("wrote {}", p.display());
    }
    if args.json {
        println!("{}", report.to_json());
    }
    Ok(report)
}
