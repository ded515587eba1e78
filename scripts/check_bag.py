#!/usr/bin/env python3
"""Check a spherevo bag with the reference Python MCAP reader.

Opens BAG with the `mcap` package (chunk CRCs checked), decodes every message
with `mcap-protobuf-support` (the schemas embedded in the bag, nothing from
spherevo), and checks the contract of docs/contracts.md "Bag":

- a `rig.toml` attachment that parses as TOML and has [[cameras]] blocks;
- one `/cam{i}/image` channel per camera, `foxglove.RawImage`, protobuf;
- every image mono8, of the rig's size, step >= width, len(data) == step * height,
  frame_id = the camera's name, timestamp = log time;
- `/rig/ground_truth` (optional): `foxglove.PoseInFrame`, frame_id "world",
  unit quaternion, timestamp = log time;
- `/imu` (optional): `sensor_msgs/msg/Imu`, `ros2msg` schema, `cdr` messages,
  decoded by `mcap-ros2-support` from the schema text in the bag: frame_id
  "imu", header.stamp = log time, orientation_covariance[0] = -1 (no
  orientation), finite angular velocity and linear acceleration; and rig.toml
  has an [imu] block;
- every frame set (log time) has one image from every camera;
- message counts match the summary statistics.

Prints the message count per channel and the attachment names, then `OK` or
the problems found. Exit status 0 if the bag is fine, 1 if any problem was
found, 2 if it could not be read at all.

`--print-imu N` prints the first N IMU samples as `imu T_NS GX GY GZ AX AY AZ`
lines (for tests that compare values).

    pip install mcap mcap-protobuf-support mcap-ros2-support
    python3 scripts/check_bag.py BAG [--quiet] [--print-imu N]
"""

import argparse
import math
import sys
import tomllib
from collections import Counter, defaultdict

try:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
    from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory
except ImportError as e:  # pragma: no cover
    print(
        f"check_bag: {e}; run `pip install mcap mcap-protobuf-support mcap-ros2-support`",
        file=sys.stderr,
    )
    sys.exit(2)

IMAGE_SCHEMA = "foxglove.RawImage"
POSE_SCHEMA = "foxglove.PoseInFrame"
GROUND_TRUTH_TOPIC = "/rig/ground_truth"
IMU_TOPIC = "/imu"
IMU_SCHEMA = "sensor_msgs/msg/Imu"
MAX_PROBLEMS_SHOWN = 20


def image_topic(i):
    return f"/cam{i}/image"


def stamp_ns(msg):
    return msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos


class Checker:
    def __init__(self, path, print_imu=0):
        self.path = path
        self.problems = []
        self.print_imu = print_imu
        self.imu_printed = 0
        self.rig_has_imu = False

    def problem(self, text):
        self.problems.append(text)

    def check(self):
        with open(self.path, "rb") as f:
            reader = make_reader(
                f,
                validate_crcs=True,
                decoder_factories=[DecoderFactory(), Ros2DecoderFactory()],
            )
            summary = reader.get_summary()
            if summary is None:
                self.problem("no summary section (unindexed bag)")
                return None
            attachments = list(reader.iter_attachments())
            cameras = self.check_rig(attachments)
            topics = self.check_channels(summary, cameras)
            counts = self.check_messages(reader, cameras, topics)
            stats = summary.statistics
            if stats is not None:
                for channel_id, n in stats.channel_message_counts.items():
                    channel = summary.channels.get(channel_id)
                    topic = channel.topic if channel else f"channel {channel_id}"
                    if counts.get(topic, 0) != n:
                        self.problem(
                            f"{topic}: {counts.get(topic, 0)} messages read, "
                            f"the statistics say {n}"
                        )
            return counts, [a.name for a in attachments]

    def check_rig(self, attachments):
        rigs = [a for a in attachments if a.name == "rig.toml"]
        if len(rigs) != 1:
            self.problem(f"{len(rigs)} attachments named rig.toml, expected 1")
            return []
        try:
            rig = tomllib.loads(rigs[0].data.decode("utf-8"))
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
            self.problem(f"rig.toml does not parse: {e}")
            return []
        self.rig_has_imu = isinstance(rig.get("imu"), dict)
        cameras = rig.get("cameras")
        if not isinstance(cameras, list) or not cameras:
            self.problem("rig.toml has no [[cameras]] block")
            return []
        out = []
        for i, cam in enumerate(cameras):
            try:
                out.append((str(cam["name"]), int(cam["width"]), int(cam["height"])))
            except (KeyError, TypeError, ValueError) as e:
                self.problem(f"rig.toml camera {i}: missing or bad name/width/height ({e})")
                return []
        return out

    def check_channels(self, summary, cameras):
        """Returns {topic: role}, role = camera index or "gt"."""
        by_topic = defaultdict(list)
        for channel in summary.channels.values():
            by_topic[channel.topic].append(channel)
        roles = {}
        for topic, channels in by_topic.items():
            if len(channels) > 1:
                self.problem(f"{topic}: {len(channels)} channels")
        expected = {image_topic(i): i for i in range(len(cameras))}
        for topic, i in expected.items():
            if topic not in by_topic:
                self.problem(f"{topic}: missing (camera {i}, `{cameras[i][0]}`)")
                continue
            if self.check_schema(summary, by_topic[topic][0], IMAGE_SCHEMA):
                roles[topic] = i
        for topic in by_topic:
            if topic.startswith("/cam") and topic.endswith("/image") and topic not in expected:
                self.problem(f"{topic}: an image channel the rig does not describe")
        if GROUND_TRUTH_TOPIC in by_topic:
            if self.check_schema(summary, by_topic[GROUND_TRUTH_TOPIC][0], POSE_SCHEMA):
                roles[GROUND_TRUTH_TOPIC] = "gt"
        if IMU_TOPIC in by_topic:
            channel = by_topic[IMU_TOPIC][0]
            schema = summary.schemas.get(channel.schema_id)
            got = None if schema is None else (schema.name, schema.encoding)
            if channel.message_encoding != "cdr":
                self.problem(f"{IMU_TOPIC}: message encoding {channel.message_encoding!r}")
            elif got != (IMU_SCHEMA, "ros2msg"):
                self.problem(f"{IMU_TOPIC}: schema {got}, expected ({IMU_SCHEMA!r}, 'ros2msg')")
            else:
                roles[IMU_TOPIC] = "imu"
            if not self.rig_has_imu:
                self.problem(f"{IMU_TOPIC}: the bag has an IMU but rig.toml has no [imu] block")
        return roles

    def check_schema(self, summary, channel, name):
        schema = summary.schemas.get(channel.schema_id)
        ok = True
        if channel.message_encoding != "protobuf":
            self.problem(f"{channel.topic}: message encoding {channel.message_encoding!r}")
            ok = False
        if schema is None or schema.name != name or schema.encoding != "protobuf":
            got = None if schema is None else (schema.name, schema.encoding)
            self.problem(f"{channel.topic}: schema {got}, expected ({name!r}, 'protobuf')")
            ok = False
        return ok

    def check_messages(self, reader, cameras, roles):
        counts = Counter()
        sets = defaultdict(set)  # log time -> cameras seen
        for schema, channel, message, msg in reader.iter_decoded_messages(log_time_order=True):
            topic = channel.topic
            index = counts[topic]
            counts[topic] += 1
            where = f"{topic} message #{index} (log time {message.log_time} ns)"
            role = roles.get(topic)
            if role is None:
                continue
            if role == "imu":
                self.check_imu(where, message.log_time, msg)
                continue
            if stamp_ns(msg) != message.log_time:
                self.problem(f"{where}: timestamp {stamp_ns(msg)} ns != log time")
            if role == "gt":
                self.check_pose(where, msg)
                continue
            name, width, height = cameras[role]
            if role in sets[message.log_time]:
                self.problem(f"{where}: a second image of camera {role} at this time")
            sets[message.log_time].add(role)
            if msg.encoding != "mono8":
                self.problem(f"{where}: encoding {msg.encoding!r}, expected 'mono8'")
            if msg.frame_id != name:
                self.problem(f"{where}: frame_id {msg.frame_id!r}, expected {name!r}")
            if (msg.width, msg.height) != (width, height):
                self.problem(f"{where}: {msg.width}x{msg.height}, rig.toml says {width}x{height}")
            if msg.step < msg.width or len(msg.data) != msg.step * msg.height:
                self.problem(
                    f"{where}: {len(msg.data)} bytes with step {msg.step}, height {msg.height}"
                )
        all_cameras = set(range(len(cameras)))
        for t, seen in sorted(sets.items()):
            if seen != all_cameras:
                missing = [cameras[i][0] for i in sorted(all_cameras - seen)]
                self.problem(f"frame set at {t} ns lacks camera(s) {', '.join(missing)}")
        self.frame_sets = len(sets)
        return counts

    def check_imu(self, where, log_time, msg):
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        if stamp != log_time:
            self.problem(f"{where}: header.stamp {stamp} ns != log time")
        if msg.header.frame_id != "imu":
            self.problem(f"{where}: frame_id {msg.header.frame_id!r}, expected 'imu'")
        if msg.orientation_covariance[0] != -1.0:
            self.problem(f"{where}: orientation_covariance[0] is not -1 (no orientation)")
        w, a = msg.angular_velocity, msg.linear_acceleration
        values = [w.x, w.y, w.z, a.x, a.y, a.z]
        if not all(math.isfinite(v) for v in values):
            self.problem(f"{where}: non-finite values {values}")
        if self.imu_printed < self.print_imu:
            self.imu_printed += 1
            print("imu", log_time, " ".join(repr(v) for v in values))

    def check_pose(self, where, msg):
        if msg.frame_id != "world":
            self.problem(f"{where}: frame_id {msg.frame_id!r}, expected 'world'")
        q = msg.pose.orientation
        p = msg.pose.position
        values = [p.x, p.y, p.z, q.x, q.y, q.z, q.w]
        norm = math.sqrt(q.x**2 + q.y**2 + q.z**2 + q.w**2)
        if not all(math.isfinite(v) for v in values) or abs(norm - 1.0) > 1e-3:
            self.problem(f"{where}: not a rigid motion ({values})")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", help="the .mcap file")
    parser.add_argument("--quiet", action="store_true", help="print only problems")
    parser.add_argument("--print-imu", type=int, default=0, metavar="N",
                        help="print the first N IMU samples")
    args = parser.parse_args()

    checker = Checker(args.bag, args.print_imu)
    try:
        result = checker.check()
    except Exception as e:  # noqa: BLE001 - any reader failure means an unreadable bag
        print(f"{args.bag}: cannot read: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    if result is not None and not args.quiet:
        counts, attachments = result
        print(f"{args.bag}:")
        for topic in sorted(counts):
            print(f"  {topic}: {counts[topic]} messages")
        print(f"  frame sets: {getattr(checker, 'frame_sets', 0)}")
        print(f"  attachments: {', '.join(attachments) if attachments else '(none)'}")
    for p in checker.problems[:MAX_PROBLEMS_SHOWN]:
        print(f"{args.bag}: {p}", file=sys.stderr)
    if len(checker.problems) > MAX_PROBLEMS_SHOWN:
        print(f"{args.bag}: ... {len(checker.problems) - MAX_PROBLEMS_SHOWN} more problems",
              file=sys.stderr)
    if checker.problems:
        print(f"{len(checker.problems)} problem(s)")
        return 1
    if not args.quiet:
        print("OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
