#!/usr/bin/env python3
"""Records the guest's MAVLink stream (QEMU serial port as a TCP server) with
pymavlink: one JSON object per message of interest, one per line, written as
they arrive, each with the host's receive time. Stops at --timeout or when
the guest closes the port."""
import argparse
import json
import os
import signal
import socket
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

KEEP = {"VISION_POSITION_ESTIMATE", "ODOMETRY", "HEARTBEAT", "TIMESYNC"}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--timeout", type=float, default=600)
    a = ap.parse_args()
    end = time.monotonic() + a.timeout
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    conn = None
    while conn is None and time.monotonic() < end and not stop["now"]:
        try:
            socket.create_connection(("127.0.0.1", a.port), timeout=1).close()
            conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{a.port}", source_system=255)
        except OSError:
            time.sleep(0.2)
    if conn is None:
        print("mavlink_rx: could not connect", file=sys.stderr)
        return 1
    n = 0
    with open(a.out, "w") as f:
        while time.monotonic() < end and not stop["now"]:
            try:
                m = conn.recv_match(blocking=True, timeout=0.5)
            except (OSError, ConnectionError) as e:
                print(f"mavlink_rx: {e}", file=sys.stderr)
                break
            if m is None:
                continue
            t = m.get_type()
            if t not in KEEP:
                continue
            d = m.to_dict()
            d["_host_t"] = time.time()
            d["_sys"] = m.get_srcSystem()
            d["_comp"] = m.get_srcComponent()
            f.write(json.dumps(d, default=list) + "\n")
            f.flush()
            n += 1
    print(f"mavlink_rx: {n} messages")
    return 0


if __name__ == "__main__":
    sys.exit(main())
