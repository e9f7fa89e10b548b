#!/usr/bin/env python3
"""A motion-capture source written in Python: publishes body poses on `mocap`, in place of
quadstate's own receiver, for a lab whose camera system has its own SDK.

Run the set with `mocap.source = "external"` (it then starts no receiver), then this:

    quadstate up --config config/sim-external-mocap.toml &
    python python/examples/mocap_source.py --namespace sim

Here the "camera" is the simulated robot's truth (`sim/truth`) with noise and latency added;
a lab replaces `Camera.poll` with its own system's read. What it publishes is checked by the
estimator like any motion-capture sample (stamps, sequence, finite values, the innovation
gate, agreement with the IMU before a take-over): `--nan-every N` sends a broken frame every
N frames to show it refused and counted (health/estimator, reason non_finite).
"""

from __future__ import annotations

import argparse
import collections
import math
import random
import sys
import time
from typing import Deque, List, Optional, Tuple

from quadstate import Bus, PublisherTaken, add_namespace_args, monotonic_ns, namespace_of
from quadstate.messages import MocapFlags, MocapSample, SimTruth

Quat = Tuple[float, float, float, float]


def quat_mul(a: Quat, b: Quat) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def exp_half(v: List[float]) -> Quat:
    """The unit quaternion of the rotation vector v (rad)."""
    angle = math.sqrt(sum(c * c for c in v))
    if angle < 1e-12:
        return (1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2])
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), s * v[0], s * v[1], s * v[2])


class Camera:
    """Frames at `rate_hz` from the simulator's truth, with white noise on position (m) and
    attitude (rad, body frame) and a delivery latency (s)."""

    def __init__(self, bus: Bus, rate_hz: float, noise_m: float, noise_rad: float, latency_s: float, seed: int):
        self.truth = bus.subscribe("sim/truth", SimTruth)
        self.period_ns = int(1e9 / rate_hz)
        self.noise_m = noise_m
        self.noise_rad = noise_rad
        self.latency_ns = int(latency_s * 1e9)
        self.rng = random.Random(seed)
        self.next_frame_ns: Optional[int] = None
        self.frame = 0
        self.in_flight: Deque[Tuple[int, MocapSample]] = collections.deque()

    def poll(self) -> Optional[MocapSample]:
        """The next frame whose latency has passed (None: none due yet)."""
        while True:
            t = self.truth.receive()
            if t is None:
                break
            self._capture(t)
        if self.in_flight and self.in_flight[0][0] <= monotonic_ns():
            return self.in_flight.popleft()[1]
        return None

    def _capture(self, t: SimTruth) -> None:
        stamp = t.header.stamp_ns
        if self.next_frame_ns is None:
            self.next_frame_ns = stamp
        if stamp < self.next_frame_ns:
            return
        # After a stall, frames the camera would have taken meanwhile are lost, not sent in
        # a burst.
        self.next_frame_ns += self.period_ns
        if self.next_frame_ns <= stamp:
            self.next_frame_ns = stamp + self.period_ns
        self.frame += 1
        g = self.rng.gauss
        m = MocapSample()
        m.header.stamp_ns = stamp
        m.frame = self.frame
        for i in range(3):
            m.pos_world_m[i] = t.pos_world_m[i] + g(0.0, self.noise_m)
        dq = exp_half([g(0.0, self.noise_rad) for _ in range(3)])
        w, x, y, z = t.world_from_body
        q = quat_mul((w, x, y, z), dq)
        n = math.sqrt(sum(c * c for c in q))
        for i in range(4):
            m.world_from_body[i] = q[i] / n
        m.fit_rms_m = abs(g(0.0, self.noise_m))
        m.markers_used = 4
        m.flags = MocapFlags.FULL_POSE
        # The pose's covariance as this source states it (attitude rad², then position m²).
        for i in range(3):
            m.pose_covariance[i][i] = self.noise_rad**2
            m.pose_covariance[3 + i][3 + i] = self.noise_m**2
        self.in_flight.append((stamp + self.latency_ns, m))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_namespace_args(ap)
    ap.add_argument("--rate-hz", type=float, default=120.0)
    ap.add_argument("--noise-m", type=float, default=0.0005)
    ap.add_argument("--noise-rad", type=float, default=0.002)
    ap.add_argument("--latency-ms", type=float, default=8.0)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--seconds", type=float, default=None, help="stop after this long")
    ap.add_argument("--nan-every", type=int, default=0, help="every N-th frame broken (NaN), 0: never")
    args = ap.parse_args()

    bus = Bus(namespace_of(args), node_name="quadstate-py-mocap")
    try:
        pub = bus.publisher("mocap", MocapSample)
    except PublisherTaken as e:
        print(f"mocap_source: {e}", file=sys.stderr)
        return 3
    camera = Camera(bus, args.rate_hz, args.noise_m, args.noise_rad, args.latency_ms / 1000, args.seed)
    start = time.monotonic()
    sent = broken = 0
    while args.seconds is None or time.monotonic() - start < args.seconds:
        m = camera.poll()
        if m is None:
            time.sleep(0.0005)
            continue
        if args.nan_every and m.frame % args.nan_every == 0:
            m.pos_world_m[2] = float("nan")
            broken += 1
        pub.publish(m)
        sent += 1
    print(f"mocap_source: published {sent} frames ({broken} broken on purpose)", flush=True)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        sys.exit(0)
