"""Rotations as the bus carries them: unit quaternions ``[w, x, y, z]``, ``world_from_body``.

World frame x forward, y left, z up; a positive pitch (about +y) lowers the nose.
"""

from __future__ import annotations

import math
from typing import Iterable, Tuple


def roll_pitch_yaw_rad(world_from_body: Iterable[float]) -> Tuple[float, float, float]:
    """Z-Y-X Euler angles (roll about x, pitch about y, yaw about z), rad: a view for plots and
    prints, singular at ±90° pitch."""
    w, x, y, z = (float(v) for v in world_from_body)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    pitch = math.asin(s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def pitch_rad(world_from_body: Iterable[float]) -> float:
    """The pitch angle (about +y), rad."""
    return roll_pitch_yaw_rad(world_from_body)[1]
