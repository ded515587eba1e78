# Scenarios of the systemd guest (hil-tests/run-systemd), run by the unit
# hil-guest.service once the guest booted into hil.target (systemd as PID 1;
# spherevo.service is enabled by its package but only wanted by
# multi-user.target, so it starts when this script says so). Results go to
# /mnt/out (the host's share); hil-tests/check_systemd.py judges them.
#
# Times in $OUT/events.txt (`name t_us`) are CLOCK_MONOTONIC microseconds, as
# systemd's *TimestampMonotonic properties and the poses' timestamps (VPE
# `usec` on MAVLink, `t` of the iceoryx2 subscriber) are.
set -u
OUT=/mnt/out
IN=/in
CFG=/etc/spherevo/spherevo.toml
PHASE_MAX=$(cat /mnt/in/phase 2>/dev/null || echo 60)
TAIL=15
DEVICES=/dev/video0,/dev/video1,/dev/video2
HANG_FILE=/tmp/spherevo-hang
mono_us() { awk '{printf "%.0f\n", $1 * 1000000}' /proc/uptime; }
event() { echo "$1 ${2:-$(mono_us)}" >>"$OUT/events.txt"; echo "HIL-EVENT $1"; }
prop() { systemctl show spherevo -p "$1" --value; }
# wait_for SECONDS COMMAND...: polls COMMAND until it succeeds, at most SECONDS.
wait_for() {
    local end
    end=$(awk -v s="$1" '{printf "%d\n", $1 + s}' /proc/uptime)
    shift
    while :; do
        "$@" && return 0
        [ "$(cut -d. -f1 /proc/uptime)" -lt "$end" ] || return 1
        sleep 0.2
    done
}
# metric_since T_US: the consumer got a pose with a known metric scale (status
# without SCALE_UNOBSERVED, 0x8) stamped at or after T_US; only those reach MAVLink.
metric_since() {
    awk -v t0="$1" '$1 == "seq" && $4 * 1e6 >= t0 && match($0, /status 0x[0-9a-f]+/) {
        s = substr($0, RSTART, RLENGTH); if (substr(s, length(s), 1) ~ /[0-7]/) { n++ } }
        END { exit !(n > 0) }' "$OUT/subscriber.log"
}
# phase NAME SINCE_US: poses flow until the daemon knows its scale again, then
# $TAIL seconds more (MAVLink), at most $PHASE_MAX seconds in all.
phase() {
    if wait_for "$PHASE_MAX" metric_since "$2"; then
        event "$1-metric"
    else
        echo "HIL: $1: no pose with a metric scale within ${PHASE_MAX}s"
    fi
    sleep "$TAIL"
}
restarts_above() { [ "$(prop NRestarts)" -gt "$1" ] && [ "$(prop ActiveState)" = active ]; }

: >"$OUT/events.txt"
echo "HIL: systemd $(systemctl --version | head -n 1 | cut -d' ' -f2), nproc=$(nproc)"
# The MAVLink port is not held open here (the busybox guest does): the daemon
# opens it exclusively (TIOCEXCL), a killed daemon cannot clear that, and while
# another descriptor keeps the tty open the restarted daemon, not root, gets EBUSY.

# ---- the package as installed ----
{
    echo "is-enabled $(systemctl is-enabled spherevo 2>&1)"
    echo "user $(id spherevo 2>&1)"
    ls -l /dev/video0 /dev/ttyS1 2>&1
    dpkg-query -W -f='package ${Package} ${Version} ${Architecture}\n' spherevo
    dpkg-query -W -f='${Conffiles}\n' spherevo | sed '/^$/d; s/^ */conffile /'
    dpkg -L spherevo | sed 's/^/file /'
} >"$OUT/package.txt" 2>&1
cat "$OUT/package.txt"

# ---- the guest's speed (as guest.sh): feed at what the daemon keeps up with ----
# As the service's user: the configuration publishes on iceoryx2, and iceoryx2's
# first user creates /tmp/iceoryx2 0750, closed to other users.
timeout 120 runuser -u spherevo -- spherevo replay "$IN/small.mcap" --config "$CFG" --json >"$OUT/speed.log" 2>&1
FPS=$(tail -n 1 "$OUT/speed.log" | sed -n 's/.*"frame_sets_per_s":\([0-9.]*\).*/\1/p')
if [ -f /mnt/in/rate ]; then RATE=$(cat /mnt/in/rate); else
    RATE=$(awk -v f="${FPS:-1}" 'BEGIN { r = 0.7 * f / 10; if (r > 1) r = 1; if (r < 0.05) r = 0.05; printf "%.3f\n", r }')
fi
echo "$RATE" >"$OUT/rate"
echo "HIL: guest pipeline speed ${FPS:-?} frame sets/s offline; feed rate $RATE"

# ---- the cameras: one looped feeder for the whole run ----
timeout 1200 spherevo feed "$IN/flight.mcap" --devices "$DEVICES" --rate "$RATE" --loop \
    --duration 1100 --json >"$OUT/feed.log" 2>&1 &
feeder=$!
wait_for 120 grep -q "start_ns=" "$OUT/feed.log"
event feeder-playing

# ---- 1 readiness: systemctl start returns at READY=1 ----
event start
timeout 60 systemctl start spherevo
echo "HIL: systemctl start status $?"
event exec-start "$(prop ExecMainStartTimestampMonotonic)"
event ready "$(prop ActiveEnterTimestampMonotonic)"
echo "HIL: spherevo $(prop ActiveState)/$(prop SubState), main pid $(prop MainPID)"

# An iceoryx2 consumer as the service's user, for the whole run: it must get
# poses again after each restart (the publisher's node is new, the service is
# the same; the restarted daemon removes the dead node).
timeout 900 runuser -u spherevo -- /usr/local/bin/pose_subscriber spherevo/pose --timeout 600 \
    >"$OUT/subscriber.log" 2>"$OUT/subscriber.err" &
subscriber=$!
phase first "$(prop ActiveEnterTimestampMonotonic)"

# ---- 2 watchdog: the test hook hangs the publish path; WatchdogSec fires ----
n0=$(prop NRestarts)
event hang
# As the service user: the daemon must be able to remove it (sticky /tmp).
runuser -u spherevo -- touch "$HANG_FILE"
if wait_for 60 restarts_above "$n0"; then
    event hang-restarted "$(prop ExecMainStartTimestampMonotonic)"
    event hang-ready "$(prop ActiveEnterTimestampMonotonic)"
else
    echo "HIL: no restart after the hang: $(prop ActiveState)/$(prop Result)"
fi
echo "HIL: after the hang: NRestarts=$(prop NRestarts) $(prop ActiveState)/$(prop SubState)"
journalctl -u spherevo --no-pager -o short-monotonic >"$OUT/journal-hang.txt" 2>&1
phase after-hang "$(prop ActiveEnterTimestampMonotonic)"

# ---- 3 crash: SIGKILL of the main process; Restart=on-failure ----
n1=$(prop NRestarts)
event kill
pid=$(prop MainPID)
[ "${pid:-0}" -gt 0 ] && kill -KILL "$pid"
if wait_for 60 restarts_above "$n1"; then
    event kill-restarted "$(prop ExecMainStartTimestampMonotonic)"
    event kill-ready "$(prop ActiveEnterTimestampMonotonic)"
else
    echo "HIL: no restart after SIGKILL: $(prop ActiveState)/$(prop Result)"
fi
echo "HIL: after SIGKILL: NRestarts=$(prop NRestarts) $(prop ActiveState)/$(prop SubState)"
phase after-kill "$(prop ActiveEnterTimestampMonotonic)"

# ---- 4 clean stop ----
event stop
timeout 30 systemctl stop spherevo
echo "HIL: systemctl stop status $?"
event stopped
{
    echo "state $(prop ActiveState)/$(prop SubState)"
    echo "result $(prop Result)"
    echo "exec_main_status $(prop ExecMainStatus)"
    echo "exec_main_code $(prop ExecMainCode)"
    echo "nrestarts $(prop NRestarts)"
} >"$OUT/stop.txt"
cat "$OUT/stop.txt"
sleep 1
ls -A /dev/shm >"$OUT/shm-after.txt"
kill -TERM "$subscriber" "$feeder" 2>/dev/null
wait "$subscriber" "$feeder" 2>/dev/null

# ---- 5 the journal ----
journalctl -u spherevo --no-pager -o short-monotonic >"$OUT/journal.txt" 2>&1
journalctl -u spherevo --no-pager -o json >"$OUT/journal.json" 2>&1
echo "HIL: journal: $(wc -l <"$OUT/journal.txt") lines"
echo "HIL: scenarios done"
