# Shell pieces shared by the busybox-guest harnesses (hil-tests/run for amd64,
# hil-tests/run-arm64): logging, bounded steps, the modules' closure for the
# initramfs and the guest boot with its MAVLink recorder. Sourced, not run.
#
# The caller sets: t_start (date +%s at start), run_dir (this run's folder),
# share (the folder shared over 9p, with in/ and out/), console (the guest's
# console log) and hil_tag (the log prefix, e.g. "hil").

log() { printf '[%s %4ds] %s\n' "$hil_tag" "$(( $(date +%s) - t_start ))" "$*"; }

fail() {
    log "FAILED: $*"
    if [ -s "$console" ]; then
        echo "------- guest console log ($console) -------"
        tail -n 300 "$console"
        echo "------- end of guest console log -------"
    fi
    for f in "$share"/out/*.log; do
        [ -s "$f" ] || continue
        echo "------- $(basename "$f") -------"
        tail -n 60 "$f"
    done
    exit 1
}

# step NAME SECONDS COMMAND...: runs COMMAND bounded by a timeout.
step() {
    local name=$1 secs=$2
    shift 2
    log "$name (at most ${secs}s)"
    if ! timeout --kill-after=10 "$secs" "$@" >"$run_dir/step.log" 2>&1; then
        tail -n 40 "$run_dir/step.log"
        fail "$name"
    fi
}

need() { command -v "$1" >/dev/null 2>&1 || fail "missing tool \`$1\` (install: $2)"; }

# add_modules MODDIR INITRD NAME...: copies the modules NAME and their
# dependencies from MODDIR (an unpacked /lib/modules/KVER) to INITRD/lib/modules
# and appends them in load order to INITRD/etc/modules.order (read by
# hil-tests/init). Dependencies come from each module's .modinfo section (the
# kernel package ships no modules.dep; no kmod needed); OBJCOPY (default
# objcopy) reads it, whatever the module's architecture. A name with no module
# is built in.
add_modules() {
    local moddir=$1 initrd=$2
    shift 2
    find "$moddir" -name '*.ko' |
        awk -F/ '{n=$NF; sub(/\.ko$/, "", n); gsub(/-/, "_", n); print n, $0}' >"$run_dir/modindex"
    : >"$initrd/etc/modules.order"
    local m
    for m in "$@"; do add_module_rec "$moddir" "$initrd" "$m"; done
}

add_module_rec() {
    local moddir=$1 initrd=$2 name=${3//-/_} path deps d
    path=$(awk -v n="$name" '$1 == n {print $2; exit}' "$run_dir/modindex")
    [ -n "$path" ] || return 0 # built in
    grep -qx "${path#"$moddir"/}" "$initrd/etc/modules.order" && return 0
    deps=$("${OBJCOPY:-objcopy}" -O binary --only-section=.modinfo "$path" /dev/stdout | tr '\0' '\n' |
        sed -n 's/^depends=//p' | tr ',' ' ')
    for d in $deps; do add_module_rec "$moddir" "$initrd" "$d"; done
    mkdir -p "$initrd/lib/modules/$(dirname "${path#"$moddir"/}")"
    cp "$path" "$initrd/lib/modules/${path#"$moddir"/}"
    echo "${path#"$moddir"/}" >>"$initrd/etc/modules.order"
}

# free_port: a free TCP port on the loopback interface (the MAVLink chardev).
free_port() {
    python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'
}

# boot_guest TIMEOUT PORT QEMU-COMMAND...: runs the guest (bounded by TIMEOUT
# seconds) while hil-tests/mavlink_rx.py records the MAVLink its chardev serves
# on tcp:127.0.0.1:PORT into $share/out/mavlink.jsonl; fails if the guest did not
# finish its scenarios (no HIL-GUEST-DONE on the console).
# With $imu_feed_bag set, the recorder is also the host's end of the serial line
# for the autopilot: `$bin feed --mavlink` plays that bag's IMU as HIGHRES_IMU
# (and answers TIMESYNC, sends HEARTBEAT) through it, at the guest's feed rate
# once the guest has chosen it, until a scenario after the nominal one starts;
# its log is $run_dir/feed-imu.log.
boot_guest() {
    local secs=$1 port=$2 qemu_pid rx_pid imu_pid="" qemu_status=0 aport="" fwd=()
    shift 2
    timeout --kill-after=10 "$secs" "$@" >"$run_dir/qemu.log" 2>&1 &
    qemu_pid=$!
    if [ -n "${imu_feed_bag:-}" ]; then
        aport=$(python3 -c 'import socket; s=socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
        fwd=(--forward-udp "$aport")
    fi
    # The MAVLink recorder connects once QEMU listens and keeps the port open.
    python3 "$(dirname "${BASH_SOURCE[0]}")/mavlink_rx.py" --port "$port" \
        --out "$share/out/mavlink.jsonl" --timeout "$secs" "${fwd[@]}" >"$run_dir/mavlink_rx.log" 2>&1 &
    rx_pid=$!
    if [ -n "$aport" ]; then
        (
            for _ in $(seq 600); do [ -s "$share/out/rate" ] && break; sleep 0.5; done
            imu_rate=$(cat "$share/out/rate" 2>/dev/null || echo 1)
            exec "$bin" feed "$imu_feed_bag" --devices=-,-,- --mavlink "udpin:127.0.0.1:$aport" \
                --rate "$imu_rate" --loop --duration "$secs" --json
        ) >"$run_dir/feed-imu.log" 2>&1 &
        imu_pid=$!
        log "host autopilot: the bag's IMU as HIGHRES_IMU into the guest's MAVLink port (via udp:127.0.0.1:$aport)"
        # Only the nominal scenario checks the IMU: the feeder stops (and prints
        # its summary) when a later scenario starts, so 200 Hz of serial bytes
        # do not load the emulated guest while it captures on the GPIO trigger.
        (
            while kill -0 "$imu_pid" 2>/dev/null; do
                for f in run-lost.log gpio-setup.txt record-killed.log; do
                    if [ -e "$share/out/$f" ]; then
                        kill -TERM "$imu_pid" 2>/dev/null
                        exit 0
                    fi
                done
                sleep 0.5
            done
        ) &
    fi
    wait "$qemu_pid" || qemu_status=$?
    if [ -n "$imu_pid" ]; then
        kill -TERM "$imu_pid" 2>/dev/null || true
        for _ in $(seq 50); do kill -0 "$imu_pid" 2>/dev/null || break; sleep 0.1; done
        kill "$imu_pid" 2>/dev/null || true
        wait "$imu_pid" 2>/dev/null || true
    fi
    # The recorder stops when the socket closes (QEMU exit); bound it anyway.
    for _ in $(seq 50); do kill -0 "$rx_pid" 2>/dev/null || break; sleep 0.1; done
    kill "$rx_pid" 2>/dev/null || true
    wait "$rx_pid" 2>/dev/null || true
    log "guest finished (qemu status $qemu_status)"
    if [ "$qemu_status" -eq 124 ] || [ "$qemu_status" -eq 137 ]; then
        fail "the guest did not finish within ${secs}s"
    fi
    [ "$qemu_status" -eq 0 ] || tail -n 20 "$run_dir/qemu.log"
    grep -q "HIL-GUEST-DONE" "$console" || fail "the guest stopped before finishing its scenarios"
}
