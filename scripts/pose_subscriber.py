#!/usr/bin/env python3
"""Subscribe to spherevo's iceoryx2 pose service and print or record the poses.

Uses iceoryx2's own Python bindings (`pip install iceoryx2`, the same version
as the Rust crate) and a ctypes mirror of the `RigPose` payload (see
src/publish/rig_pose.rs: repr(C), 256 bytes, type name "RigPose").

    scripts/pose_subscriber.py                      # print every pose
    scripts/pose_subscriber.py --count 300 --tum received.tum --json
    scripts/pose_subscriber.py --timeout 10 --idle 2 --ready /tmp/ready

--json prints one summary object as the last line of stdout:
{"received", "first_sequence", "last_sequence", "in_order", "duplicates",
 "missing", "non_finite"}. Exit status: 0, or 2 when nothing was received.
"""

import argparse
import ctypes
import json
import math
import sys
import time

import iceoryx2 as iox2


class RigPose(ctypes.Structure):
    """ctypes mirror of spherevo::publish::RigPose."""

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
assert RigPose.covariance.offset == 72 and RigPose.cameras_used.offset == 252

STATUS_BITS = {1: "ok", 2: "degraded", 4: "lost", 8: "scale-unobserved"}


def status_names(bits: int) -> str:
    return ",".join(n for b, n in STATUS_BITS.items() if bits & b) or "none"


def tum_line(p: RigPose) -> str:
    w, x, y, z = p.orientation_wxyz
    t = p.timestamp_ns
    px, py, pz = p.position_m
    return (
        f"{t // 1_000_000_000}.{t % 1_000_000_000:09d} "
        f"{px:.9f} {py:.9f} {pz:.9f} {x:.9f} {y:.9f} {z:.9f} {w:.9f}"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--service", default="spherevo/pose")
    ap.add_argument("--count", type=int, default=0, help="stop after N poses (0: no limit)")
    ap.add_argument("--timeout", type=float, default=0.0, help="stop after S seconds (0: none)")
    ap.add_argument("--idle", type=float, default=0.0,
                    help="stop S seconds after the last pose, once one was received")
    ap.add_argument("--tum", help="write the received poses as a TUM trajectory")
    ap.add_argument("--ready", help="create this file once subscribed")
    ap.add_argument("--buffer", type=int, default=16,
                    help="subscriber buffer (samples, at most the service's)")
    ap.add_argument("--quiet", action="store_true", help="do not print each pose")
    ap.add_argument("--json", action="store_true", help="print a JSON summary last")
    args = ap.parse_args()

    iox2.set_log_level_from_env_or(iox2.LogLevel.Warn)
    node = (
        iox2.NodeBuilder.new()
        .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        .create(iox2.ServiceType.Ipc)
    )
    # Dead nodes of crashed processes would otherwise keep stale shared memory.
    try:
        node.try_cleanup_dead_nodes()
    except Exception:  # noqa: BLE001 - best effort, another process may clean them
        pass
    # Created with spherevo's [publish.ipc] defaults when this subscriber comes
    # first, so that the publisher can open it.
    service = (
        node.service_builder(iox2.ServiceName.new(args.service))
        .publish_subscribe(RigPose)
        .enable_safe_overflow(True)
        .history_size(1)
        .subscriber_max_buffer_size(max(16, args.buffer))
        .max_subscribers(8)
        .max_publishers(2)
        .open_or_create()
    )
    subscriber = service.subscriber_builder().buffer_size(args.buffer).create()
    if args.ready:
        with open(args.ready, "w", encoding="utf-8") as f:
            f.write("ready\n")

    tum = open(args.tum, "w", encoding="utf-8") if args.tum else None
    received = 0
    first = last = None
    in_order = True
    duplicates = 0
    missing = 0
    non_finite = 0
    start = time.monotonic()
    last_rx = None
    try:
        while True:
            now = time.monotonic()
            if args.timeout and now - start > args.timeout:
                break
            if args.idle and last_rx is not None and now - last_rx > args.idle:
                break
            got = False
            while True:
                sample = subscriber.receive()
                if sample is None:
                    break
                p = RigPose.from_buffer_copy(sample.payload().contents)
                sample.delete()
                got = True
                received += 1
                last_rx = time.monotonic()
                seq = p.sequence
                if first is None:
                    first = seq
                if last is not None:
                    if seq == last:
                        duplicates += 1
                    elif seq < last:
                        in_order = False
                    else:
                        missing += seq - last - 1
                last = seq
                values = list(p.position_m) + list(p.orientation_wxyz) + list(p.covariance)
                if not all(math.isfinite(v) for v in values):
                    non_finite += 1
                if tum:
                    tum.write(tum_line(p) + "\n")
                if not args.quiet:
                    x, y, z = p.position_m
                    print(
                        f"seq {seq} t {p.timestamp_ns / 1e9:.6f} s "
                        f"p [{x:.4f} {y:.4f} {z:.4f}] m status {status_names(p.status)} "
                        f"inliers {p.inliers} cameras {p.cameras_used} reset {p.reset_counter}",
                        flush=True,
                    )
                if args.count and received >= args.count:
                    break
            if args.count and received >= args.count:
                break
            if not got:
                time.sleep(0.001)
    except KeyboardInterrupt:
        pass
    finally:
        if tum:
            tum.close()

    if args.json:
        print(json.dumps({
            "received": received,
            "first_sequence": first,
            "last_sequence": last,
            "in_order": in_order,
            "duplicates": duplicates,
            "missing": missing,
            "non_finite": non_finite,
        }))
    return 0 if received > 0 else 2


if __name__ == "__main__":
    sys.exit(main())
