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
//!
//! A bag with `/imu` also gets the camera-IMU calibration
//! ([`crate::pipeline::calibrate_imu`]): `R_rig_imu`, the time offset (searched
//! within `--imu-max-offset-ms`) and the gyro bias, in the table, the JSON's
//! `imu` object and the `[imu]` block of `--out`. In a simulated bag the
//! `[imu]` rotation of its `rig.toml` is the truth (`rotation_error_deg`);
//! its `time_offset_ms` is not (the simulated offset is what is estimated).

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
    /// Largest camera-IMU time offset searched, ms (bags with `/imu`).
    #[arg(long, default_value_t = CalibrateOptions::default().imu.max_offset_ms)]
    pub imu_max_offset_ms: f64,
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
    if !(args.imu_max_offset_ms.is_finite() && (1.0..1000.0).contains(&args.imu_max_offset_ms)) {
        return Err(format!(
            "--imu-max-offset-ms {}: expected 1 to 1000 ms",
            args.imu_max_offset_ms
        )
        .into());
    }
    let mut opts = CalibrateOptions {
        min_rotation_deg: args.min_rotation_deg,
        ..CalibrateOptions::default()
    };
    opts.imu.max_offset_ms = args.imu_max_offset_ms;
    let mut report =
        calibrate(source, &rig, &opts).map_err(|e| format!("{}: {e}", args.bag.display()))?;
    if simulated {
        report.compare_with(&rig);
        if let Some(mount) = &rig_cfg.imu {
            report.compare_imu_with(&mount.r_rig_imu());
        }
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
