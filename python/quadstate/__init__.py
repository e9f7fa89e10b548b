"""quadstate from Python: the bus's samples (``quadstate.messages``, generated from the Rust
types by ``quadstate schema --python``) and a small API over iceoryx2's own binding
(``quadstate.bus``).

>>> from quadstate import Bus, Namespace                      # doctest: +SKIP
>>> with Bus(Namespace("default")) as bus:                    # doctest: +SKIP
...     est = bus.subscribe("estimate").latest()
"""

from . import messages
from .bus import (
    Bus,
    BusError,
    InvalidNamespace,
    Namespace,
    Publisher,
    PublisherTaken,
    Subscriber,
    add_namespace_args,
    monotonic_ns,
    namespace_of,
)
from .geometry import pitch_rad, roll_pitch_yaw_rad

__all__ = [
    "messages",
    "Bus",
    "BusError",
    "InvalidNamespace",
    "Namespace",
    "Publisher",
    "PublisherTaken",
    "Subscriber",
    "monotonic_ns",
    "add_namespace_args",
    "namespace_of",
    "pitch_rad",
    "roll_pitch_yaw_rad",
]
