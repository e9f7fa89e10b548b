"""Reads a `quadstate record` MCAP file with the independent readers a ROS 2 user has
(`mcap` and `mcap-ros2-support`), decoding every message by the definitions in the file,
and prints what it found as JSON.

Usage: read_recording.py FILE.mcap [--stream]

--stream reads linearly, record by record, and stops at the first damaged record (a file
whose recorder was killed has no summary); without it the file must be complete.
"""

import json
import sys
from typing import Any, Dict

from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory


def main() -> int:
    path = sys.argv[1]
    stream = "--stream" in sys.argv[2:]
    counts: Dict[str, int] = {}
    schemas: Dict[str, str] = {}
    first: Dict[str, Any] = {}
    last_log_time: Dict[str, int] = {}
    damage = None
    decoders = DecoderFactory()
    metadata: Dict[str, Dict[str, str]] = {}
    estimate_flags_valid = 0
    view_compared = 0
    view_mismatches = 0
    fresh_estimates = 0
    with open(path, "rb") as f:
        if stream:
            from mcap.exceptions import EndOfFile, InvalidMagic, RecordLengthLimitExceeded
            from mcap.records import Channel, Message, Metadata, Schema

            channels: Dict[int, Channel] = {}
            by_id: Dict[int, Schema] = {}
            try:
                for record in StreamReader(f, skip_magic=False).records:
                    if isinstance(record, Schema):
                        by_id[record.id] = record
                    elif isinstance(record, Channel):
                        channels[record.id] = record
                    elif isinstance(record, Metadata):
                        metadata[record.name] = dict(record.metadata)
                    elif isinstance(record, Message):
                        ch = channels[record.channel_id]
                        sc = by_id[ch.schema_id]
                        decode = decoders.decoder_for(ch.message_encoding, sc)
                        assert decode is not None, sc.name
                        msg = decode(record.data)
                        counts[ch.topic] = counts.get(ch.topic, 0) + 1
                        schemas[ch.topic] = sc.name
                        last_log_time[ch.topic] = record.log_time
                        if ch.topic not in first:
                            first[ch.topic] = describe(msg)
            except (EndOfFile, RecordLengthLimitExceeded, InvalidMagic) as e:
                # The end of a killed recorder's file: a record cut short. Anything else (a
                # message that does not decode) is an error, raised.
                damage = f"{type(e).__name__}: {e}"
        else:
            reader = make_reader(f, decoder_factories=[decoders])
            # Each standard view against its full sample, matched by topic and sequence: the
            # views' fields (ROS quaternion order, frames) checked by an independent decoder.
            full: Dict[Any, Any] = {}
            for schema, channel, message, msg in reader.iter_decoded_messages():
                key = (channel.topic, message.sequence)
                if channel.topic in ("/imu", "/mocap", "/estimate"):
                    full[key] = msg
                elif channel.topic in VIEW_OF:
                    src = full.get((VIEW_OF[channel.topic], message.sequence))
                    if src is not None:
                        view_compared += 1
                        view_mismatches += 0 if view_matches(channel.topic, msg, src) else 1
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                schemas[channel.topic] = schema.name if schema else ""
                last_log_time[channel.topic] = message.log_time
                if channel.topic not in first:
                    first[channel.topic] = describe(msg)
                if channel.topic == "/estimate":
                    estimate_flags_valid += msg.flags & 1
                    # Re-publications during an IMU silence (IMU_STALE) are not cycles.
                    fresh_estimates += 0 if msg.flags & 2 else 1
            for m in reader.iter_metadata():
                metadata[m.name] = dict(m.metadata)
    metadata.get("quadstate", {}).pop("config", None)
    print(
        json.dumps(
            {
                "counts": counts,
                "schemas": schemas,
                "first": first,
                "last_log_time": last_log_time,
                "metadata": metadata,
                "damage": damage,
                "valid_estimates": estimate_flags_valid,
                "fresh_estimates": fresh_estimates,
                "view_compared": view_compared,
                "view_mismatches": view_mismatches,
            },
            default=str,
        )
    )
    return 0


VIEW_OF = {"/ros/imu": "/imu", "/ros/mocap": "/mocap", "/ros/odometry": "/estimate"}


def view_matches(topic: str, view: Any, src: Any) -> bool:
    """Whether a standard view carries its full sample's values where ROS puts them."""
    stamp = view.header.stamp.sec * 1_000_000_000 + view.header.stamp.nanosec
    if stamp != src.header.stamp_ns:
        return False
    if topic == "/ros/imu":
        a, g = view.linear_acceleration, view.angular_velocity
        return [g.x, g.y, g.z] == list(src.gyro_radps) and [a.x, a.y, a.z] == list(
            src.accel_mps2
        ) and view.orientation_covariance[0] == -1.0
    pose = view.pose.pose
    q = pose.orientation
    wxyz = list(src.world_from_body)
    p = pose.position
    return [q.w, q.x, q.y, q.z] == wxyz and [p.x, p.y, p.z] == list(src.pos_world_m)


def describe(msg: Any) -> Any:
    """A decoded message's fields, a level deep, for the test to read."""
    out: Dict[str, Any] = {}
    for name in getattr(msg, "__slots__", []):
        v = getattr(msg, name)
        if hasattr(v, "__slots__"):
            out[name] = {n: getattr(v, n) for n in v.__slots__}
        else:
            out[name] = v
    return out


if __name__ == "__main__":
    sys.exit(main())
