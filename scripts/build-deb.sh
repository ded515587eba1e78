#!/usr/bin/env bash
# Builds spherevo's Debian package with cargo-deb ([package.metadata.deb] in Cargo.toml)
# and checks it with lintian (overrides, if any, are explained in debian/).
#
#   scripts/build-deb.sh [--target TRIPLE] [--no-lintian] [--out DIR]
#
# --target: cross-build (e.g. aarch64-unknown-linux-gnu: the linker comes from
# .cargo/config.toml); the package's architecture follows the target (amd64, arm64).
# cargo-deb is installed from crates.io at the pinned version below if missing or
# different. Prints the path of the .deb on its last line.
set -euo pipefail

CARGO_DEB_VERSION=3.8.0

here=$(cd "$(dirname "$0")/.." && pwd)
target=
lint=1
out=$here/target/debian
while [ $# -gt 0 ]; do
    case "$1" in
        --target) target=$2; shift 2 ;;
        --no-lintian) lint=0; shift ;;
        --out) out=$2; shift 2 ;;
        -h|--help) sed -n '2,11p' "$0"; exit 0 ;;
        *) echo "build-deb.sh: unknown option $1" >&2; exit 2 ;;
    esac
done

if [ "$(cargo deb --version 2>/dev/null | awk '{print $NF}')" != "$CARGO_DEB_VERSION" ]; then
    echo "build-deb.sh: installing cargo-deb $CARGO_DEB_VERSION" >&2
    cargo install cargo-deb --version "=$CARGO_DEB_VERSION" --locked >&2
fi

cd "$here"
build=(cargo build --release)
# --strip: the release profile keeps line tables (debug = 1) for profiling; the package
# ships a stripped binary (lintian: unstripped-binary-or-object).
deb=(cargo deb --no-build --strip --output "$out")
if [ -n "$target" ]; then
    build+=(--target "$target")
    deb+=(--target "$target")
fi
"${build[@]}" >&2
mkdir -p "$out"
pkg=$("${deb[@]}" | tail -n 1)
[ -f "$pkg" ] || { echo "build-deb.sh: cargo deb made no package ($pkg)" >&2; exit 1; }

if [ "$lint" -eq 1 ]; then
    if command -v lintian >/dev/null 2>&1; then
        # Errors and warnings fail the build; info and pedantic tags are printed.
        lintian --fail-on error,warning --display-info "$pkg" >&2
    else
        echo "build-deb.sh: lintian missing (apt-get install lintian); package not checked" >&2
    fi
fi
echo "$pkg"
