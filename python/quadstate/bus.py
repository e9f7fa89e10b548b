"""The quadstate bus from Python, through iceoryx2's own binding.

Contract:

- A :class:`Namespace` is the same namespace the Rust processes use: the same name rules, the
  same iceoryx2 file prefix and root path, so a Python program sees exactly one process set.
- Every service is opened with the topic's QoS exactly as the Rust processes request it
  (``messages.TOPICS``), so whichever side makes a service first, the other opens it.
- A :class:`Subscriber` copies each sample out of shared memory and releases it at once: what it
  returns stays valid, and it never holds the publisher's memory.
- A :class:`Publisher` writes the header as the Rust bus does: ``seq`` +1 per sample from 1,
  ``sent_ns`` on CLOCK_MONOTONIC after the loan, ``stamp_ns`` as given. A topic has one
  publisher: a second (Python or Rust) is refused with :class:`PublisherTaken`. What a Python
  program publishes goes through the same checks in its consumers as any Rust publisher's.
- Errors are :class:`BusError` subclasses naming the topic and the cause.
"""

from __future__ import annotations

import argparse
import ctypes
import time
from typing import Dict, Iterator, Optional, TypeVar, Union

import iceoryx2 as iox2

from . import messages
from .messages import Health, Role, Topic

T = TypeVar("T", bound=ctypes.Structure)

__all__ = [
    "BusError",
    "InvalidNamespace",
    "PublisherTaken",
    "Namespace",
    "Bus",
    "Subscriber",
    "Publisher",
    "monotonic_ns",
    "add_namespace_args",
    "namespace_of",
]


def monotonic_ns() -> int:
    """CLOCK_MONOTONIC in nanoseconds: the clock of every stamp on the bus."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


class BusError(Exception):
    """A bus operation failed."""


class InvalidNamespace(BusError, ValueError):
    """A namespace name the Rust processes would refuse."""


class PublisherTaken(BusError):
    """The topic already has its one publisher, alive."""


class Namespace:
    """A deployment namespace: its iceoryx2 files start with ``iox2_qs_<name>_`` and its root is
    ``<root_dir>/<name>/``.

    ``root_dir`` is the set's ``bus.root_dir`` (the robot's is ``/run/quadstate``; the default
    is :data:`messages.DEFAULT_ROOT_DIR`).
    """

    def __init__(self, name: str, root_dir: str = messages.DEFAULT_ROOT_DIR) -> None:
        if not (
            1 <= len(name) <= messages.NAMESPACE_MAX_LEN
            and all(c in messages.NAMESPACE_ALPHABET for c in name)
        ):
            raise InvalidNamespace(
                f"namespace {name!r} is invalid: use 1 to {messages.NAMESPACE_MAX_LEN} of "
                "a-z, 0-9, '-', '_'"
            )
        self.name = name
        self.root_dir = root_dir.rstrip("/") or "/"

    @classmethod
    def from_config(cls, path: str) -> "Namespace":
        """The namespace of a set's configuration file (``[bus] namespace`` and ``root_dir``),
        e.g. ``config/sim.toml`` or ``/etc/quadstate/robot.toml``. Needs Python 3.11+
        (``tomllib``) or the ``tomli`` package."""
        try:
            import tomllib as toml  # type: ignore[import-not-found]
        except ModuleNotFoundError:  # Python < 3.11
            import tomli as toml  # type: ignore[import-not-found, no-redef]
        with open(path, "rb") as f:
            try:
                config = toml.load(f)
            except toml.TOMLDecodeError as e:
                raise BusError(f"{path}: not TOML: {e}") from e
        bus = config.get("bus")
        if not isinstance(bus, dict) or not isinstance(bus.get("namespace"), str):
            raise BusError(f"{path}: no [bus] namespace")
        root_dir = bus.get("root_dir", messages.DEFAULT_ROOT_DIR)
        if not isinstance(root_dir, str):
            raise BusError(f"{path}: bus.root_dir is not a string")
        return cls(bus["namespace"], root_dir)

    @property
    def file_prefix(self) -> str:
        """The iceoryx2 file prefix (files in /dev/shm start with it)."""
        return f"{messages.FILE_PREFIX_START}{self.name}{messages.FILE_PREFIX_END}"

    @property
    def root_path(self) -> str:
        """The iceoryx2 root path, ``<root_dir>/<name>/``."""
        return f"{self.root_dir}/{self.name}/"

    def iceoryx2_config(self) -> iox2.config.Config:
        """The iceoryx2 configuration of this namespace, built in code (no config file)."""
        config = iox2.config.default()
        config.global_cfg.prefix = iox2.FileName.new(self.file_prefix)
        config.global_cfg.root_path = iox2.Path.new(self.root_path)
        return config

    def __repr__(self) -> str:
        return f"Namespace({self.name!r}, root_dir={self.root_dir!r})"


def add_namespace_args(parser: argparse.ArgumentParser, default: str = "sim") -> None:
    """Adds ``--namespace``, ``--root-dir`` and ``--config`` (the set's config file, which
    gives both) to a command line; :func:`namespace_of` reads them back."""
    parser.add_argument("--namespace", default=default, help="the set's bus.namespace")
    parser.add_argument(
        "--root-dir", default=messages.DEFAULT_ROOT_DIR, help="the set's bus.root_dir"
    )
    parser.add_argument(
        "--config", default=None, help="the set's config file: its namespace and root dir"
    )


def namespace_of(args: argparse.Namespace) -> Namespace:
    """The namespace the arguments of :func:`add_namespace_args` name."""
    if args.config is not None:
        return Namespace.from_config(args.config)
    return Namespace(args.namespace, args.root_dir)


def _topic(topic: Union[str, Topic]) -> Topic:
    if isinstance(topic, Topic):
        return topic
    try:
        return messages.TOPICS[topic]
    except KeyError:
        raise BusError(
            f"no topic {topic!r}; the topics are {', '.join(messages.TOPICS)}"
        ) from None


class Subscriber:
    """A subscriber of one topic. Samples come oldest first; a full buffer (the topic's
    ``subscriber_buffer``) overwrites its oldest sample, which shows as a gap in ``header.seq``.
    """

    def __init__(self, topic: Topic, service: object, port: iox2.Subscriber) -> None:
        self.topic = topic
        self._service = service
        self._port = port

    def receive(self) -> Optional[ctypes.Structure]:
        """The oldest sample not yet received, copied out of shared memory (None: none)."""
        try:
            sample = self._port.receive()
        except Exception as e:  # the binding raises its own ReceiveError classes
            raise BusError(f"could not receive on {self.topic.name!r}: {e}") from e
        if sample is None:
            return None
        try:
            return self.topic.payload.from_buffer_copy(
                ctypes.string_at(sample.payload_ptr, ctypes.sizeof(self.topic.payload))
            )
        finally:
            sample.delete()

    def latest(self) -> Optional[ctypes.Structure]:
        """Drains the buffer; the newest sample (None: none arrived since the last call)."""
        newest = None
        while True:
            s = self.receive()
            if s is None:
                return newest
            newest = s

    def samples(
        self, timeout_s: Optional[float] = None, poll_s: float = 0.0005
    ) -> Iterator[ctypes.Structure]:
        """Every sample as it arrives, polling every ``poll_s`` while none is waiting; ends
        after ``timeout_s`` (None: never)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while deadline is None or time.monotonic() < deadline:
            s = self.receive()
            if s is None:
                time.sleep(poll_s)
                continue
            yield s

    def __iter__(self) -> Iterator[ctypes.Structure]:
        return self.samples()

    def close(self) -> None:
        """Releases the port (also done when the object is collected)."""
        self._port.delete()


class Publisher:
    """The one publisher of a topic; stamps ``header.seq`` and ``header.sent_ns``."""

    def __init__(self, topic: Topic, service: object, port: iox2.Publisher) -> None:
        self.topic = topic
        self._service = service
        self._port = port
        self.seq = 0

    def publish(self, value: ctypes.Structure, stamp_ns: Optional[int] = None) -> int:
        """Sends ``value`` with the next sequence number; ``stamp_ns`` (the time of validity,
        CLOCK_MONOTONIC ns) overrides ``value.header.stamp_ns`` when given. Returns the
        sequence number used. Never blocks: a full subscriber loses its oldest sample."""
        if not isinstance(value, self.topic.payload):
            raise BusError(
                f"{self.topic.name!r} carries {self.topic.payload.__name__}, "
                f"not {type(value).__name__}"
            )
        self.seq += 1
        value.header.seq = self.seq
        if stamp_ns is not None:
            value.header.stamp_ns = stamp_ns
        try:
            sample = self._port.loan_uninit()
            value.header.sent_ns = monotonic_ns()
            ctypes.memmove(sample.payload_ptr, ctypes.byref(value), ctypes.sizeof(value))
            sample.assume_init().send()
        except Exception as e:
            raise BusError(f"could not send on {self.topic.name!r}: {e}") from e
        return self.seq

    def close(self) -> None:
        """Releases the publisher slot (also done when the object is collected)."""
        self._port.delete()


class Bus:
    """One iceoryx2 node in a namespace: the Python program's connection to a process set.

    >>> bus = Bus(Namespace("default"))                       # doctest: +SKIP
    >>> est = bus.subscribe("estimate").latest()              # doctest: +SKIP
    >>> bus.health(Role.ESTIMATOR).counters()["resets"]        # doctest: +SKIP
    """

    def __init__(self, namespace: Namespace, node_name: str = "quadstate-python") -> None:
        self.namespace = namespace
        try:
            self._node = (
                iox2.NodeBuilder.new()
                .name(iox2.NodeName.new(node_name))
                .config(namespace.iceoryx2_config())
                # Python's own SIGINT handling (KeyboardInterrupt) stays in charge.
                .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
                .create(iox2.ServiceType.Ipc)
            )
        except Exception as e:
            raise BusError(
                f"could not create the iceoryx2 node {node_name!r} in {namespace!r}: {e}"
            ) from e
        self._health_subs: Dict[Role, Subscriber] = {}
        self._health_last: Dict[Role, Health] = {}

    def _service(self, topic: Topic) -> object:
        q = topic.qos
        try:
            return (
                self._node.service_builder(iox2.ServiceName.new(topic.name))
                .publish_subscribe(topic.payload)
                .enable_safe_overflow(True)
                .subscriber_max_buffer_size(q.subscriber_buffer)
                .history_size(q.history)
                .max_publishers(q.max_publishers)
                .max_subscribers(q.max_subscribers)
                .max_nodes(q.max_nodes)
                .open_or_create()
            )
        except Exception as e:
            raise BusError(
                f"could not open the service {topic.name!r} ({topic.payload.TYPE_NAME}): {e}"
            ) from e

    def subscribe(self, topic: Union[str, Topic]) -> Subscriber:
        """A subscriber of ``topic`` (a name of ``messages.TOPICS`` or a :class:`Topic`)."""
        t = _topic(topic)
        service = self._service(t)
        try:
            port = service.subscriber_builder().buffer_size(t.qos.subscriber_buffer).create()
        except Exception as e:
            raise BusError(f"could not create a subscriber on {t.name!r}: {e}") from e
        return Subscriber(t, service, port)

    def publisher(self, topic: Union[str, Topic]) -> Publisher:
        """The publisher of ``topic``. A killed predecessor's slot is freed by sweeping dead
        nodes for up to ``messages.PUBLISHER_WAIT_MS``; a slot still held then belongs to a
        live process: :class:`PublisherTaken`."""
        t = _topic(topic)
        service = self._service(t)
        waited_ms = 0
        retry_ms = 20
        while True:
            try:
                port = (
                    service.publisher_builder()
                    .backpressure_strategy(iox2.BackpressureStrategy.DiscardData)
                    .max_loaned_samples(messages.PUBLISHER_MAX_LOANED_SAMPLES)
                    .create()
                )
                return Publisher(t, service, port)
            except Exception as e:
                if "ExceedsMaxSupportedPublishers" not in repr(e) + str(e):
                    raise BusError(f"could not create a publisher on {t.name!r}: {e}") from e
                if waited_ms >= messages.PUBLISHER_WAIT_MS:
                    raise PublisherTaken(
                        f"{t.name!r} already has its one publisher, alive (after {waited_ms} ms "
                        "of sweeping dead nodes): is another source of it running?"
                    ) from e
                self._node.try_cleanup_dead_nodes()
                time.sleep(retry_ms / 1000)
                waited_ms += retry_ms

    def health(self, role: Union[Role, str], wait_s: float = 0.5) -> Optional[Health]:
        """The latest health record of ``role`` (a :class:`Role` or its name). Health comes at
        10 Hz: between records the last one is kept; before the first, this waits up to
        ``wait_s`` for it (None: none came)."""
        r = Role[role.upper()] if isinstance(role, str) else Role(role)
        if r not in self._health_subs:
            self._health_subs[r] = self.subscribe(f"health/{r.wire_name}")
        deadline = time.monotonic() + wait_s
        while True:
            newest = self._health_subs[r].latest()
            if newest is not None:
                self._health_last[r] = newest
            if r in self._health_last or time.monotonic() >= deadline:
                return self._health_last.get(r)
            time.sleep(0.005)

    def close(self) -> None:
        """Releases the health subscribers; the node goes when the object is collected."""
        for sub in self._health_subs.values():
            sub.close()
        self._health_subs.clear()

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
