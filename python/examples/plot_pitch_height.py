#!/usr/bin/env python3
"""A live plot of the estimate's pitch and CoM height against the simulated robot's truth.

    quadstate up &
    python python/examples/plot_pitch_height.py --namespace sim            # a live window
    python python/examples/plot_pitch_height.py --seconds 10 --save p.png  # headless: a PNG

Estimates and truth are paired by their time of validity (`header.stamp_ns`: the estimate's
is its IMU sample's, whose stamp has the IMU's own jitter), the truth interpolated at the
estimate's stamp. The errors' RMS over the run is printed when it ends.
"""

from __future__ import annotations

import argparse
import bisect
import collections
import math
import sys
import time
from typing import Any, Deque, List, Optional, Tuple

# stamp (s), estimated pitch, true pitch (rad), estimated height, true height (m)
Row = Tuple[float, float, float, float, float]

from quadstate import Bus, add_namespace_args, namespace_of, pitch_rad
from quadstate.messages import SimTruth, StateEstimate


class Pairs:
    """Estimate/truth pairs, the last `window_s` of them: the truth (1 kHz) interpolated
    linearly at each estimate's stamp."""

    def __init__(self, bus: Bus, window_s: float):
        self.est = bus.subscribe("estimate", StateEstimate)
        self.truth = bus.subscribe("sim/truth", SimTruth)
        self.truth_stamps: List[int] = []
        self.truth_values: List[Tuple[float, float]] = []
        self.pending: Deque[Tuple[int, float, float]] = collections.deque()
        self.rows: Deque[Row] = collections.deque()
        self.window_s = window_s
        self.matched = 0
        self.sq_pitch = 0.0
        self.sq_height = 0.0

    def truth_at(self, stamp: int) -> Optional[Tuple[float, float]]:
        i = bisect.bisect_left(self.truth_stamps, stamp)
        if i == 0 or i == len(self.truth_stamps):
            return None
        t0, t1 = self.truth_stamps[i - 1], self.truth_stamps[i]
        (p0, z0), (p1, z1) = self.truth_values[i - 1], self.truth_values[i]
        a = (stamp - t0) / (t1 - t0)
        return p0 + a * (p1 - p0), z0 + a * (z1 - z0)

    def pump(self) -> None:
        while (t := self.truth.receive()) is not None:
            if not self.truth_stamps or t.header.stamp_ns > self.truth_stamps[-1]:
                self.truth_stamps.append(t.header.stamp_ns)
                self.truth_values.append((t.pitch_rad, t.pos_world_m[2]))
        while (e := self.est.receive()) is not None:
            if e.is_valid():
                self.pending.append((e.header.stamp_ns, pitch_rad(e.world_from_body), e.pos_world_m[2]))
        while self.pending and self.truth_stamps and self.pending[0][0] < self.truth_stamps[-1]:
            stamp, ep, ez = self.pending.popleft()
            truth = self.truth_at(stamp)
            if truth is None:
                continue
            tp, tz = truth
            self.rows.append((stamp * 1e-9, ep, tp, ez, tz))
            self.matched += 1
            self.sq_pitch += (ep - tp) ** 2
            self.sq_height += (ez - tz) ** 2
        # Keep two seconds of truth behind the newest estimate, and the plot's window.
        if self.rows:
            newest = self.rows[-1][0]
            keep_from = bisect.bisect_left(self.truth_stamps, int((newest - 2.0) * 1e9))
            del self.truth_stamps[:keep_from]
            del self.truth_values[:keep_from]
            while newest - self.rows[0][0] > self.window_s:
                self.rows.popleft()

    def summary(self) -> str:
        if self.matched == 0:
            return "plot_pitch_height: no estimate paired with the truth"
        return (
            f"plot_pitch_height: {self.matched} pairs, pitch error RMS "
            f"{math.degrees(math.sqrt(self.sq_pitch / self.matched)):.4f} deg, CoM height error "
            f"RMS {1000 * math.sqrt(self.sq_height / self.matched):.3f} mm"
        )


def draw(axes: Any, lines: Any, rows: List[Row]) -> None:
    if not rows:
        return
    t0 = rows[0][0]
    t = [r[0] - t0 for r in rows]
    deg, mm = 180 / math.pi, 1000.0
    series = (
        [r[1] * deg for r in rows],
        [r[2] * deg for r in rows],
        [r[3] * mm for r in rows],
        [r[4] * mm for r in rows],
        [(r[1] - r[2]) * deg for r in rows],
        [(r[3] - r[4]) * mm for r in rows],
    )
    for line, ys in zip(lines, series):
        line.set_data(t, ys)
    for ax in axes:
        ax.relim()
        ax.autoscale_view()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_namespace_args(ap)
    ap.add_argument("--window-s", type=float, default=10.0, help="seconds shown")
    ap.add_argument("--seconds", type=float, default=None, help="stop after this long")
    ap.add_argument("--save", default=None, help="headless: collect, then write this PNG")
    args = ap.parse_args()

    import matplotlib

    if args.save:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = namespace_of(args)
    bus = Bus(ns, node_name="quadstate-py-plot")
    pairs = Pairs(bus, args.window_s)
    fig, (ax_p, ax_z, ax_e) = plt.subplots(3, 1, sharex=True, figsize=(9, 8))
    (le_p,) = ax_p.plot([], [], label="estimate", lw=1.5)
    (lt_p,) = ax_p.plot([], [], label="truth", lw=1.0, ls="--", color="black")
    (le_z,) = ax_z.plot([], [], label="estimate", lw=1.5)
    (lt_z,) = ax_z.plot([], [], label="truth", lw=1.0, ls="--", color="black")
    (lerr_p,) = ax_e.plot([], [], label="pitch error (deg, left)", lw=1.0, color="tab:blue")
    ax_h = ax_e.twinx()
    (lerr_z,) = ax_h.plot([], [], label="height error (mm, right)", lw=1.0, color="tab:red")
    ax_p.set_ylabel("pitch (deg)")
    ax_z.set_ylabel("CoM height (mm)")
    ax_e.set_ylabel("pitch error (deg)")
    ax_h.set_ylabel("height error (mm)")
    ax_e.set_xlabel("time in window (s)")
    for ax in (ax_p, ax_z, ax_e):
        ax.grid(True, alpha=0.3)
    ax_p.legend(loc="upper right")
    ax_z.legend(loc="upper right")
    ax_e.legend(handles=[lerr_p, lerr_z], loc="upper right")
    fig.suptitle(f"quadstate estimate against the simulator's truth (namespace {ns.name})")
    fig.tight_layout()
    axes = (ax_p, ax_z, ax_e, ax_h)
    lines = (le_p, lt_p, le_z, lt_z, lerr_p, lerr_z)

    start = time.monotonic()

    def running() -> bool:
        return args.seconds is None or time.monotonic() - start < args.seconds

    if args.save:
        # Collect until --seconds (or Ctrl-C), then draw once and write the file.
        try:
            while running():
                pairs.pump()
                time.sleep(0.002)
        except KeyboardInterrupt:
            pass
        draw(axes, lines, list(pairs.rows))
        fig.savefig(args.save, dpi=100)
    else:
        # Pump every 2 ms (both streams are 1 kHz into 64-sample buffers) and redraw at
        # 10 Hz, so no sample is overwritten while the window is drawn.
        plt.ion()
        plt.show(block=False)
        drawn = 0.0
        while plt.fignum_exists(fig.number) and running():
            pairs.pump()
            if time.monotonic() - drawn > 0.1:
                draw(axes, lines, list(pairs.rows))
                fig.canvas.draw_idle()
                drawn = time.monotonic()
            fig.canvas.flush_events()
            time.sleep(0.002)
    print(pairs.summary(), flush=True)
    return 0 if pairs.matched else 1


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        sys.exit(0)
