# Scenarios inside the guest (run by /init from the host share at /mnt).
# Results go to /mnt/out; hil-tests/check.py judges them on the host. Every
# command is bounded by `timeout`, so the guest always reaches poweroff.
#
# $IN/scenarios (optional) lists the scenarios to run, by name: capture
# nominal lost gpio killed (the default: all).
#
# Event times in $OUT/events.txt (`name t_ns`) come from /proc/uptime and are
# only compared with each other; times compared with poses come from the
# feeder's JSON report (CLOCK_MONOTONIC, the captures' time base).
set -u
OUT=/mnt/out
IN=/mnt/in
BAG=/in/flight.mcap
CFG=$IN/hil.toml
# Seconds of feed per run scenario ($IN/duration: set by a harness whose guest is slower).
DUR=$(cat "$IN/duration" 2>/dev/null || echo "${HIL_SCENARIO_S:-45}")
# Bound of a feeder or daemon run: 200 s, more for a longer feed.
RUN_S=$((DUR + 80))
[ "$RUN_S" -ge 200 ] || RUN_S=200
DEVICES=/dev/video0,/dev/video1,/dev/video2
SCENARIOS=$(cat "$IN/scenarios" 2>/dev/null || echo capture nominal lost gpio killed)
want() { case " $SCENARIOS " in *" $1 "*) return 0 ;; esac; return 1; }
now_ns() { awk '{printf "%.0f\n", $1 * 1000000000}' /proc/uptime; }
event() { echo "$1 $(now_ns)" >>"$OUT/events.txt"; echo "HIL-EVENT $1"; }
: >"$OUT/events.txt"
ls -l /dev/video* 2>&1
cat /sys/devices/virtual/video4linux/video*/name 2>&1
echo "$(uname -m) $(uname -r)" >"$OUT/uname.txt"
echo "HIL: $(cat "$OUT/uname.txt") nproc=$(nproc) mem=$(awk '/MemTotal/ {print $2}' /proc/meminfo)kB"

# ---- speed of this guest: the pipeline offline on 12 frame sets ----
timeout 120 spherevo replay /in/small.mcap --config "$CFG" --json >"$OUT/speed.log" 2>&1
FPS=$(tail -n 1 "$OUT/speed.log" | sed -n 's/.*"frame_sets_per_s":\([0-9.]*\).*/\1/p')
# Feed at a rate the daemon can nearly keep up with (the bag is 10 fps): a
# fraction of the measured speed ($IN/rate_fraction, default 0.7), unless the
# host fixed the rate.
FRAC=$(cat "$IN/rate_fraction" 2>/dev/null || echo 0.7)
if [ -f "$IN/rate" ]; then RATE=$(cat "$IN/rate"); else
    RATE=$(awk -v f="${FPS:-1}" -v k="$FRAC" 'BEGIN { r = k * f / 10; if (r > 1) r = 1; if (r < 0.05) r = 0.05; printf "%.3f\n", r }')
fi
echo "$RATE" >"$OUT/rate"
echo "HIL: guest pipeline speed ${FPS:-?} frame sets/s offline; feed rate $RATE"
echo "HIL: scenarios $SCENARIOS"

# feed LOG ARGS...: starts a feeder of all three cameras and waits (bounded)
# until it has loaded the bag and started playing.
feed() {
    logf=$1
    shift
    timeout "$RUN_S" spherevo feed "$BAG" --devices "$DEVICES" --rate "$RATE" --json "$@" \
        >"$logf" 2>&1 &
    feeder=$!
    i=0
    while ! grep -q "start_ns=" "$logf" 2>/dev/null && [ $i -lt 600 ]; do
        usleep 200000
        i=$((i + 1))
    done
    event "feeder-playing-$(basename "$logf" .log)"
}

# stop_run PID NAME: SIGTERM, wait (bounded) and note how long it took.
stop_run() {
    event "$2-sigterm"
    kill -TERM "$1" 2>/dev/null
    i=0
    while kill -0 "$1" 2>/dev/null && [ $i -lt 100 ]; do usleep 50000; i=$((i + 1)); done
    event "$2-exited"
    kill -KILL "$1" 2>/dev/null
    wait "$1"
    echo "HIL: $2 exit status $?"
    ls -A /dev/shm >"$OUT/$2-shm-after.txt"
    ls -A /tmp/iceoryx2/nodes /tmp/iceoryx2/services 2>/dev/null | grep -v '^/\|^$' >"$OUT/$2-iox-after.txt"
}

# ---- capture: feed the three loopback devices, `spherevo record` the captures ----
if want capture; then
echo "HIL-SCENARIO capture"
feed "$OUT/feed-capture.log" --loop --duration 60
timeout 60 spherevo record --config "$CFG" --out /tmp/rec.mcap --duration 12 --json \
    >"$OUT/record.log" 2>&1
echo "HIL: record status $?"
kill -TERM "$feeder" 2>/dev/null
wait "$feeder"
echo "HIL: feed status $?"
cp /tmp/rec.mcap "$OUT/rec.mcap" 2>/dev/null
rm -f /tmp/rec.mcap
fi

# ---- 1 nominal (+ 4 SIGTERM): the bag played once, `spherevo run` on the captures ----
if want nominal; then
echo "HIL-SCENARIO nominal"
timeout "$RUN_S" spherevo run --config "$CFG" --tum "$OUT/nominal.tum" \
    --pose-log "$OUT/nominal-poses.csv" --json >"$OUT/run-nominal.log" 2>&1 &
run=$!
feed "$OUT/feed-nominal.log" --duration "$DUR"
# An iceoryx2 consumer, when the harness packed one (examples/pose_subscriber.rs):
# it ends by itself 15 s after the last pose, before the daemon's SIGTERM, so
# that the shared-memory check below sees only what the daemon left.
sub=
if command -v pose_subscriber >/dev/null 2>&1; then
    timeout "$RUN_S" pose_subscriber spherevo/pose --timeout 15 \
        >"$OUT/nominal-subscriber.log" 2>"$OUT/nominal-subscriber.err" &
    sub=$!
fi
wait "$feeder"
event nominal-feeder-done
sleep 2
[ -z "$sub" ] || wait "$sub"
stop_run "$run" nominal
fi

# ---- 2 one camera lost mid-run (its device closed), then back ----
if want lost; then
echo "HIL-SCENARIO camera-lost"
OUTAGE=$(cat "$IN/outage" 2>/dev/null || echo "1:$((DUR / 4)):$((DUR / 2))")
timeout "$RUN_S" spherevo run --config "$CFG" --tum "$OUT/lost.tum" \
    --pose-log "$OUT/lost-poses.csv" --json >"$OUT/run-lost.log" 2>&1 &
run=$!
# Looped, so the feed outlasts the outage whatever the guest's speed (one pass
# of the bag takes 10 s / rate, shorter than $DUR on a fast guest).
feed "$OUT/feed-lost.log" --loop --duration "$DUR" --outage "$OUTAGE"
wait "$feeder"
event lost-feeder-done
sleep 2
stop_run "$run" lost
fi

# ---- 3 GPIO trigger on a gpio-sim line (module built by the harness) ----
# The daemon requests the line as an output and pulses it at rate_hz
# (src/camera/trigger.rs); frame sets are built around its pulses. The guest
# creates the simulated chip through configfs, points [trigger] at it, feeds
# the cameras at the same rate, and gpio_edges (hil-tests/gpio_edges.c)
# witnesses the line's rising edges in sysfs, independently of the daemon.
gpio_scenario() {
    mountpoint -q /sys/kernel/config || mount -t configfs none /sys/kernel/config || return 1
    G=/sys/kernel/config/gpio-sim/hil
    mkdir "$G" "$G/gpio-bank0" || return 1
    echo 4 >"$G/gpio-bank0/num_lines"
    echo 1 >"$G/live" || return 1
    CHIP=$(cat "$G/gpio-bank0/chip_name")
    VAL=/sys/devices/platform/$(cat "$G/dev_name")/$CHIP/sim_gpio0/value
    [ -e "/dev/$CHIP" ] && [ -r "$VAL" ] || { echo "HIL: no /dev/$CHIP or $VAL"; return 1; }
    GRATE=$(awk -v r="$RATE" 'BEGIN { printf "%.3f\n", 10 * r }')
    GDUR=${HIL_GPIO_S:-20}
    # The feeder is not triggered by the line (a real camera exposes on the
    # edge): its frames land anywhere in a pulse's period, so each pulse waits
    # for them most of a period (deadline_ms), not the free-run 150 ms.
    GDEAD=$(awk -v r="$GRATE" 'BEGIN { printf "%.1f\n", 900 / r }')
    awk -v chip="/dev/$CHIP" -v rate="$GRATE" -v dead="$GDEAD" '
        $0 == "mode = \"free-run\"" { print "mode = \"gpio\""; print "chip = \"" chip "\"";
            print "line = 0"; print "rate_hz = " rate; print "pulse_us = 20000"; next }
        /^deadline_ms = / { print "deadline_ms = " dead; next } { print }' \
        "$CFG" >/tmp/gpio.toml
    echo "chip /dev/$CHIP line 0 rate_hz $GRATE value $VAL" >"$OUT/gpio-setup.txt"
    cat "$OUT/gpio-setup.txt"
    feed "$OUT/feed-gpio.log" --loop --duration $((GDUR + 30))
    gpio_edges "$VAL" $((GDUR + 8)) 500 >"$OUT/gpio-edges.txt" 2>"$OUT/gpio-edges.log" &
    witness=$!
    event gpio-record-start
    timeout $((GDUR + 30)) spherevo record --config /tmp/gpio.toml --out /tmp/gpio.mcap \
        --duration "$GDUR" --json >"$OUT/record-gpio.log" 2>&1
    echo "HIL: gpio record status $?"
    event gpio-record-done
    kill -TERM "$feeder" 2>/dev/null
    wait "$feeder"
    kill -TERM "$witness" 2>/dev/null
    wait "$witness"
    cp /tmp/gpio.mcap "$OUT/gpio.mcap" 2>/dev/null
    rm -f /tmp/gpio.mcap
    echo 0 >"$G/live"
    echo "run: $(wc -l <"$OUT/gpio-edges.txt") rising edges seen on $CHIP line 0" >"$OUT/gpio.txt"
}
echo "HIL-SCENARIO gpio"
if ! want gpio; then
    echo "not run: not selected for this guest" >"$OUT/gpio.txt"
elif [ -e "$IN/gpio-sim" ]; then
    gpio_scenario || echo "failed: the gpio-sim chip could not be set up" >"$OUT/gpio.txt"
else
    echo "not run: no gpio-sim module for this kernel (CONFIG_GPIO_SIM unset and the harness built none)" >"$OUT/gpio.txt"
fi
cat "$OUT/gpio.txt"

# ---- 5 record killed: SIGKILL mid-recording (a battery pulled); the partial
# bag, with no footer or summary, must still replay (checked on the host) ----
if want killed; then
echo "HIL-SCENARIO record-killed"
feed "$OUT/feed-killed.log" --loop --duration 60
event record-start
# timeout delivers the SIGKILL itself: nothing of the recorder runs after it.
timeout -s KILL 10 spherevo record --config "$CFG" \
    --out /tmp/killed.mcap --duration 50 --json >"$OUT/record-killed.log" 2>&1
echo "HIL: killed record status $?" | tee "$OUT/record-killed.status"
event record-sigkill
kill -TERM "$feeder" 2>/dev/null
wait "$feeder"
ls -l /tmp/killed.mcap 2>&1
cp /tmp/killed.mcap "$OUT/killed.mcap" 2>/dev/null
rm -f /tmp/killed.mcap
fi
echo "HIL: scenarios done"
