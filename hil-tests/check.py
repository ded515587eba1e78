#!/usr/bin/env python3
"""Host-side checks of a hil-tests run: reads what the guest left in the
share's out/ folder and the MAVLink recorded by mavlink_rx.py, prints the
summary, exits non-zero if a check fails."""
import argparse
import json
import math
import os
import re
import subprocess
import sys

FAILS = []
# What hil-tests/guest.sh can run, by the names of its $IN/scenarios file.
SCENARIOS = ("capture", "nominal", "lost", "gpio", "killed")
LINES = []


def say(s):
    LINES.append(s)
    print(s)


def check(ok, what):
    say(("  ok    " if ok else "  FAIL  ") + what)
    if not ok:
        FAILS.append(what)


def last_json(path):
    """The last line of a file that parses as a JSON object, or None."""
    try:
        with open(path, errors="replace") as f:
            lines = f.read().splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        line = line.strip()
        if line.startswith("{"):
            try:
                return json.loads(line)
            except ValueError:
                continue
    return None


def capture(out, args):
    say("scenario capture: feed 3 loopback devices, `spherevo record` the captures")
    feed = last_json(os.path.join(out, "feed-capture.log"))
    rec = last_json(os.path.join(out, "record.log"))
    check(feed is not None, "feed printed its JSON summary")
    check(rec is not None, "record printed its JSON summary")
    if feed is None or rec is None:
        return
    say(f"    fed per camera: {feed['written']} (skipped late {feed['skipped_late']}, {feed['wall_s']:.1f} s)")
    cams = rec["cameras"]
    for c in cams:
        say(f"    {c['name']} {c['device']}: captured {c['captured']}, dropped {c['dropped']} "
            f"(driver {c['driver_dropped']}, queue {c['queue_dropped']}), opens {c['opens']}")
    say(f"    recorded {rec['frame_sets']} complete frame sets in {rec['wall_s']:.1f} s, "
        f"{rec['incomplete_skipped']} incomplete; assembly {rec['assembly']}")
    fps = rec["frame_sets"] / max(rec["wall_s"], 1e-9)
    rate = float(open(os.path.join(out, "rate")).read())
    fed = rec["wall_s"] * 10 * rate
    check(all(c["captured"] >= 0.7 * fed for c in cams), f"every camera captured >= 70 % of the ~{fed:.0f} frames fed while recording")
    check(rec["frame_sets"] >= 0.5 * fed, f"record wrote >= 50 % of them as complete frame sets ({fps:.1f} sets/s)")
    bag = os.path.join(out, "rec.mcap")
    check(os.path.getsize(bag) > 0 if os.path.exists(bag) else False, "the recorded bag came back over 9p")
    if os.path.exists(bag):
        r = subprocess.run([args.bin, "replay", bag, "--json"], capture_output=True, text=True, timeout=240)
        if r.returncode == 0:
            j = last_json_text(r.stdout)
            say(f"    host replay of the recorded bag: {j}")
            check(j is not None and j.get("frames", 0) == rec["frame_sets"], "the host replays the recorded bag (frame count matches)")
        elif "unrecognized subcommand" in r.stderr:
            say("    (replay not in this build: bag not replayed on the host)")
        else:
            check(False, f"host replay of the recorded bag: {r.stderr.strip()[-300:]}")


def read_tum(path):
    """[(t_ns, x, y, z)] of a TUM file."""
    rows = []
    try:
        for line in open(path):
            f = line.split()
            if len(f) >= 4 and not line.startswith("#"):
                sec, _, frac = f[0].partition(".")
                t_ns = int(sec) * 10**9 + int((frac + "000000000")[:9])
                rows.append((t_ns, float(f[1]), float(f[2]), float(f[3])))
    except OSError:
        pass
    return rows


def read_poses(path):
    """Rows of a --pose-log CSV as dicts of ints/floats."""
    rows = []
    try:
        lines = open(path).read().splitlines()
    except OSError:
        return rows
    if not lines:
        return rows
    keys = lines[0].split(",")
    for line in lines[1:]:
        v = line.split(",")
        if len(v) == len(keys):
            rows.append({k: (float(x) if "." in x else int(x)) for k, x in zip(keys, v)})
    return rows


def read_events(out):
    ev = {}
    try:
        for line in open(os.path.join(out, "events.txt")):
            k, _, v = line.strip().partition(" ")
            if v:
                ev[k] = int(v)
    except OSError:
        pass
    return ev


def umeyama_ate(est, gt):
    """RMSE after a 7-DoF similarity alignment of est onto gt (N x 3 lists)."""
    import numpy as np

    x = np.asarray(est, float).T
    y = np.asarray(gt, float).T
    mx, my = x.mean(1, keepdims=True), y.mean(1, keepdims=True)
    xc, yc = x - mx, y - my
    n = x.shape[1]
    cov = yc @ xc.T / n
    u, d, vt = np.linalg.svd(cov)
    sgn = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sgn[2, 2] = -1
    r = u @ sgn @ vt
    var = (xc**2).sum() / n
    scale = np.trace(np.diag(d) @ sgn) / var if var > 0 else 1.0
    t = my - scale * r @ mx
    err = y - (scale * r @ x + t)
    return float(np.sqrt((err**2).sum(0).mean())), float(scale)


def path_len(p):
    return sum(math.dist(p[i][1:4], p[i + 1][1:4]) for i in range(len(p) - 1))


def match_gt(est, gt, start_ns, rate, t0_ns):
    """Pairs (est xyz, gt xyz): an estimate at guest time t shows bag time
    t0 + (t - start) * rate; the ground-truth pose nearest that time."""
    import bisect

    gts = [g[0] for g in gt]
    pairs = []
    for e in est:
        bag_t = t0_ns + (e[0] - start_ns) * rate
        i = bisect.bisect_left(gts, bag_t)
        best = min((j for j in (i - 1, i) if 0 <= j < len(gt)), key=lambda j: abs(gts[j] - bag_t), default=None)
        if best is not None and abs(gts[best] - bag_t) < 40e6:
            pairs.append((e[1:4], gt[best][1:4]))
    return pairs


def run_summary(out, name):
    j = last_json(os.path.join(out, f"run-{name}.log"))
    check(j is not None, f"{name}: `spherevo run` printed its JSON summary (clean exit)")
    if j:
        say(f"    run: {j['frame_sets']} frame sets, {j['published']} poses ({j['ok']} ok, {j['degraded']} degraded, "
            f"{j['lost']} lost), {j['dropped']} dropped by the pipeline, {j['resets']} resets, "
            f"latency p50 {j['latency_ms']['p50']:.0f} ms p99 {j['latency_ms']['p99']:.0f} ms, shutdown {j['shutdown_ms']:.0f} ms")
        for c in j["cameras"]:
            say(f"    {c['name']} {c['device']}: captured {c['captured']}, dropped {c['dropped']}, opens {c['opens']}, failures {c['failures']}")
    return j


def feeders(out, name):
    j = last_json(os.path.join(out, f"feed-{name}.log"))
    check(j is not None, f"{name}: the feeder printed its JSON summary")
    if j:
        say(f"    fed per camera: {j['written']} ({j['skipped_late']} frame sets skipped late, {j['wall_s']:.1f} s)")
    return j


def sigterm(out, name, ev, bound_s):
    a, b = ev.get(f"{name}-sigterm"), ev.get(f"{name}-exited")
    if a is None or b is None:
        check(False, f"{name}: SIGTERM times recorded")
        return
    dt = (b - a) / 1e9
    check(dt < bound_s, f"scenario 4 ({name}): SIGTERM -> exit in {dt:.2f} s (< {bound_s:g} s)")
    # iceoryx2 keeps one 16-byte `*.global_mgmt` segment per boot by design
    # (a counter shared by every iceoryx2 process, iceoryx2 #1650): not the
    # daemon's; its node, service and data segments must all be gone.
    def listing(suffix):
        p = os.path.join(out, f"{name}-{suffix}-after.txt")
        return open(p).read().split() if os.path.exists(p) else ["?"]
    shm = [f for f in listing("shm") if not f.endswith(".global_mgmt")]
    check(shm == [], f"scenario 4 ({name}): /dev/shm holds nothing of the daemon after exit ({shm})")
    iox = listing("iox")
    check(iox == [], f"scenario 4 ({name}): no iceoryx2 node or service left in /tmp/iceoryx2 ({iox})")


def nominal(out, args, gt):
    say("scenario 1 nominal: the bag fed once into three loopback devices, `spherevo run` on the captures")
    j = run_summary(out, "nominal")
    fj = feeders(out, "nominal")
    ev = read_events(out)
    if j and fj:
        check(j["published"] >= 15, f"nominal: >= 15 poses published ({j['published']})")
        check(all(c["captured"] >= 0.8 * f for c, f in zip(j["cameras"], fj["written"])),
              "nominal: every camera captured >= 80 % of the frames fed")
    est = read_tum(os.path.join(out, "nominal.tum"))
    if gt and est and fj:
        pairs = match_gt(est, gt, fj["start_ns"], fj["rate"], fj["t0_ns"])
        if len(pairs) >= 10:
            ate, scale = umeyama_ate([p[0] for p in pairs], [p[1] for p in pairs])
            gl = sum(math.dist(pairs[i][1], pairs[i + 1][1]) for i in range(len(pairs) - 1))
            say(f"    TUM trajectory: {len(est)} poses, {len(pairs)} matched to ground truth, path {gl:.2f} m, "
                f"ATE {ate * 1000:.1f} mm ({100 * ate / max(gl, 1e-9):.2f} % of the path), sim3 scale {scale:.3f}")
            check(ate <= 0.05 * gl, "nominal: ATE <= 5 % of the path (bound for TCG, frames skipped)")
        else:
            check(False, f"nominal: only {len(pairs)} poses matched to ground truth")
    else:
        check(False, "nominal: trajectory, ground truth and feeder report present")
    sub = os.path.join(out, "nominal-subscriber.log")
    if j and os.path.exists(sub):
        got = [l for l in open(sub, errors="replace") if re.match(r"^seq \d+ t [0-9.]+ s ", l)]
        say(f"    iceoryx2 consumer in the guest (pose_subscriber): {len(got)} poses of {j['published']} published")
        check(len(got) >= 0.9 * j["published"] and len(got) > 0,
              "nominal: the iceoryx2 consumer received >= 90 % of the published poses")
    sigterm(out, "nominal", ev, args.sigterm_s)


def lost(out, args):
    say("scenario 2: camera 1's device closed mid-run by the feeder, then reopened")
    j = run_summary(out, "lost")
    fj = feeders(out, "lost")
    ev = read_events(out)
    poses = read_poses(os.path.join(out, "lost-poses.csv"))
    outs = (fj or {}).get("outages") or []
    if not poses or not outs or outs[0].get("reopened_ns") is None:
        check(False, "scenario 2: pose log and a completed outage present")
        return
    t_stop, t_back = outs[0]["closed_ns"], outs[0]["reopened_ns"]
    degraded = lambda p: (p["status"] & 2) != 0 or p["cameras_used"] < 3
    during = [p for p in poses if t_stop <= p["timestamp_ns"] <= t_back]
    first_deg = next((p for p in poses if p["timestamp_ns"] >= t_stop and degraded(p)), None)
    first_rec = next((p for p in poses if p["timestamp_ns"] >= t_back and not degraded(p) and p["status"] & 4 == 0), None)
    say(f"    outage {(t_back - t_stop) / 1e9:.1f} s; poses during it: {len(during)}, degraded {sum(degraded(p) for p in during)}")
    if first_deg:
        say(f"    first degraded pose {(first_deg['timestamp_ns'] - t_stop) / 1e9:.2f} s after the device closed "
            f"(cameras_used {first_deg['cameras_used']})")
    if first_rec:
        say(f"    first full pose {(first_rec['timestamp_ns'] - t_back) / 1e9:.2f} s after the device reopened")
    check(len(during) >= 5, "scenario 2: poses keep coming while the camera is lost")
    check(first_deg is not None, "scenario 2: poses flagged degraded while the camera is lost")
    check(first_rec is not None, "scenario 2: full poses again after the camera is back")
    if j:
        c1 = j["cameras"][1]
        check(c1["opens"] >= 2, f"scenario 2: camera 1 was reopened ({c1['opens']} opens)")
    sigterm(out, "lost", ev, args.sigterm_s)


def read_mavlink(path):
    """Messages recorded by mavlink_rx.py (dicts), in arrival order."""
    msgs = []
    try:
        for line in open(path, errors="replace"):
            try:
                msgs.append(json.loads(line))
            except ValueError:
                continue
    except OSError:
        pass
    return msgs


def finite(v):
    return all(math.isfinite(x) for x in (v if isinstance(v, list) else [v]))


def mavlink(out, gt, runs):
    """What pymavlink received on the host from the guest's ttyS1, split
    into the two daemon runs by the feeders' windows (VPE `usec` is the
    guest's CLOCK_MONOTONIC: no TIMESYNC answer comes from the host)."""
    say("MAVLink on the guest's ttyS1 -> QEMU chardev -> TCP -> pymavlink on the host")
    msgs = read_mavlink(os.path.join(out, "mavlink.jsonl"))
    counts = {}
    for m in msgs:
        counts[m.get("mavpackettype", "?")] = counts.get(m.get("mavpackettype", "?"), 0) + 1
    say(f"    received: {counts or 'nothing'}")
    vpe = [m for m in msgs if m.get("mavpackettype") == "VISION_POSITION_ESTIMATE"]
    hb = [m for m in msgs if m.get("mavpackettype") == "HEARTBEAT"]
    check(len(vpe) > 0, "pymavlink received VISION_POSITION_ESTIMATE")
    check(len(hb) > 0 and all(m["type"] == 18 and m["_comp"] == 197 for m in hb),
          "HEARTBEAT: MAV_TYPE_ONBOARD_CONTROLLER (18) from component 197")
    if not vpe:
        return
    check(all(m["_comp"] == 197 for m in vpe), "VISION_POSITION_ESTIMATE from component 197")
    keys = ["x", "y", "z", "roll", "pitch", "yaw", "covariance"]
    check(all(finite(m[k]) for m in vpe for k in keys), "no NaN or infinity in position, attitude or covariance")
    check(all(isinstance(m.get("covariance"), list) and len(m["covariance"]) == 21 for m in vpe),
          "covariance present (21 floats: the MAVLink 2 extension)")
    for name in runs:
        j = last_json(os.path.join(out, f"run-{name}.log"))
        fj = last_json(os.path.join(out, f"feed-{name}.log"))
        if not j or not fj:
            check(False, f"{name}: run and feeder reports present for the MAVLink window")
            continue
        lo = fj["start_ns"] - 1_000_000_000
        hi = fj["start_ns"] + int(fj["wall_s"] * 1e9) + 5_000_000_000
        win = [m for m in vpe if lo <= m["usec"] * 1000 <= hi]
        # Poses without a known metric scale send no position (README, "Scale").
        metric = j["published"] - j.get("scale_unobserved", 0)
        check(len(win) == metric,
              f"{name}: one VISION_POSITION_ESTIMATE per published metric pose ({len(win)} received, "
              f"{j['published']} published, {j.get('scale_unobserved', 0)} before the scale was known)")
        resets = sorted({m["reset_counter"] for m in win})
        say(f"    {name}: reset_counter values {resets}")
        if name != "nominal" or not gt:
            continue
        est = [(m["usec"] * 1000, m["x"], m["y"], m["z"]) for m in win]
        pairs = match_gt(est, gt, fj["start_ns"], fj["rate"], fj["t0_ns"])
        if len(pairs) < 10:
            check(False, f"nominal (MAVLink): only {len(pairs)} poses matched to ground truth")
            continue
        ate, scale = umeyama_ate([p[0] for p in pairs], [p[1] for p in pairs])
        gl = sum(math.dist(pairs[i][1], pairs[i + 1][1]) for i in range(len(pairs) - 1))
        say(f"    nominal trajectory from VISION_POSITION_ESTIMATE (NED): {len(pairs)} matched to ground truth, "
            f"ATE {ate * 1000:.1f} mm ({100 * ate / max(gl, 1e-9):.2f} % of the {gl:.2f} m path), sim3 scale {scale:.3f}")
        check(ate <= 0.05 * gl, "nominal (MAVLink): ATE <= 5 % of the path")


def record_killed(out, args):
    """Scenario 5: `record` killed with SIGKILL mid-recording; the partial
    bag (no footer, no summary) replays on the host: exit 0, frame sets > 0."""
    say("scenario 5 record-killed: `spherevo record` SIGKILLed mid-recording, the partial bag replays")
    status = open(os.path.join(out, "record-killed.status")).read().strip() \
        if os.path.exists(os.path.join(out, "record-killed.status")) else "?"
    say(f"    {status}")
    check(status.endswith(" 137"), "the recorder was killed by SIGKILL (exit status 137)")
    check(last_json(os.path.join(out, "record-killed.log")) is None,
          "the recorder died before it finished the bag (no summary printed)")
    bag = os.path.join(out, "killed.mcap")
    if not os.path.exists(bag) or os.path.getsize(bag) == 0:
        check(False, "the partial bag came back over 9p")
        return
    say(f"    partial bag: {os.path.getsize(bag)} bytes")
    r = subprocess.run([args.bin, "replay", bag, "--json"], capture_output=True, text=True, timeout=240)
    warn = [l for l in r.stderr.splitlines() if "warning" in l]
    for l in warn[:3]:
        say(f"    {l.strip()[:300]}")
    j = last_json_text(r.stdout) if r.returncode == 0 else None
    check(r.returncode == 0, f"host replay of the partial bag exits 0 (exit {r.returncode}: {r.stderr.strip()[-200:]})")
    check(j is not None and j.get("frames", 0) > 0,
          f"the partial bag replays frame sets ({j.get('frames') if j else None}, skipped {j.get('skipped_frames') if j else None})")
    r = subprocess.run([args.bin, "replay", bag, "--strict"], capture_output=True, text=True, timeout=240)
    check(r.returncode == 1 and "truncated" in r.stderr, "--strict refuses the partial bag (truncated)")


def gpio(out, args):
    """Scenario 3: frame sets assembled on the daemon's trigger pulses on a
    gpio-sim line; the rising edges seen by the guest's witness (gpio_edges)
    against the frame sets the recorder wrote and their timestamps (the pulse
    times the daemon reported, read back by a host replay of the bag)."""
    status = open(os.path.join(out, "gpio.txt")).read().strip() \
        if os.path.exists(os.path.join(out, "gpio.txt")) else "no result"
    say("scenario 3 gpio: " + status)
    if not status.startswith("run:"):
        check(status.startswith("not run:"), "gpio scenario set up (or the kernel has no gpio-sim)")
        return
    setup = open(os.path.join(out, "gpio-setup.txt")).read().split()
    rate = float(setup[setup.index("rate_hz") + 1])
    period_ns = 1e9 / rate
    edges = []
    for line in open(os.path.join(out, "gpio-edges.txt")):
        if line.strip().isdigit():
            edges.append(int(line))
    rec = last_json(os.path.join(out, "record-gpio.log"))
    check(rec is not None, "the recorder in gpio mode printed its JSON summary")
    if rec is None:
        return
    asm = rec["assembly"]
    pulses_in = rec["wall_s"] * rate
    say(f"    trigger {rate:.2f} Hz for {rec['wall_s']:.1f} s (~{pulses_in:.0f} pulses): "
        f"{len(edges)} rising edges seen on the line; {rec['frame_sets']} complete frame sets written, "
        f"{rec['incomplete_skipped']} incomplete; assembly {asm}")
    check(len(edges) >= 0.8 * pulses_in, f"the line pulsed at the trigger rate ({len(edges)} edges, ~{pulses_in:.0f} expected)")
    check(0.5 * len(edges) <= rec["frame_sets"] <= len(edges) + 1,
          f"frame sets assembled on the edges: {rec['frame_sets']} of {len(edges)} edges "
          f"({100.0 * rec['frame_sets'] / max(len(edges), 1):.0f} %)")
    if len(edges) >= 3:
        d = [b - a for a, b in zip(edges, edges[1:])]
        dev = sorted(abs(x - period_ns) * 1e-6 for x in d)
        say(f"    edge period: mean {sum(d) / len(d) * 1e-6:.2f} ms (nominal {period_ns * 1e-6:.2f} ms), "
            f"|deviation| median {dev[len(dev) // 2]:.3f} ms, max {dev[-1]:.3f} ms")
    bag = os.path.join(out, "gpio.mcap")
    tum = os.path.join(out, "gpio.tum")
    if not os.path.exists(bag):
        check(False, "the gpio bag came back over 9p")
        return
    r = subprocess.run([args.bin, "replay", bag, "--tum", tum, "--json"], capture_output=True, text=True, timeout=240)
    check(r.returncode == 0, f"host replay of the gpio bag (exit {r.returncode} {r.stderr.strip()[-200:]})")
    sets = [t for t, *_ in read_tum(tum)]
    if not sets or not edges:
        check(False, "frame-set timestamps and edges to compare")
        return
    # Each set's timestamp (the daemon's pulse time) against the nearest edge
    # the witness saw: the witness reads the line after the daemon set it.
    off = []
    j = 0
    for t in sets:
        while j + 1 < len(edges) and abs(edges[j + 1] - t) <= abs(edges[j] - t):
            j += 1
        off.append((edges[j] - t) * 1e-6)
    a = sorted(abs(x) for x in off)
    p95 = a[min(len(a) - 1, int(0.95 * len(a)))]
    say(f"    frame-set timestamps vs the edges ({len(off)} sets with a pose): offset median "
        f"{sorted(off)[len(off) // 2]:.3f} ms, |offset| p95 {p95:.3f} ms, max {a[-1]:.3f} ms")
    check(p95 < period_ns * 1e-6 / 4, f"every frame set sits on an edge (|offset| p95 {p95:.2f} ms < a quarter period)")


def imu(out, args):
    """The autopilot's IMU played by the host (`spherevo feed --mavlink`) into the
    guest's ttyS1: the rate request was heard, TIMESYNC answered, and the nominal
    daemon's health lines and summary say `imu ok`."""
    say("autopilot IMU: host `spherevo feed --mavlink` -> TCP -> the guest's ttyS1 -> `spherevo run`")
    fj = last_json(args.imu_feed) if args.imu_feed else None
    check(fj is not None and fj.get("imu") is not None, "the host's IMU feeder printed its JSON summary")
    if fj and fj.get("imu"):
        i = fj["imu"]
        say(f"    host feeder: {i['sent']} HIGHRES_IMU sent ({i['skipped_late']} late), "
            f"{i['timesync_answered']} TIMESYNC answered, {i['interval_requests']} SET_MESSAGE_INTERVAL heard")
        check(i["timesync_answered"] >= 3, "the guest's TIMESYNC requests reached the host autopilot")
        check(i["highres_interval_us"] == 5000, "the guest asked for HIGHRES_IMU at 200 Hz (SET_MESSAGE_INTERVAL)")
    msgs = read_mavlink(os.path.join(out, "mavlink.jsonl"))
    asks = [m for m in msgs if m.get("mavpackettype") == "COMMAND_LONG" and m.get("command") == 511]
    check(any(m.get("param1") == 105 for m in asks), "pymavlink saw MAV_CMD_SET_MESSAGE_INTERVAL for HIGHRES_IMU")
    text = ""
    p = os.path.join(out, "run-nominal.log")
    if os.path.exists(p):
        text = open(p, errors="replace").read()
    health = [l for l in text.splitlines() if " health " in l or l.rstrip().endswith(" health")]
    states = [m.group(1) for l in health for m in [re.search(r'\bimu="?([a-z]+)"?', l)] if m]
    say(f"    nominal health lines: {len(health)}, imu states {sorted(set(states))}")
    check("ok" in states, "the daemon's health line reports imu ok")
    j = last_json(p)
    if j and j.get("imu"):
        st = j["imu"]["stats"]
        say(f"    daemon: imu {j['imu']['state']}, {st['accepted']} samples accepted, "
            f"dropped {st['dropped_invalid']} invalid + {st['dropped_unsynced']} unsynced + "
            f"{st['dropped_out_of_order']} out of order, {j['imu']['late']} late for their frame set")
        check(st["accepted"] > 0, "the daemon accepted IMU samples")


def last_json_text(text):
    for line in reversed(text.splitlines()):
        line = line.strip()
        if line.startswith("{"):
            try:
                return json.loads(line)
            except ValueError:
                pass
    return None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--share", required=True)
    ap.add_argument("--console", required=True)
    ap.add_argument("--bin", required=True)
    ap.add_argument("--bag", required=True)
    ap.add_argument("--gt", help="ground truth of the bag (TUM, bag time)")
    ap.add_argument("--elapsed", type=float, default=0)
    ap.add_argument("--imu-feed", help="the host IMU feeder's log (`spherevo feed --mavlink --json`)")
    ap.add_argument("--sigterm-s", type=float, default=1.0,
                    help="bound of SIGTERM -> exit as the guest's shell measures it (default 1 s)")
    ap.add_argument("--scenarios", default=" ".join(SCENARIOS),
                    help="the scenarios the guest ran (guest.sh names; default: all)")
    args = ap.parse_args()
    out = os.path.join(args.share, "out")
    ran = args.scenarios.split()
    console = open(args.console, errors="replace").read()
    m = re.search(r"HIL-GUEST-BOOTED uptime=([0-9.]+)", console)
    say(f"guest booted to /init at {m.group(1) if m else '?'} s of guest uptime")
    say(f"scenarios: {' '.join(ran)}")
    if "capture" in ran:
        capture(out, args)
    gt = read_tum(args.gt) if args.gt else []
    sp = last_json(os.path.join(out, "speed.log"))
    rate = open(os.path.join(out, "rate")).read().strip() if os.path.exists(os.path.join(out, "rate")) else "?"
    say(f"guest pipeline speed (offline replay of 12 frame sets): "
        f"{sp['frame_sets_per_s']:.2f} frame sets/s; feed rate factor {rate} (bag: 10 fps)" if sp else "guest speed test: no result")
    if "nominal" in ran:
        nominal(out, args, gt)
    if "lost" in ran:
        lost(out, args)
    mavlink(out, gt, [n for n in ("nominal", "lost") if n in ran])
    if "nominal" in ran and args.imu_feed:
        imu(out, args)
    if "gpio" in ran:
        gpio(out, args)
    if "killed" in ran:
        record_killed(out, args)
    say(f"HIL summary: {len(FAILS)} failed checks, host time so far {args.elapsed:.0f} s")
    with open(os.path.join(out, "summary.txt"), "w") as f:
        f.write("\n".join(LINES) + "\n")
    return 1 if FAILS else 0


if __name__ == "__main__":
    sys.exit(main())
