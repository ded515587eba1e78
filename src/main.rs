//! `spherevo`: the command line (`docs/contracts.md`). Each subcommand is a thin shell
//! over the library; `--json` prints one JSON object as the last stdout line.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use spherevo::config::{Config, RigConfig};
use spherevo::experiment::{self, ExperimentName};

#[derive(Parser)]
#[command(
    name = "spherevo",
    version,
    about = "Visual odometry of a three-camera rig treated as one spherical camera"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Runs the whole pipeline on a bag, or on the built-in synthetic flight.
    Replay(spherevo::cli::replay::ReplayArgs),
    /// Renders a synthetic flight into a bag or a folder of PNGs.
    Sim(spherevo::cli::sim::SimArgs),
    /// Writes a bag's frames into V4L2 output devices (v4l2loopback) at the recorded pace.
    Feed(spherevo::cli::feed::FeedArgs),
    /// Records the cameras into a bag.
    Record(spherevo::cli::record::RecordArgs),
    /// The daemon: V4L2 cameras, trigger, pipeline, publishers.
    Run(spherevo::cli::run::RunArgs),
    /// Estimates every camera's rotation in the rig from motion alone.
    Calibrate(spherevo::cli::calibrate::CalibrateArgs),
    /// Reproduces a figure of the paper on simulated data.
    Experiment {
        /// calib-accuracy, calib-measurements, calib-rotation-variation,
        /// calib-translation-bias, calib-translation-variation, rotation, ratio, translation
        name: ExperimentName,
        #[arg(long, default_value_t = 100)]
        trials: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Rig file (default: the built-in rig, config/rig-uav.toml).
        #[arg(long)]
        rig: Option<PathBuf>,
        /// Worker threads (default: all cores; results do not depend on it).
        #[arg(long)]
        threads: Option<usize>,
        #[arg(long)]
        json: bool,
    },
    /// Times each stage and prints the medians.
    Bench {
        /// Service config (default: the built-in rig with default settings).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Problems to time.
        #[arg(long, default_value_t = 300)]
        problems: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long)]
        json: bool,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("spherevo: error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<(), spherevo::cli::CliError> {
    match cli.command {
        Command::Replay(args) => {
            spherevo::cli::replay::run(&args)?;
            Ok(())
        }
        Command::Sim(args) => {
            spherevo::cli::sim::run(&args)?;
            Ok(())
        }
        Command::Feed(args) => {
            spherevo::cli::feed::run(&args)?;
            Ok(())
        }
        Command::Record(args) => {
            spherevo::cli::record::run(&args)?;
            Ok(())
        }
        Command::Run(args) => {
            spherevo::cli::run::run(&args)?;
            Ok(())
        }
        Command::Calibrate(args) => {
            spherevo::cli::calibrate::run(&args)?;
            Ok(())
        }
        Command::Experiment {
            name,
            trials,
            seed,
            rig,
            threads,
            json,
        } => {
            let rig = match rig {
                Some(p) => RigConfig::load(&p)?,
                None => RigConfig::builtin_uav(),
            };
            if trials == 0 {
                return Err("--trials must be at least 1".into());
            }
            let threads = threads.unwrap_or_else(experiment::runner::default_threads);
            let report = experiment::run(name, &rig, trials, seed, threads)?;
            print!("{}", report.to_table());
            if json {
                println!("{}", report.to_json());
            }
            Ok(())
        }
        Command::Bench {
            config,
            problems,
            seed,
            json,
        } => {
            let cfg = match config {
                Some(p) => Config::load(&p)?,
                None => Config::with_rig(RigConfig::builtin_uav()),
            };
            let b = spherevo::bench::estimator(&cfg, problems.max(1), seed)?;
            println!("{}", b.to_table());
            let fe =
                spherevo::bench::frontend(seed, spherevo::bench::PAIRS, spherevo::bench::REPS)?;
            println!("{}", fe.to_table());
            let fs = spherevo::bench::frame_set(&cfg, seed, 300, 3)?;
            println!("{}", fs.to_table());
            if json {
                println!(
                    "{}",
                    serde_json::json!({
                        "estimator": b.to_json(),
                        "frontend": fe.to_json(),
                        "frame_set_ms": fs.frame_set_ms.median,
                    })
                );
            }
            Ok(())
        }
    }
}
