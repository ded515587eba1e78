//! The subcommands of the `spherevo` binary (`docs/contracts.md`, "Command line"),
//! one file each: argument parsing (clap) and the thin glue between the
//! library's stages. `src/main.rs` only dispatches.
//!
//! Conventions: human-readable text on stdout, progress and warnings on
//! stderr, and with `--json` one JSON object as the last line of stdout.
//! Errors are returned as data ([`CliError`]) and printed once by `main`,
//! which exits non-zero.

pub mod calibrate;
pub mod feed;
pub mod plot;
pub mod record;
pub mod replay;
pub mod run;
pub mod sim;

/// An error of a subcommand; its message names the file, key or device.
pub type CliError = Box<dyn std::error::Error + Send + Sync>;

/// Formats an optional number for the human summary.
pub(crate) fn opt(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) => format!("{x:.digits$}"),
        None => "n/a".to_string(),
    }
}
