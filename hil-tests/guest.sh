# Scenarios inside the guest (run by /init from the host share at /mnt).
# Results go to /mnt/out; hil-tests/check.py judges them on the host. Every
# command is bounded by `timeout`, so the guest always reaches poweroff.
#
# Times: /proc/uptime (CLOCK_BOOTTIME, equal to CLOCK_MONOTONIC in a guest
# that never suspends), in ns, written to $OUT/events.txt as `name t_ns`.
set -u
OUT=/mnt/out
IN=/mnt/in
BAG=$IN/flight.mcap
CFG=$IN/hil.toml
RATE=$(cat "$IN/rate" 2>/dev/null || echo 0.5)
DEVS="/dev/video0 /dev/video1 /dev/video2"
now_ns() { awk '{printf "%.0f\n", $1 * 1000000000}' /proc/uptime; }
event() { echo "$1 $(now_ns)" >>"$OUT/events.txt"; echo "HIL-EVENT $1"; }
: >"$OUT/events.txt"
ls -l /dev/video* 2>&1
cat /sys/devices/virtual/video4linux/video*/name 2>&1
ls /dev/gpiochip* 2>/dev/null
echo "HIL: nproc=$(nproc) mem=$(awk '/MemTotal/ {print $2}' /proc/meminfo)kB"

# feeder CAMERA START_NS LOG [extra args]: feeds camera CAMERA of the bag into
# its loopback device, in step with the others (same START_NS).
feeder() {
    cam=$1 start=$2 logf=$3
    shift 3
    devs=""
    i=0
    for d in $DEVS; do
        if [ "$i" = "$cam" ]; then devs="$devs,$d"; else devs="$devs,-"; fi
        i=$((i + 1))
    done
    timeout 120 spherevo feed "$BAG" --devices "${devs#,}" --rate "$RATE" \
        --start-ns "$start" --json "$@" >>"$logf" 2>&1 &
}

# stop_run PID NAME: SIGTERM, then wait (bounded) and record how long it took.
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
}

# ---- capture: one feeder for all cameras, `spherevo record` the captures ----
echo "HIL-SCENARIO capture"
timeout 90 spherevo feed "$BAG" --devices /dev/video0,/dev/video1,/dev/video2 \
    --rate "$RATE" --loop --duration 30 --json >"$OUT/feed-capture.log" 2>&1 &
feed=$!
timeout 60 spherevo record --config "$CFG" --out /tmp/rec.mcap --duration 12 --json \
    >"$OUT/record.log" 2>&1
echo "HIL: record status $?"
kill -TERM "$feed" 2>/dev/null
wait "$feed"
echo "HIL: feed status $?"
cp /tmp/rec.mcap "$OUT/rec.mcap" 2>/dev/null
rm -f /tmp/rec.mcap

# ---- 1 nominal (+ 4 SIGTERM): three feeders in step, `spherevo run` ----
echo "HIL-SCENARIO nominal"
timeout 150 spherevo run --config "$CFG" --tum "$OUT/nominal.tum" \
    --pose-log "$OUT/nominal-poses.csv" --json >"$OUT/run-nominal.log" 2>&1 &
run=$!
start=$(( $(now_ns) + 4000000000 ))
echo "$start" >"$OUT/nominal-start_ns"
pids=""
for c in 0 1 2; do
    feeder $c "$start" "$OUT/feed-nominal-$c.log"
    pids="$pids $!"
done
event nominal-feeders-started
for p in $pids; do wait "$p"; done
event nominal-feeders-done
sleep 1
stop_run "$run" nominal

# ---- 2 one camera lost mid-run, then back ----
echo "HIL-SCENARIO camera-lost"
timeout 150 spherevo run --config "$CFG" --tum "$OUT/lost.tum" \
    --pose-log "$OUT/lost-poses.csv" --json >"$OUT/run-lost.log" 2>&1 &
run=$!
start=$(( $(now_ns) + 4000000000 ))
echo "$start" >"$OUT/lost-start_ns"
feeder 0 "$start" "$OUT/feed-lost-0.log"
f0=$!
feeder 1 "$start" "$OUT/feed-lost-1.log"
f1=$!
feeder 2 "$start" "$OUT/feed-lost-2.log"
f2=$!
LOSE_AT=$(cat "$IN/lose_at_s" 2>/dev/null || echo 12)
BACK_AFTER=$(cat "$IN/back_after_s" 2>/dev/null || echo 8)
sleep "$LOSE_AT"
event lost-camera1-stopped
kill -TERM "$f1"
wait "$f1"
sleep "$BACK_AFTER"
feeder 1 "$start" "$OUT/feed-lost-1.log"
f1=$!
event lost-camera1-restarted
wait "$f0"
wait "$f1"
wait "$f2"
event lost-feeders-done
sleep 1
stop_run "$run" lost

# ---- 3 GPIO trigger: needs gpio-sim (or gpio-mockup) in the kernel ----
echo "HIL-SCENARIO gpio"
if [ -e "$IN/gpio-sim" ]; then
    echo "HIL: gpio-sim available (not exercised by this harness yet)" >"$OUT/gpio.txt"
else
    echo "HIL: the kernel package ships neither gpio-sim nor gpio-mockup (CONFIG_GPIO_SIM/CONFIG_GPIO_MOCKUP unset): gpio mode not tested in the guest" >"$OUT/gpio.txt"
fi
cat "$OUT/gpio.txt"
echo "HIL: scenarios done"
