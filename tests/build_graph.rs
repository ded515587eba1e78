//! The default build needs nothing but the Rust toolchain: no crate that runs bindgen
//! (libclang) or links libudev may enter the normal or build dependency graph.
//! `vendor/README.md` says how the graph was cleared of them.

use std::process::Command;

/// Crates whose presence means a build needs a system library beyond libc.
const FORBIDDEN: &[&str] = &["bindgen", "clang-sys", "libudev-sys", "libudev"];

#[test]
fn default_build_graph_has_no_bindgen_and_no_libudev() {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(&cargo)
        .args([
            "tree",
            "--offline",
            "-e",
            "normal,build",
            "--prefix",
            "none",
            "--manifest-path",
        ])
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.toml"))
        .output()
        .expect("running cargo tree");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "cargo tree failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The graph is not empty: the check reads what it thinks it reads.
    assert!(
        text.lines().any(|l| l.starts_with("nalgebra ")),
        "unexpected cargo tree output:\n{text}"
    );
    let offending: Vec<&str> = text
        .lines()
        .filter(|line| {
            let name = line.split_whitespace().next().unwrap_or("");
            FORBIDDEN.contains(&name)
        })
        .collect();
    assert!(
        offending.is_empty(),
        "crates that need libclang or libudev at build time are back in the default build graph: \
         {offending:?} (see vendor/README.md)"
    );
}
