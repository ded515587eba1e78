//! Helpers shared by the CLI integration tests: the built binary, a
//! per-process temp folder, the success / refusal checks on its output, and a
//! small rig for bag tests.
#![allow(dead_code)] // each test binary uses its own subset

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The `spherevo` binary built for these tests.
pub fn spherevo() -> Command {
    Command::new(env!("CARGO_BIN_EXE_spherevo"))
}

pub fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("spherevo-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

pub fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "exit {:?}\nstdout: {}\nstderr: {}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone()).unwrap()
}

/// A refused command: exit 1 (an error, not a panic's 101), a message that
/// names `what`.
pub fn refused(out: &Output, what: &str) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(stderr.contains(what), "expected `{what}` in: {stderr}");
    stderr
}

/// The RMSE evo (PyPI, installed by the test command) gives `est`
/// against `gt`: `align` is evo's alignment flag (`-a` rigid, `-as` with
/// scale).
pub fn evo_ape_rmse(gt: &Path, est: &Path, align: &str) -> f64 {
    let evo = Command::new("evo_ape")
        .args(["tum"])
        .arg(gt)
        .arg(est)
        .args([align, "--no_warnings"])
        .output()
        .expect("evo_ape not found: `pip install evo` (scripts/test installs it)");
    let text = String::from_utf8_lossy(&evo.stdout);
    assert!(
        evo.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&evo.stderr)
    );
    text.lines()
        .find_map(|l| l.trim().strip_prefix("rmse"))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("no rmse in evo's output: {text}"))
}

/// The built-in rig with 32 x 24 images (principal points moved inside).
pub fn tiny_rig() -> spherevo::config::RigConfig {
    let mut rig = spherevo::config::RigConfig::builtin_uav();
    for c in &mut rig.cameras {
        c.width = 32;
        c.height = 24;
        c.cx = 16.0;
        c.cy = 12.0;
    }
    rig
}
