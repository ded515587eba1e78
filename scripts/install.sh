#!/usr/bin/env bash
# Installs the spherevo daemon on the vehicle's computer (run as root), for systems
# without dpkg (on Debian-based images, prefer the package: scripts/build-deb.sh):
#   binary  -> /usr/local/bin/spherevo            (from target/release, or $SPHEREVO_BIN)
#   unit    -> /etc/systemd/system/spherevo.service
#   config  -> /etc/spherevo/spherevo.toml        (only if none exists: never overwritten)
#   user    -> system user `spherevo` in the groups video (cameras) and dialout (serial)
# then reloads systemd. Enable and start with: systemctl enable --now spherevo
#
# Options: --prefix DIR (default /usr/local), --no-reload (no daemon-reload, for images
# built offline), --bin PATH (binary to install).
set -euo pipefail

here="$(cd "$(dirname "$0")/.." && pwd)"
prefix=/usr/local
reload=1
bin="${SPHEREVO_BIN:-$here/target/release/spherevo}"

while [ $# -gt 0 ]; do
    case "$1" in
        --prefix) prefix="$2"; shift 2 ;;
        --no-reload) reload=0; shift ;;
        --bin) bin="$2"; shift 2 ;;
        -h|--help) sed -n '2,12p' "$0"; exit 0 ;;
        *) echo "install.sh: unknown option $1" >&2; exit 2 ;;
    esac
done

if [ "$(id -u)" -ne 0 ]; then
    echo "install.sh: run as root" >&2
    exit 1
fi
if [ ! -x "$bin" ]; then
    echo "install.sh: no binary at $bin (build with: cargo build --release)" >&2
    exit 1
fi

install -D -m 0755 "$bin" "$prefix/bin/spherevo"

unit_src="$here/systemd/spherevo.service"
unit_dst=/etc/systemd/system/spherevo.service
# The unit names the packaged path (/usr/bin/spherevo): point ExecStart at the prefix.
sed "s#/usr/bin/spherevo#$prefix/bin/spherevo#" "$unit_src" > "$unit_dst.tmp"
install -D -m 0644 "$unit_dst.tmp" "$unit_dst"
rm -f "$unit_dst.tmp"

install -d -m 0755 /etc/spherevo
if [ -e /etc/spherevo/spherevo.toml ]; then
    echo "install.sh: keeping the existing /etc/spherevo/spherevo.toml"
    install -m 0644 "$here/config/spherevo.toml" /etc/spherevo/spherevo.toml.example
else
    install -m 0644 "$here/config/spherevo.toml" /etc/spherevo/spherevo.toml
fi

for g in video dialout; do
    getent group "$g" >/dev/null || groupadd --system "$g"
done
if ! id -u spherevo >/dev/null 2>&1; then
    useradd --system --no-create-home --home-dir /var/lib/spherevo \
        --shell /usr/sbin/nologin --user-group --groups video,dialout spherevo
else
    usermod -a -G video,dialout spherevo
fi

if [ "$reload" -eq 1 ] && command -v systemctl >/dev/null 2>&1 && [ -d /run/systemd/system ]; then
    systemctl daemon-reload
fi
echo "install.sh: installed; start with: systemctl enable --now spherevo"
