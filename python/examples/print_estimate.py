#!/usr/bin/env python3
"""Print the estimator's body state at 10 Hz.

    quadstate up &                                  # the set on the simulated robot
    python python/examples/print_estimate.py --namespace sim
"""

from __future__ import annotations

import argparse
import math
import time

from quadstate import Bus, add_namespace_args, namespace_of, messages, roll_pitch_yaw_rad


def flag_names(flags: int) -> str:
    names = [f.name for f in messages.EstimateFlags if f.value & flags and f.name]
    return "|".join(n for n in names if n) or "-"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_namespace_args(ap)
    ap.add_argument("--rate-hz", type=float, default=10.0)
    ap.add_argument("--seconds", type=float, default=None, help="stop after this long")
    args = ap.parse_args()

    bus = Bus(namespace_of(args), node_name="quadstate-print-estimate")
    estimates = bus.subscribe("estimate", messages.StateEstimate)
    period = 1.0 / args.rate_hz
    start = time.monotonic()
    next_at = start
    print("   seq   roll°  pitch°    yaw°     x m     y m     z m   vx m/s  compute µs  flags", flush=True)
    while args.seconds is None or time.monotonic() - start < args.seconds:
        next_at += period
        time.sleep(max(0.0, next_at - time.monotonic()))
        e = estimates.latest()
        if e is None:
            continue
        r, p, y = (math.degrees(a) for a in roll_pitch_yaw_rad(e.world_from_body))
        x, yy, z = e.pos_world_m
        print(
            f"{e.header.seq:6d} {r:7.2f} {p:7.2f} {y:7.2f} {x:7.3f} {yy:7.3f} {z:7.3f} "
            f"{e.vel_world_mps[0]:8.3f} {e.compute_ns / 1000:11.1f}  {flag_names(e.flags)}",
            flush=True,
        )


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt:
        pass
