"""The policy's mood over Zenoh (autonomous mode, issue #7).

Key and message: ``teleop/mood``, a CDR ``std_msgs/msg/String`` whose
``data`` is one of the seven moods (case and surrounding blanks ignored, as
for the operator link's ``ActionName``). The key is the ROS 2 topic
``/teleop/mood`` as zenoh-bridge-ros2dds keys it, so
``ros2 topic pub /teleop/mood std_msgs/msg/String "{data: happy}"`` behind
the bridge switches the mood unchanged. It is the runtime's input, not a
driver's, so it lives outside the robot namespace (``robot/...``).

:class:`MoodZenoh` owns one Zenoh session of its own, whatever the robot
backend: with ``--backend sim`` there is no other session, and the
:class:`~drivers.backend.ZenohBackend`'s session connects out to the driver
ports and listens nowhere, so a mood publisher could not reach it without
relying on peer gossip. By default the session is a loopback peer
*listening* on ``tcp/127.0.0.1:7451`` (the port after the drivers'
7447..7450), multicast scouting off: a publisher connects there explicitly.
``connect`` endpoints (a router) and a JSON5 config file (client mode, TLS)
serve other deployments.

Each sample is checked in this order; the first failure rejects it with a
logged reason (at most one log line a second) and a counter, and the mood
stays as it was: larger than ``max_bytes`` (``rejected_oversized``), not a
CDR String (``rejected_malformed``), not one of the seven moods
(``rejected_unknown``). Otherwise :meth:`PolicySource.set_mood` is called
(``applied``; with the runtime's chunk executor a request for the new mood goes
out at the next 10 Hz step and the output cross-fades into it, see
:mod:`teleop_rt.policy_chunks`). Callbacks run on Zenoh's threads; ``set_mood``
only swaps the chunker's mood string (and counts the change): no lock the loop waits on.

The session is opened by :meth:`MoodZenoh.start` and closed by
:meth:`MoodZenoh.close` (a process with a declared callback subscriber does
not exit otherwise); the runtime does both (``RuntimeConfig.mood_zenoh``).
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from kinematics.support.throttle import LogThrottle, suppressed_note

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

DEFAULT_MOOD_KEY = "teleop/mood"
DEFAULT_MOOD_PORT = 7451
DEFAULT_MOOD_LISTEN = (f"tcp/127.0.0.1:{DEFAULT_MOOD_PORT}",)
DEFAULT_MAX_BYTES = 256  # a mood is <= 7 characters: 4 (encapsulation) + 4 (length) + text + NUL + padding


class MoodSink(Protocol):
    """What :class:`MoodZenoh` needs of :class:`~teleop_rt.policy_source.PolicySource`."""

    @property
    def mood(self) -> str: ...

    def set_mood(self, mood: str) -> None: ...


class MoodZenohError(RuntimeError):
    """The mood session cannot be opened (an endpoint in use or malformed, a bad config file)."""


@dataclass(frozen=True)
class MoodZenohConfig:
    """Where the mood key is heard.

    Attributes:
        key: the key expression subscribed to (default ``teleop/mood``).
        listen: endpoints the session listens on; None: the config file's (none in the default file).
        connect: endpoints the session connects to (e.g. a router); None: the config file's.
        config_path: a JSON5 Zenoh config (default ``config/zenoh/peer-loopback.json5``); listen / connect above replace its own.
        max_bytes: larger payloads are rejected before decoding.
    """

    key: str = DEFAULT_MOOD_KEY
    listen: tuple[str, ...] | None = DEFAULT_MOOD_LISTEN
    connect: tuple[str, ...] | None = None
    config_path: str | None = None
    max_bytes: int = DEFAULT_MAX_BYTES

    def __post_init__(self) -> None:
        import zenoh

        if not isinstance(self.max_bytes, int) or self.max_bytes < 16:
            raise ValueError(f"max_bytes must be an integer >= 16, got {self.max_bytes!r}")
        try:
            zenoh.KeyExpr(self.key)
        except (zenoh.ZError, TypeError) as exc:
            raise ValueError(f"mood key {self.key!r} is not a Zenoh key expression: {exc}") from None


class MoodZenoh:
    """Subscribes to the mood key and switches a :class:`MoodSink`'s mood (see the module docstring)."""

    COUNTERS = ("received", "applied", "rejected_oversized", "rejected_malformed", "rejected_unknown")

    def __init__(self, sink: MoodSink, config: MoodZenohConfig | None = None, session: zenoh.Session | None = None) -> None:
        """No I/O here; :meth:`start` opens the session.

        Args:
            sink: whose mood is switched (a :class:`PolicySource`).
            config: key, endpoints, size limit.
            session: subscribe on this open session (left open by :meth:`close`) instead of opening one.
        """
        self.sink = sink
        self.config = config or MoodZenohConfig()
        self._given_session = session
        self._session: Any = None
        self._subscriber: Any = None
        self._lock = threading.Lock()
        self.counters: dict[str, int] = {name: 0 for name in self.COUNTERS}
        self.last_rejection: str | None = None  # reason of the newest rejected sample
        self._log_throttle = LogThrottle(1.0)  # a flood of bad samples is counted, not logged line by line

    def start(self) -> MoodZenoh:
        """Open the session (unless given) and declare the subscriber; idempotent.

        Raises:
            MoodZenohError: the session cannot be opened; nothing is left open.
        """
        if self._subscriber is not None:
            return self
        import zenoh

        from drivers.session import session_config

        cfg = self.config
        if self._given_session is not None:
            self._session = self._given_session
        else:
            try:
                zcfg = session_config(cfg.config_path, listen=cfg.listen, connect=cfg.connect)
                self._session = zenoh.open(zcfg)
            except (ValueError, FileNotFoundError, zenoh.ZError) as exc:
                raise MoodZenohError(
                    f"mood key {cfg.key!r}: cannot open the Zenoh session (listen {cfg.listen}, connect {cfg.connect}): {exc}"
                ) from None
        try:
            self._subscriber = self._session.declare_subscriber(cfg.key, self._on_sample)
        except Exception as exc:  # noqa: BLE001 - whatever zenoh raises, the session must not stay open
            self._close_session()
            raise MoodZenohError(f"mood key {cfg.key!r}: cannot subscribe: {exc}") from None
        log.info("policy mood on Zenoh key %r (listen %s, connect %s)", cfg.key, cfg.listen, cfg.connect)
        return self

    def _on_sample(self, sample: Any) -> None:
        try:
            self.handle(sample.payload.to_bytes())
        except Exception as exc:  # noqa: BLE001 - a callback that raises only ends up in zenoh's log
            log.error("mood sample handling failed: %s", exc)

    def handle(self, payload: bytes) -> str | None:
        """Check one payload and apply its mood; returns the mood applied, None when rejected (counted, logged)."""
        from drivers.protocol import ProtocolError, decode_string
        from policy.flow.errors import UnknownMoodError

        self._count("received")
        if len(payload) > self.config.max_bytes:
            self._reject("rejected_oversized", f"{len(payload)} bytes > {self.config.max_bytes}")
            return None
        try:
            label = decode_string(payload)
        except ProtocolError as exc:
            self._reject("rejected_malformed", str(exc))
            return None
        try:
            self.sink.set_mood(label)
        except UnknownMoodError as exc:
            self._reject("rejected_unknown", str(exc))
            return None
        self._count("applied")
        return self.sink.mood

    def _count(self, name: str) -> None:
        with self._lock:
            self.counters[name] += 1

    def _reject(self, counter: str, reason: str) -> None:
        with self._lock:
            self.counters[counter] += 1
            self.last_rejection = f"{counter}: {reason}"
        verdict = self._log_throttle.admit()
        if verdict.log:
            log.warning(
                "mood on %r refused (%s): %s; mood stays %s%s",
                self.config.key,
                counter,
                reason,
                self.sink.mood,
                suppressed_note(verdict.suppressed),
            )

    def status(self) -> dict[str, Any]:
        """Key, counters and the last rejection (a copy)."""
        with self._lock:
            return {"key": self.config.key, **self.counters, "last_rejection": self.last_rejection}

    def _close_session(self) -> None:
        if self._given_session is None and self._session is not None:
            try:
                self._session.close()
            except Exception as exc:  # noqa: BLE001 - tidying up only
                log.debug("mood session close: %s", exc)
        self._session = None

    def close(self) -> None:
        """Undeclare the subscriber and close the session (if opened here); idempotent."""
        sub, self._subscriber = self._subscriber, None
        if sub is not None:
            try:
                sub.undeclare()
            except Exception as exc:  # noqa: BLE001 - a closed session already dropped it
                log.debug("mood subscriber undeclare: %s", exc)
        self._close_session()

    def __enter__(self) -> MoodZenoh:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
