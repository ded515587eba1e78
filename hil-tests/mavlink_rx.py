#!/usr/bin/env python3
"""Records the guest's MAVLink stream (QEMU serial port as a TCP server) with
pymavlink: one JSON object per message of interest, one per line, written as
they arrive, each with the host's receive time. Stops at --timeout or when
the guest closes the port.

With --forward-udp PORT it is also the host's end of the serial line for an
autopilot: every frame from the guest is forwarded to 127.0.0.1:PORT (where
`spherevo feed --mavlink udpin:127.0.0.1:PORT` plays the autopilot), and
every datagram coming back (HIGHRES_IMU, TIMESYNC answers, HEARTBEAT) is
written to the guest's serial port, as an autopilot on that wire would."""
import argparse
import json
import os
import signal
import socket
import sys
import threading
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

KEEP = {"VISION_POSITION_ESTIMATE", "ODOMETRY", "HEARTBEAT", "TIMESYNC", "COMMAND_LONG"}


def pump_to_guest(sock, conn, stop, counts):
    """Datagrams from the fake autopilot into the guest's serial port."""
    sock.settimeout(0.2)
    while not stop["now"]:
        try:
            data, _ = sock.recvfrom(4096)
        except socket.timeout:
            continue
        except OSError:
            break
        try:
            conn.write(data)
        except (OSError, ConnectionError):
            break
        counts["to_guest_bytes"] += len(data)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--timeout", type=float, default=600)
    ap.add_argument("--forward-udp", type=int, default=0,
                    help="forward the guest's frames to 127.0.0.1:PORT and the answers back")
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
    counts = {"to_guest_bytes": 0, "to_autopilot": 0}
    fwd = None
    if a.forward_udp:
        fwd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        fwd.bind(("127.0.0.1", 0))
        threading.Thread(target=pump_to_guest, args=(fwd, conn, stop, counts), daemon=True).start()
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
            if fwd is not None:
                try:
                    fwd.sendto(m.get_msgbuf(), ("127.0.0.1", a.forward_udp))
                    counts["to_autopilot"] += 1
                except OSError:
                    pass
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
    stop["now"] = True
    print(f"mavlink_rx: {n} messages", end="")
    if fwd is not None:
        print(f", {counts['to_autopilot']} forwarded to the autopilot, "
              f"{counts['to_guest_bytes']} bytes from it to the guest", end="")
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
