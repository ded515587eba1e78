#!/usr/bin/env python3
"""Judges the systemd guest's run (hil-tests/run-systemd) on the host and prints
its summary: the package as installed, time to READY=1, the watchdog restart
(hang detected after N s, restarted after M s), the SIGKILL restart, poses
received by pymavlink (host) and by the iceoryx2 consumer (guest) in each of
the daemon's three lives, health lines in the journal, the clean stop.

Times: events.txt, systemd's *TimestampMonotonic, `journalctl -o
short-monotonic`, MAVLink VPE `usec` and the consumer's `t` are all the guest's
CLOCK_MONOTONIC."""
import argparse
import json
import math
import os
import re
import sys

FAILED = []


def say(s):
    print(f"HIL-SYSTEMD: {s}")


def check(ok, what):
    if not ok:
        FAILED.append(what)
    say(f"{'ok  ' if ok else 'FAIL'} {what}")
    return ok


def read_lines(path):
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            return f.read().splitlines()
    except OSError:
        return []


def read_events(out):
    ev = {}
    for line in read_lines(os.path.join(out, "events.txt")):
        parts = line.split()
        if len(parts) == 2 and parts[1].isdigit() and int(parts[1]) > 0:
            ev[parts[0]] = int(parts[1]) * 1e-6  # seconds
    return ev


def read_kv(path):
    kv = {}
    for line in read_lines(path):
        k, _, v = line.partition(" ")
        kv.setdefault(k, []).append(v)
    return kv


def windows(ev):
    """The daemon's three lives: from READY to the next disruption."""
    spans = [("first start", "ready", "hang"), ("after the watchdog restart", "hang-ready", "kill"),
             ("after the SIGKILL restart", "kill-ready", "stop")]
    return [(name, ev.get(a), ev.get(b)) for name, a, b in spans]


def count_in(times, lo, hi):
    if lo is None or hi is None:
        return 0
    return sum(1 for t in times if lo <= t < hi)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--share", required=True)
    ap.add_argument("--console", required=True)
    ap.add_argument("--deb", required=True)
    ap.add_argument("--elapsed", type=float, default=0)
    a = ap.parse_args()
    out = os.path.join(a.share, "out")
    ev = read_events(out)

    # ---- the package ----
    pkg = read_kv(os.path.join(out, "package.txt"))
    say(f"package {os.path.basename(a.deb)}: {' '.join(pkg.get('package', ['?']))}")
    check(pkg.get("is-enabled") == ["enabled"], f"unit enabled on install ({pkg.get('is-enabled')})")
    user = " ".join(pkg.get("user", []))
    check("(video)" in user and "(dialout)" in user, f"system user: {user}")
    conffiles = [c.split()[0] for c in pkg.get("conffile", [])]
    check("/etc/spherevo/spherevo.toml" in conffiles and len(conffiles) >= 3,
          f"conffiles: {' '.join(conffiles)}")
    say("installed files: " + " ".join(f for f in pkg.get("file", []) if "." in os.path.basename(f)
                                          or f.endswith("/spherevo")))

    # ---- readiness ----
    ready = ev.get("ready", 0) - ev.get("exec-start", 0) if "ready" in ev and "exec-start" in ev else None
    check(ready is not None and 0 < ready < 30,
          f"READY=1 {ready:.2f} s after exec (systemctl start returned after "
          f"{ev.get('ready', 0) - ev.get('start', 0):.2f} s; TimeoutStartSec=30)" if ready is not None
          else "READY=1 (never)")

    # ---- watchdog ----
    journal = read_lines(os.path.join(out, "journal.txt"))
    t_wd = None
    for line in journal:
        m = re.match(r"^\[\s*([0-9.]+)\].*spherevo\.service: Watchdog timeout", line)
        if m:
            t_wd = float(m.group(1))
            break
    if check(t_wd is not None and "hang" in ev, "watchdog timeout in the journal after the hang"):
        say(f"hang detected after {t_wd - ev['hang']:.2f} s (WatchdogSec=5)")
    restarted = "hang-restarted" in ev and "hang-ready" in ev
    if check(restarted, "restarted by systemd after the watchdog"):
        say(f"watchdog: restarted after {ev['hang-restarted'] - ev['hang']:.2f} s, READY again after "
            f"{ev['hang-ready'] - ev['hang']:.2f} s (RestartSec=2)")

    wd = sum(1 for line in journal if "spherevo.service: Watchdog timeout" in line)
    stop_kv = read_kv(os.path.join(out, "stop.txt"))
    say(f"restarts in the run: {' '.join(stop_kv.get('nrestarts', ['?']))} "
        f"({wd} watchdog timeouts, 1 of them forced by the hook; 1 SIGKILL)")

    # ---- SIGKILL ----
    if check("kill-restarted" in ev and "kill-ready" in ev, "restarted by systemd after SIGKILL"):
        say(f"SIGKILL: restarted after {ev['kill-restarted'] - ev['kill']:.2f} s, READY again after "
            f"{ev['kill-ready'] - ev['kill']:.2f} s")

    # ---- poses: MAVLink on the host, iceoryx2 in the guest ----
    vpe, hb, bad, ts = [], 0, 0, []
    for line in read_lines(os.path.join(out, "mavlink.jsonl")):
        try:
            m = json.loads(line)
        except ValueError:
            continue
        if m.get("mavpackettype") == "VISION_POSITION_ESTIMATE":
            if not all(math.isfinite(float(m.get(k, float("nan")))) for k in ("x", "y", "z")):
                bad += 1
            vpe.append(m["usec"] * 1e-6)
        elif m.get("mavpackettype") == "HEARTBEAT" and m.get("_comp") == 197:
            hb += 1
        elif m.get("mavpackettype") == "TIMESYNC" and m.get("_comp") == 197 and m.get("tc1") == 0:
            ts.append(m["ts1"] * 1e-9)  # the daemon's request: its CLOCK_MONOTONIC
    sub, sub_status = [], []
    for line in read_lines(os.path.join(out, "subscriber.log")):
        m = re.match(r"^seq \d+ t ([0-9.]+) s .* status (0x[0-9a-f]+)", line)
        if m:
            sub.append(float(m.group(1)))
            sub_status.append((float(m.group(1)), int(m.group(2), 16)))
    check(hb > 0 and bad == 0, f"MAVLink: {len(vpe)} VPE, {hb} HEARTBEAT from component 197, {bad} not finite")
    # Poses reach MAVLink only once the metric scale is known (README "Scale");
    # a slow guest may not get there in a phase: the MAVLink link of each life
    # is then shown by the daemon's TIMESYNC requests, and its poses by iceoryx2.
    for name, lo, hi in windows(ev):
        nm, ni, nt = count_in(vpe, lo, hi), count_in(sub, lo, hi), count_in(ts, lo, hi)
        metric = sum(1 for t, st in sub_status if lo is not None and hi is not None and lo <= t < hi and not st & 8)
        span = f"{hi - lo:.0f} s" if lo is not None and hi is not None else "?"
        check(ni > 0 and nt > 0 and (nm > 0 or metric == 0),
              f"{name} ({span}): iceoryx2 consumer {ni} poses ({metric} with a metric scale), "
              f"pymavlink {nm} VISION_POSITION_ESTIMATE, {nt} TIMESYNC from the daemon")
    say(f"iceoryx2 consumer: one subscriber for the whole run, {len(sub)} poses "
        "(it reconnected to each restarted publisher)")

    # ---- journal ----
    health = []
    for line in read_lines(os.path.join(out, "journal.json")):
        try:
            e = json.loads(line)
        except ValueError:
            continue
        if e.get("MESSAGE") == "health":
            health.append(e)
    check(len(health) >= 3, f"journalctl -u spherevo: {len(health)} health lines, {len(journal)} lines")
    say("journal excerpt (journalctl -u spherevo -o short-monotonic; health fields from -o json):")
    fields = ("FPS", "POSES", "OK", "SCALE_UNOBSERVED", "INLIERS", "LATENCY_P99_MS", "DROPPED", "RESETS", "IPC")

    def health_text(e):
        return " ".join(f"{k.lower()}={e['F_' + k]}" for k in fields if "F_" + k in e)

    for e in health[:2] + health[len(health) // 2:len(health) // 2 + 1]:
        print(f"    [{int(e.get('__MONOTONIC_TIMESTAMP', 0)) * 1e-6:10.3f}] spherevo: health {health_text(e)}")
    keep = [l for l in journal if re.search(
        r"Watchdog|Main process exited|Failed with|Scheduled restart|Started|Stopped|Stopping|test hook|stopping", l)]
    for line in keep[:16]:
        print(f"    {line}")
    # ---- clean stop ----
    stop = read_kv(os.path.join(out, "stop.txt"))
    took = ev.get("stopped", 0) - ev.get("stop", 0)
    check(stop.get("state") == ["inactive/dead"] and stop.get("result") == ["success"]
          and stop.get("exec_main_status") == ["0"],
          f"systemctl stop: {took:.2f} s, {stop.get('state')}, result {stop.get('result')}, "
          f"exit status {stop.get('exec_main_status')}")
    shm = read_lines(os.path.join(out, "shm-after.txt"))
    say(f"/dev/shm after the stop: {len(shm)} entries {shm[:4]}")

    say(f"total {a.elapsed:.0f} s (host side, before these checks)")
    if FAILED:
        say(f"{len(FAILED)} check(s) failed")
        return 1
    say("all checks passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
