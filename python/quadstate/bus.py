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
  publisher: a second (Python or Rust) is refused with :class:`PublisherTaken`, and so is a
  topic whose own role has a node in the namespace, alive or dead (a role restarting after a
  crash gets its slot back, never a Python program). What a Python program publishes goes
  through the same checks in its consumers as any Rust publisher's.
- A Python node is a node of the namespace: ``quadstate up`` starts beside it (it only
  refuses a namespace where a node of one of its roles is alive), but the namespace's last
  leftovers in /dev/shm are removed only once every node, Python's too, is gone.
- Errors are :class:`BusError` subclasses naming the topic and the cause.
"""

from __future__ import annotations

import argparse
import ctypes
import fcntl
import os
import time
from typing import Any, Dict, Generic, Iterator, Optional, Type, TypeVar, Union, overload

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
    """The topic already has its writer (the holder of its writer lock), alive."""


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
        if not root_dir.startswith("/"):
            raise InvalidNamespace(f"root dir {root_dir!r} is not an absolute path")
        self.name = name
        self.root_dir = root_dir.rstrip("/") or "/"
        # iceoryx2's paths hold 255 bytes; its own file names go below the root.
        if len(self.root_path.encode()) > 200:
            raise InvalidNamespace(f"root path {self.root_path!r} is too long for iceoryx2")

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


def _check_payload(topic: Topic, payload: Optional[type]) -> None:
    if payload is not None and payload is not topic.payload:
        raise BusError(
            f"{topic.name!r} carries {topic.payload.__name__}, not {payload.__name__}"
        )


def _topic(topic: Union[str, Topic]) -> Topic:
    if isinstance(topic, Topic):
        return topic
    try:
        return messages.TOPICS[topic]
    except KeyError:
        raise BusError(
            f"no topic {topic!r}; the topics are {', '.join(messages.TOPICS)}"
        ) from None


class Subscriber(Generic[T]):
    """A subscriber of one topic, whose samples are of the topic's payload class ``T``. Samples come oldest first; a full buffer (the topic's
    ``subscriber_buffer``) overwrites its oldest sample, which shows as a gap in ``header.seq``.
    """

    def __init__(self, topic: Topic, service: Any, port: Any) -> None:
        self.topic = topic
        self._service = service
        self._port = port

    def receive(self) -> Optional[T]:
        """The oldest sample not yet received, copied out of shared memory (None: none)."""
        try:
            sample = self._port.receive()
        except Exception as e:  # the binding raises its own ReceiveError classes
            raise BusError(f"could not receive on {self.topic.name!r}: {e}") from e
        if sample is None:
            return None
        try:
            copy: T = self.topic.payload.from_buffer_copy(  # type: ignore[assignment]
                ctypes.string_at(sample.payload_ptr, ctypes.sizeof(self.topic.payload))
            )
            return copy
        finally:
            sample.delete()

    def latest(self) -> Optional[T]:
        """Drains the buffer; the newest sample (None: none arrived since the last call)."""
        newest = None
        while True:
            s = self.receive()
            if s is None:
                return newest
            newest = s

    def samples(
        self, timeout_s: Optional[float] = None, poll_s: float = 0.0005
    ) -> Iterator[T]:
        """Every sample as it arrives, polling every ``poll_s`` while none is waiting; ends
        after ``timeout_s`` (None: never)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while deadline is None or time.monotonic() < deadline:
            s = self.receive()
            if s is None:
                time.sleep(poll_s)
                continue
            yield s

    def __iter__(self) -> Iterator[T]:
        return self.samples()

    def close(self) -> None:
        """Releases the port (also done when the object is collected)."""
        self._port.delete()


class Publisher(Generic[T]):
    """The writer of a topic (it holds the topic's writer lock); stamps ``header.seq`` and
    ``header.sent_ns``."""

    def __init__(self, topic: Topic, service: Any, port: Any, writer_lock: int) -> None:
        self.topic = topic
        self._service = service
        self._port = port
        self._writer_lock = writer_lock
        self.seq = 0

    def publish(self, value: T, stamp_ns: Optional[int] = None) -> int:
        """Sends a copy of ``value`` with the next sequence number and ``sent_ns`` (``value``
        itself is left as it is); ``stamp_ns`` (the time of validity, CLOCK_MONOTONIC ns)
        overrides ``value.header.stamp_ns`` when given. Returns the sequence number used.
        Never blocks: a full subscriber loses its oldest sample."""
        if type(value) is not self.topic.payload:
            raise BusError(
                f"{self.topic.name!r} carries {self.topic.payload.__name__}, "
                f"not {type(value).__name__}"
            )
        out: Any = self.topic.payload.from_buffer_copy(value)  # type: ignore[arg-type]
        self.seq += 1
        out.header.seq = self.seq
        if stamp_ns is not None:
            out.header.stamp_ns = stamp_ns
        try:
            sample = self._port.loan_uninit()
            out.header.sent_ns = monotonic_ns()
            ctypes.memmove(sample.payload_ptr, ctypes.byref(out), ctypes.sizeof(out))
            sample.assume_init().send()
        except Exception as e:
            raise BusError(f"could not send on {self.topic.name!r}: {e}") from e
        return self.seq

    def close(self) -> None:
        """Releases the publisher slot and the topic's writer lock (also done when the
        object is collected, or the process ends)."""
        try:
            self._port.delete()
        finally:
            if self._writer_lock >= 0:
                os.close(self._writer_lock)
                self._writer_lock = -1

    def __del__(self) -> None:
        if getattr(self, "_writer_lock", -1) >= 0:
            os.close(self._writer_lock)
            self._writer_lock = -1


class Bus:
    """One iceoryx2 node in a namespace: the Python program's connection to a process set.

    >>> bus = Bus(Namespace("default"))                       # doctest: +SKIP
    >>> est = bus.subscribe("estimate").latest()              # doctest: +SKIP
    >>> bus.health(Role.ESTIMATOR).counters()["resets"]        # doctest: +SKIP
    """

    def __init__(self, namespace: Namespace, node_name: str = "quadstate-python") -> None:
        self.namespace = namespace
        try:
            self._node: Any = (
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
        self._health_subs: Dict[Role, Subscriber[Health]] = {}
        self._health_last: Dict[Role, Health] = {}

    def _service(self, topic: Topic) -> Any:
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

    @overload
    def subscribe(self, topic: Union[str, Topic]) -> Subscriber[Any]: ...

    @overload
    def subscribe(self, topic: Union[str, Topic], payload: Type[T]) -> Subscriber[T]: ...

    def subscribe(
        self, topic: Union[str, Topic], payload: Optional[Type[T]] = None
    ) -> Subscriber[Any]:
        """A subscriber of ``topic`` (a name of ``messages.TOPICS`` or a :class:`Topic`).
        Name the payload class (``bus.subscribe("estimate", StateEstimate)``) for a typed
        subscriber; it must be the topic's."""
        t = _topic(topic)
        _check_payload(t, payload)
        service = self._service(t)
        try:
            port = service.subscriber_builder().buffer_size(t.qos.subscriber_buffer).create()
        except Exception as e:
            raise BusError(f"could not create a subscriber on {t.name!r}: {e}") from e
        return Subscriber(t, service, port)

    def _role_nodes(self, role: Role) -> list:
        """(state, name) of the namespace's nodes of ``role`` (``quadstate-<role>``)."""
        wanted = f"quadstate-{role.wire_name}"
        found = []
        try:
            states = iox2.Node.list(iox2.ServiceType.Ipc, self.namespace.iceoryx2_config())
        except Exception as e:
            raise BusError(f"could not list the nodes of {self.namespace!r}: {e}") from e
        for st in states:
            details = getattr(st._0, "details", None) if hasattr(st, "_0") else None
            if details is not None and details.name.as_str() == wanted:
                found.append((type(st).__name__.lower(), wanted))
        return found

    @overload
    def publisher(self, topic: Union[str, Topic]) -> Publisher[Any]: ...

    @overload
    def publisher(self, topic: Union[str, Topic], payload: Type[T]) -> Publisher[T]: ...

    def publisher(
        self, topic: Union[str, Topic], payload: Optional[Type[T]] = None
    ) -> Publisher[Any]:
        """The publisher of ``topic``: refused (:class:`PublisherTaken`) while a node of the
        role that owns the topic is in the namespace, alive or dead, or while another program
        holds the topic's writer lock (waited for up to ``messages.PUBLISHER_WAIT_MS``). With
        the lock, a killed writer's port leaves the spare slot free; slots all held by dead
        nodes are freed by sweeping them, within the same wait."""
        t = _topic(topic)
        _check_payload(t, payload)
        owners = self._role_nodes(t.owner)
        if owners:
            state, name = owners[0]
            raise PublisherTaken(
                f"{t.name!r} belongs to {name}, which has a node here ({state}): stop that "
                f"role first (for `mocap`, run the set with mocap.source = \"external\")"
            )
        service = self._service(t)
        allowed = service.static_config.max_publishers
        if allowed > t.qos.max_publishers:
            raise BusError(
                f"{t.name!r} was made (by an older build?) for {allowed} publishers, not "
                f"{t.qos.max_publishers}: stop the whole set so it is made again"
            )
        waited_ms = 0
        retry_ms = 20
        # The topic's one writer holds its writer lock (the kernel drops it when the holder
        # dies), as the Rust processes do.
        while True:
            lock = self._try_writer_lock(t)
            if lock >= 0:
                break
            if waited_ms >= messages.PUBLISHER_WAIT_MS:
                raise PublisherTaken(
                    f"{t.name!r} already has its writer, alive (its writer lock held for "
                    f"{waited_ms} ms): is another source of it running?"
                )
            time.sleep(retry_ms / 1000)
            waited_ms += retry_ms
        # However this ends but with the publisher made (an error, KeyboardInterrupt), the
        # lock goes with it.
        handed_over = False
        try:
            while True:
                try:
                    port = (
                        service.publisher_builder()
                        .backpressure_strategy(iox2.BackpressureStrategy.DiscardData)
                        .max_loaned_samples(messages.PUBLISHER_MAX_LOANED_SAMPLES)
                        .create()
                    )
                except Exception as e:
                    if "ExceedsMaxSupportedPublishers" not in repr(e) + str(e):
                        raise BusError(
                            f"could not create a publisher on {t.name!r}: {e}"
                        ) from e
                    if waited_ms >= messages.PUBLISHER_WAIT_MS:
                        raise PublisherTaken(
                            f"{t.name!r} has every publisher slot held (after {waited_ms} ms "
                            "of sweeping dead nodes): is another source of it running?"
                        ) from e
                    self._node.try_cleanup_dead_nodes()
                    time.sleep(retry_ms / 1000)
                    waited_ms += retry_ms
                    continue
                publisher: Publisher[Any] = Publisher(t, service, port, lock)
                handed_over = True
                return publisher
        finally:
            if not handed_over:
                os.close(lock)

    def _try_writer_lock(self, t: Topic) -> int:
        """The writer lock of ``t`` as an open descriptor, or -1 while another holds it (a
        file removed or replaced after it was opened is not the lock any more: again)."""
        d = os.path.join(self.namespace.root_path, messages.WRITER_LOCK_DIR)
        path = os.path.join(d, t.name.replace("/", ".") + ".lock")
        try:
            while True:
                os.makedirs(d, mode=0o750, exist_ok=True)
                fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    held = os.fstat(fd)
                    now = os.stat(path)
                except BlockingIOError:
                    os.close(fd)
                    return -1
                except FileNotFoundError:
                    os.close(fd)
                    continue
                except BaseException:
                    os.close(fd)
                    raise
                if (now.st_dev, now.st_ino) == (held.st_dev, held.st_ino):
                    return fd
                os.close(fd)
        except OSError as e:
            raise BusError(f"could not take the writer lock of {t.name!r} at {path}: {e}") from e

    def health(
        self, role: Union[Role, str], wait_s: float = 0.5, max_age_s: float = 1.0
    ) -> Optional[Health]:
        """The latest health record of ``role`` (a :class:`Role` or its name), or None when
        there is none younger than ``max_age_s`` (by its ``sent_ns``: the role is not
        running, or has stopped). Health comes at 10 Hz; before the first record this waits
        up to ``wait_s``."""
        if isinstance(role, str):
            try:
                r = Role[role.upper()]
            except KeyError:
                raise BusError(
                    f"no role {role!r}; the roles are {', '.join(x.wire_name for x in Role)}"
                ) from None
        else:
            r = Role(role)
        if r not in self._health_subs:
            self._health_subs[r] = self.subscribe(f"health/{r.wire_name}", Health)
        deadline = time.monotonic() + wait_s
        while True:
            newest = self._health_subs[r].latest()
            if newest is not None:
                self._health_last[r] = newest
            last = self._health_last.get(r)
            if last is not None or time.monotonic() >= deadline:
                break
            time.sleep(0.005)
        if last is None or monotonic_ns() - last.header.sent_ns > max_age_s * 1e9:
            return None
        return last

    def close(self) -> None:
        """Releases the health subscribers and this object's hold on the node (the node
        goes once the subscribers and publishers made from it are gone too)."""
        for sub in self._health_subs.values():
            sub.close()
        self._health_subs.clear()
        self._node = None

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
