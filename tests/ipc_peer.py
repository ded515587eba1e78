#!/usr/bin/env python3
"""An iceoryx2 peer of spherevo's pose service as a third party writes one.

Unlike scripts/pose_subscriber.py (which creates the service with spherevo's
[publish.ipc] settings), this peer opens or creates the service the way
iceoryx2's own Python examples do: `open_or_create()` with nothing set, so
the service gets iceoryx2's default settings (subscriber buffer 2, ...) when
this peer comes first. The subscriber takes the default buffer too.

    tests/ipc_peer.py --service spherevo/pose --ready /tmp/ready --json
    tests/ipc_peer.py --service S --count 10 --got /tmp/got --timeout 30

--ready FILE is created once subscribed, --got FILE once the first pose
arrived (a test then knows when to kill this peer). --json prints one
summary object as the last line of stdout:
{"received", "first_sequence", "last_sequence", "in_order", "settings"}
with the service's settings as this peer sees them. Exit status: 0, or 2
when nothing was received.
"""

import argparse
import ctypes
import json
import sys
import time

import iceoryx2 as iox2


class RigPose(ctypes.Structure):
    """ctypes mirror of spherevo::publish::RigPose (256 bytes, repr(C))."""

    _fields_ = [
        ("timestamp_ns", ctypes.c_uint64),
        ("sequence", ctypes.c_uint64),
        ("position_m", ctypes.c_double * 3),
        ("orientation_wxyz", ctypes.c_double * 4),
        ("covariance", ctypes.c_double * 21),
        ("reset_counter", ctypes.c_uint32),
        ("status", ctypes.c_uint32),
        ("inliers", ctypes.c_uint32),
        ("cameras_used", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "RigPose"


assert ctypes.sizeof(RigPose) == 256, ctypes.sizeof(RigPose)


def settings_of(service) -> dict:
    """The service's settings, as far as these bindings expose them."""
    out = {}
    try:
        c = service.static_config
        c = c() if callable(c) else c
        for key in ("history_size", "subscriber_max_buffer_size", "max_subscribers",
                    "max_publishers", "has_safe_overflow"):
            v = getattr(c, key, None)
            v = v() if callable(v) else v
            if v is not None:
                out[key] = v
    except Exception as e:  # noqa: BLE001 - informational only
        out["error"] = str(e)
    return out


def touch(path: str) -> None:
    with open(path, "w", encoding="utf-8") as f:
        f.write("ok\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--service", default="spherevo/pose")
    ap.add_argument("--count", type=int, default=0, help="stop after N poses (0: no limit)")
    ap.add_argument("--timeout", type=float, default=30.0, help="stop after S seconds")
    ap.add_argument("--idle", type=float, default=0.0,
                    help="stop S seconds after the last pose, once one was received")
    ap.add_argument("--ready", help="create this file once subscribed")
    ap.add_argument("--got", help="create this file once the first pose arrived")
    ap.add_argument("--json", action="store_true", help="print a JSON summary last")
    args = ap.parse_args()

    iox2.set_log_level_from_env_or(iox2.LogLevel.Warn)
    node = (
        iox2.NodeBuilder.new()
        .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        .create(iox2.ServiceType.Ipc)
    )
    # iceoryx2's defaults: no history, buffer, or port counts requested.
    service = (
        node.service_builder(iox2.ServiceName.new(args.service))
        .publish_subscribe(RigPose)
        .open_or_create()
    )
    subscriber = service.subscriber_builder().create()
    if args.ready:
        touch(args.ready)

    received = 0
    first = last = None
    in_order = True
    start = time.monotonic()
    last_rx = None
    while True:
        now = time.monotonic()
        if args.timeout and now - start > args.timeout:
            break
        if args.idle and last_rx is not None and now - last_rx > args.idle:
            break
        if args.count and received >= args.count:
            break
        sample = subscriber.receive()
        if sample is None:
            time.sleep(0.001)
            continue
        p = RigPose.from_buffer_copy(sample.payload().contents)
        sample.delete()
        received += 1
        last_rx = time.monotonic()
        if first is None:
            first = p.sequence
            if args.got:
                touch(args.got)
        if last is not None and p.sequence <= last:
            in_order = False
        last = p.sequence

    if args.json:
        print(json.dumps({
            "received": received,
            "first_sequence": first,
            "last_sequence": last,
            "in_order": in_order,
            "settings": settings_of(service),
        }), flush=True)
    return 0 if received > 0 else 2


if __name__ == "__main__":
    sys.exit(main())
