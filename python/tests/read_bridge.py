"""A Python Zenoh subscriber on the bridge, as a user on another computer would run one:
connects to the bridge's endpoint (peer mode, no scouting), takes COUNT samples of KEY,
decodes each by the ROS 2 message definition in DEFINITION (the recorder's, the text an
MCAP file carries) with `mcap-ros2-support`, and prints what it found as JSON.

Usage: read_bridge.py ENDPOINT KEY TYPE DEFINITION COUNT [TIMEOUT_S]
"""

import json
import struct
import sys
import time
from typing import Any, Dict, List

import zenoh
from mcap_ros2._dynamic import generate_dynamic


def bits(x: float) -> int:
    """The IEEE 754 bits of a double."""
    value: int = struct.unpack("<Q", struct.pack("<d", float(x)))[0]
    return value


def main() -> int:
    endpoint, key, type_name, definition_path, count = sys.argv[1:6]
    timeout_s = float(sys.argv[6]) if len(sys.argv) > 6 else 20.0
    with open(definition_path, encoding="utf-8") as f:
        decode = generate_dynamic(type_name, f.read())[type_name]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    sub = session.declare_subscriber(key)
    seqs: List[int] = []
    encodings: Dict[str, int] = {}
    undecoded = 0
    valid = 0
    first: Dict[str, Any] = {}
    deadline = time.monotonic() + timeout_s
    while len(seqs) + undecoded < int(count) and time.monotonic() < deadline:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.002)
            continue
        enc = str(sample.encoding)
        encodings[enc] = encodings.get(enc, 0) + 1
        try:
            msg = decode(sample.payload.to_bytes())
        except Exception:  # a payload the definition does not read is counted, not fatal
            undecoded += 1
            continue
        seqs.append(int(msg.header.seq))
        if int(msg.flags) & 1:
            valid += 1
        if not first:
            # The values' bits, so that the comparison is exact (no decimal round trip).
            first = {
                "seq": int(msg.header.seq),
                "stamp_ns": int(msg.header.stamp_ns),
                "pos_world_m_bits": [bits(x) for x in msg.pos_world_m],
                "world_from_body_bits": [bits(x) for x in msg.world_from_body],
            }
    session.close()
    print(
        json.dumps(
            {
                "received": len(seqs),
                "undecoded": undecoded,
                "encodings": encodings,
                "in_order": all(b > a for a, b in zip(seqs, seqs[1:])),
                "valid": valid,
                "first_seq": seqs[0] if seqs else None,
                "last_seq": seqs[-1] if seqs else None,
                "first": first,
            }
        )
    )
    return 0 if seqs else 1


if __name__ == "__main__":
    sys.exit(main())
