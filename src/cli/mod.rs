//! The subcommands of the `spherevo` binary (DESIGN.md, "Command line"),
//! one file each: argument parsing (clap) and the thin glue between the
//! library's stages. `src/main.rs` only dispatches.
//!
//! Conventions: human-readable text on stdout, progress and warnings on
//! stderr, and with `--json` one JSON object as the last line of stdout.
//! Errors are returned as data ([`CliError`]) and printed once by `main`,
//! which exits non-zero.

pub mod feed;
pub mod record;
pub mod run;

/// An error of a subcommand; its message names the file, key or device.
pub type CliError = Box<dyn std::error::Error + Send + Sync>;
