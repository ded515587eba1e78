#!/usr/bin/env python3
"""Read spherevo's MAVLink output with pymavlink and check it.

    scripts/mavlink_check.py udpin:127.0.0.1:14550 --count 60 --json
    scripts/mavlink_check.py /dev/pts/5 --baud 921600 --tum est.tum --json

Counts VISION_POSITION_ESTIMATE (#102), ODOMETRY (#331) and HEARTBEATs
(type 18 = MAV_TYPE_ONBOARD_CONTROLLER, component 197), checks that no field
is NaN and that the covariance extension is present (MAVLink 2), and with
--tum compares the positions and yaw with the TUM trajectory spherevo wrote
(rig world: x right, y down, z forward) converted to NED with the default
mounting (north = z, east = x, down = y). --timesync-offset-ms makes this
script play the autopilot: it answers TIMESYNC requests with its clock
shifted by the offset, so `usec` can be checked against the shifted clock.

Prints one JSON object as the last line of stdout with --json. Exit status:
0 when every check passed, 1 otherwise.
"""

import argparse
import bisect
import json
import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402


def read_tum(path):
    rows = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            parts = line.split()
            if len(parts) != 8 or line.startswith("#"):
                continue
            sec, frac = (parts[0].split(".") + ["0"])[:2]
            t_ns = int(sec) * 1_000_000_000 + int((frac + "000000000")[:9])
            x, y, z, qx, qy, qz, qw = map(float, parts[1:])
            rows.append((t_ns, (x, y, z), (qw, qx, qy, qz)))
    return rows


def rig_to_ned(p):
    """Default mounting: rig z -> north, rig x -> east, rig y -> down."""
    x, y, z = p
    return (z, x, y)


def yaw_of_rig_quat(q):
    """Yaw (rad) of R_N_body = R_br R_W_rig R_br^T for the default mounting."""
    w, x, y, z = q
    # Rotation matrix of the rig quaternion.
    r = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    # Body axes in rig indices: body x = rig z (2), y = rig x (0), z = rig y (1).
    idx = [2, 0, 1]
    n = [[r[idx[i]][idx[j]] for j in range(3)] for i in range(3)]
    return math.atan2(n[1][0], n[0][0])


def angle_diff(a, b):
    d = (a - b + math.pi) % (2 * math.pi) - math.pi
    return abs(d)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("url", help="udpin:ADDR:PORT, udpout:HOST:PORT or a serial device")
    ap.add_argument("--baud", type=int, default=921600)
    ap.add_argument("--count", type=int, default=0,
                    help="stop after N VISION_POSITION_ESTIMATE (0: no limit)")
    ap.add_argument("--timeout", type=float, default=20.0, help="stop after S seconds")
    ap.add_argument("--idle", type=float, default=0.0,
                    help="stop S seconds after the last message, once one arrived")
    ap.add_argument("--tum", help="compare positions with this TUM file (read at the end)")
    ap.add_argument("--tol-m", type=float, default=1e-3, help="position tolerance (m)")
    ap.add_argument("--ready", help="create this file once the port is open")
    ap.add_argument("--timesync-offset-ms", type=float, default=None,
                    help="answer TIMESYNC requests as an autopilot whose clock is ahead by this")
    ap.add_argument("--min-count", type=int, default=1,
                    help="fail unless at least this many VISION_POSITION_ESTIMATE arrived")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    if args.url.startswith(("udpin:", "udpout:", "udp:", "tcp:")):
        conn = mavutil.mavlink_connection(args.url, source_system=1, source_component=1)
    else:
        conn = mavutil.mavlink_connection(args.url, baud=args.baud, source_system=1,
                                          source_component=1)
    conn.mav.robust_parsing = True
    if args.ready:
        with open(args.ready, "w", encoding="utf-8") as f:
            f.write("ready\n")

    vpe = []
    odometry = 0
    heartbeats_ok = 0
    heartbeats_other = 0
    components = set()
    nan_messages = 0
    covariance_missing = 0
    bad_data = 0
    timesync_requests = 0
    timesync_answered = 0
    mavlink_versions = set()
    offset_ns = None if args.timesync_offset_ms is None else int(args.timesync_offset_ms * 1e6)

    start = time.monotonic()
    last_rx = None
    while True:
        now = time.monotonic()
        if args.timeout and now - start > args.timeout:
            break
        if args.idle and last_rx is not None and now - last_rx > args.idle:
            break
        if args.count and len(vpe) >= args.count:
            break
        msg = conn.recv_match(blocking=True, timeout=0.05)
        if msg is None:
            continue
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            bad_data += 1
            continue
        last_rx = time.monotonic()
        src_comp = msg.get_srcComponent()
        components.add(src_comp)
        if hasattr(msg, "get_header") and getattr(msg.get_header(), "incompat_flags", None) is not None:
            mavlink_versions.add(2 if msg.get_msgbuf()[0] == 0xFD else 1)
        fields = msg.to_dict()
        if mtype == "VISION_POSITION_ESTIMATE":
            values = [fields[k] for k in ("x", "y", "z", "roll", "pitch", "yaw")]
            cov = fields.get("covariance")
            if cov is None or len(cov) != 21:
                covariance_missing += 1
                cov = []
            if not all(math.isfinite(v) for v in values + list(cov)):
                nan_messages += 1
            vpe.append({
                "usec": fields["usec"],
                "p": values[:3],
                "yaw": values[5],
                "reset_counter": fields.get("reset_counter"),
                "comp": src_comp,
                "var": [cov[i] for i in (0, 6, 11, 15, 18, 20)] if cov else [],
            })
        elif mtype == "ODOMETRY":
            odometry += 1
            vals = [v for k, v in fields.items() if isinstance(v, float)]
            vals += list(fields.get("pose_covariance", [])) + list(fields.get("velocity_covariance", []))
            if not all(math.isfinite(v) for v in vals):
                nan_messages += 1
        elif mtype == "HEARTBEAT":
            if fields["type"] == 18 and src_comp == 197:
                heartbeats_ok += 1
            else:
                heartbeats_other += 1
        elif mtype == "TIMESYNC":
            if fields["tc1"] == 0:
                timesync_requests += 1
                if offset_ns is not None:
                    remote = time.monotonic_ns() + offset_ns
                    conn.mav.timesync_send(remote, fields["ts1"])
                    timesync_answered += 1

    summary = {
        "vision_position_estimate": len(vpe),
        "odometry": odometry,
        "heartbeat_type18_comp197": heartbeats_ok,
        "heartbeat_other": heartbeats_other,
        "components": sorted(components),
        "nan_messages": nan_messages,
        "covariance_missing": covariance_missing,
        "bad_data": bad_data,
        "timesync_requests": timesync_requests,
        "timesync_answered": timesync_answered,
        "mavlink2": 2 in mavlink_versions or not mavlink_versions,
        "usec_first": vpe[0]["usec"] if vpe else None,
        "usec_last": vpe[-1]["usec"] if vpe else None,
        "usec_increasing": all(b["usec"] > a["usec"] for a, b in zip(vpe, vpe[1:])),
        "reset_counters": sorted({v["reset_counter"] for v in vpe if v["reset_counter"] is not None}),
        "min_variance": min((min(v["var"]) for v in vpe if v["var"]), default=None),
    }
    ok = (len(vpe) >= args.min_count and nan_messages == 0 and covariance_missing == 0
          and all(v["comp"] == 197 for v in vpe))

    if args.tum:
        rows = read_tum(args.tum)
        summary["tum_poses"] = len(rows)
        times = [t // 1000 for t, _, _ in rows]
        shift = 0 if offset_ns is None else offset_ns // 1000
        matched = 0
        max_err = 0.0
        max_yaw_err = 0.0
        for v in vpe:
            # Nearest TUM pose in time (the autopilot's clock is shifted by the
            # offset this script played, up to the filter's error).
            u = v["usec"] - shift
            k = bisect.bisect_left(times, u)
            best = min((j for j in (k - 1, k) if 0 <= j < len(times)),
                       key=lambda j: abs(times[j] - u), default=None)
            if best is None or abs(times[best] - u) > 5000:
                continue
            hit = (rows[best][1], rows[best][2])
            ned = rig_to_ned(hit[0])
            err = math.dist(ned, v["p"])
            max_err = max(max_err, err)
            max_yaw_err = max(max_yaw_err, angle_diff(yaw_of_rig_quat(hit[1]), v["yaw"]))
            matched += 1
        summary["tum_matched"] = matched
        summary["tum_max_position_error_m"] = max_err
        summary["tum_max_yaw_error_rad"] = max_yaw_err
        ok = ok and matched == len(vpe) and max_err <= args.tol_m and max_yaw_err <= 1e-3

    summary["ok"] = ok
    if args.json:
        print(json.dumps(summary))
    else:
        for k, v in summary.items():
            print(f"{k}: {v}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
