#!/usr/bin/env bash
# Regenerates the V4L2 bindings shipped in vendor/v4l2-sys-mit (x86_64 and aarch64) from the
# kernel's UAPI headers, with the bindgen version upstream v4l2-sys-mit uses. Only needed when
# the kernel headers or the v4l crate change; the spherevo build itself never runs bindgen.
# Needs (Debian): libclang-dev, linux-libc-dev, linux-libc-dev-arm64-cross, libc6-dev-arm64-cross.
set -euo pipefail
cd "$(dirname "$0")/.."
overlay=$(mktemp -d)
trap 'rm -rf "$overlay"' EXIT
# One UAPI version for both architectures: the host's linux/ and asm-generic/ first, then the
# arm64 sysroot for asm/ (architecture-specific) and the C library headers.
ln -s /usr/include/linux "$overlay/linux"
ln -s /usr/include/asm-generic "$overlay/asm-generic"
export AARCH64_INCLUDES="$overlay:/usr/aarch64-linux-gnu/include"
cargo run --release --quiet --manifest-path scripts/gen-v4l2-bindings/Cargo.toml -- \
    vendor/v4l2-sys-mit/wrapper.h vendor/v4l2-sys-mit/src
echo "UAPI headers: $(dpkg-query -W -f='${Package} ${Version}' linux-libc-dev)"
