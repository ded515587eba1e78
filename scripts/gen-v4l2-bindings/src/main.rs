//! Generates the V4L2 bindings that `vendor/v4l2-sys-mit` ships, with the same bindgen
//! version and options as upstream `v4l2-sys-mit` 0.3.0's build script
//! (`Builder::default().header("wrapper.h")`), once per target architecture.
//!
//! Usage: `gen-v4l2-bindings WRAPPER_H OUT_DIR` writes `OUT_DIR/bindings_<arch>.rs` for
//! x86_64 and aarch64. Both take the same architecture-independent UAPI headers (`linux/`,
//! `asm-generic/`: the host's `linux-libc-dev`), so the two files describe one kernel
//! version; aarch64 takes its `asm/` and libc headers from Debian's
//! `linux-libc-dev-arm64-cross` + `libc6-dev-arm64-cross` (`AARCH64_INCLUDES`, set by
//! `scripts/gen-v4l2-bindings.sh`).

use std::path::PathBuf;

struct Target {
    arch: &'static str,
    clang_target: &'static str,
    /// Environment variable with the target's include directories (colon-separated),
    /// searched before nothing else; unset: the host compiler's own.
    includes_env: Option<&'static str>,
}

const TARGETS: &[Target] = &[
    Target { arch: "x86_64", clang_target: "x86_64-unknown-linux-gnu", includes_env: None },
    Target {
        arch: "aarch64",
        clang_target: "aarch64-unknown-linux-gnu",
        includes_env: Some("AARCH64_INCLUDES"),
    },
];

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 3 {
        eprintln!("usage: {} WRAPPER_H OUT_DIR", args[0]);
        std::process::exit(2);
    }
    let wrapper = &args[1];
    let out_dir = PathBuf::from(&args[2]);
    for t in TARGETS {
        let mut builder = bindgen::Builder::default()
            .header(wrapper.as_str())
            .clang_arg(format!("--target={}", t.clang_target));
        if let Some(var) = t.includes_env {
            let dirs = std::env::var(var)
                .unwrap_or_else(|_| panic!("{var} is not set (see gen-v4l2-bindings.sh)"));
            // Only the target's headers: never fall back to the host's asm/ directory.
            builder = builder.clang_arg("-nostdinc");
            for dir in dirs.split(':').filter(|d| !d.is_empty()) {
                builder = builder.clang_arg(format!("-isystem{dir}"));
            }
        }
        let bindings = builder
            .generate()
            .unwrap_or_else(|e| panic!("bindgen failed for {}: {e}", t.arch));
        let path = out_dir.join(format!("bindings_{}.rs", t.arch));
        bindings
            .write_to_file(&path)
            .unwrap_or_else(|e| panic!("writing {}: {e}", path.display()));
        eprintln!("wrote {}", path.display());
    }
}
