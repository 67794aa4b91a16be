"""`JointStateAssembler`: ``sensor_msgs/JointState`` messages of one or several drivers merged into one robot state.

The runtime's :class:`~drivers.backend.ZenohBackend` and the video process
(:mod:`teleop_rt.video_process`) both hear ``<ns>/joint_states``, where each
driver publishes the joints it serves (docs/drivers.md): a message names
some joints, in its own order. The assembler merges each message by name
into a fresh canonical-order :class:`~kinematics.robot_interface.JointState`
(read-only arrays, one reference swapped per message, so readers never see
a half-merged state) once every joint of the description has been heard.

What it refuses, counts and leaves without effect:

- ``bad_states``: not a JointState, sizes that do not match, duplicate
  names (:func:`drivers.protocol.decode_joint_state`), a non-finite position
  or velocity;
- ``stale_states``: a message older than (or as old as) what was already
  merged for one of its joints (reordered or duplicated on the way); it
  would move those joints back in time. A message older by more than
  ``clock_step_s`` is not a reordering but a publisher whose clock went
  back (a restarted driver, a stepped clock): it is merged and counted in
  ``clock_steps``, so a joint is never locked out by its own old stamps;
- ``unknown_joints``: messages naming joints the description does not know
  (the known ones are merged).
"""

from __future__ import annotations

import threading
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from drivers.protocol import ProtocolError
from drivers.wire_states import JointStateDecoder
from kinematics.description import RobotDescription
from kinematics.robot_interface import JointState
from kinematics.support.clock import WireClock

COUNTERS = ("states", "bad_states", "stale_states", "unknown_joints", "clock_steps")


class Merge(NamedTuple):
    """What :meth:`JointStateAssembler.add` did with one message."""

    merged: bool  # False: refused (counted) and without effect
    state: JointState | None  # the merged state this message made; None while joints are missing (or refused)


_REFUSED = Merge(False, None)


class JointStateAssembler:
    """Merges JointState messages by joint name; thread-safe (Zenoh calls back on several threads)."""

    def __init__(self, description: RobotDescription, clock: WireClock, clock_step_s: float = 1.0) -> None:
        """Args:
        description: the robot (its joint names give the canonical order).
        clock: converts the messages' ``header.stamp`` (realtime, the wire's) to this process's monotonic clock.
        clock_step_s: a message older than the merged state by more than this is a publisher's clock going back.

        Raises:
            ValueError: a ``clock_step_s`` that is not a positive finite number.
        """
        if isinstance(clock_step_s, bool) or not isinstance(clock_step_s, (int, float)) or not (0 < clock_step_s < float("inf")):
            raise ValueError(f"clock_step_s must be a positive finite number of seconds, got {clock_step_s!r}")
        self.description = description
        self.clock = clock
        self.clock_step_ns = int(clock_step_s * 1e9)
        n = description.n_joints
        self._index = {name: i for i, name in enumerate(description.joint_names)}
        self._lock = threading.Lock()
        self._pos = np.array(description.rest, dtype=np.float64)
        self._vel = np.zeros(n)
        self._stamp = np.full(n, np.iinfo(np.int64).min, dtype=np.int64)  # wire stamp merged per joint
        # monotonic receive time per joint, 0: never; replaced whole (read-only) on every merge, so a reader takes it without the lock
        self._heard_ns = np.zeros(n, dtype=np.int64)
        self._heard_ns.setflags(write=False)
        self._oldest_heard_ns = 0  # min of _heard_ns (<= 0 while a joint was never heard): the per-tick health check reads only this
        self._name_maps: dict[tuple[str, ...], tuple[NDArray[np.intp], NDArray[np.intp], bool]] = {}
        self._state: JointState | None = None
        self._decoder = JointStateDecoder()  # decode_joint_state's results; a driver's repeated layout read straight (~10x faster)
        self.counters = dict.fromkeys(COUNTERS, 0)

    @property
    def state(self) -> JointState | None:
        """The newest merged state (canonical order, read-only, monotonic stamp), None until every joint was heard."""
        return self._state

    def heard_ns(self) -> NDArray[np.int64]:
        """Per joint, the monotonic time a message last updated it (0: never); a copy."""
        return self._heard_ns.copy()

    def heard_view(self) -> NDArray[np.int64]:
        """:meth:`heard_ns` without the copy: a read-only snapshot, never changed after it is returned."""
        return self._heard_ns

    @property
    def oldest_heard_ns(self) -> int:
        """The oldest of :meth:`heard_ns` (<= 0 while some joint was never heard): one int, for checks every tick."""
        return self._oldest_heard_ns

    def add(self, payload: bytes, received_ns: int) -> Merge:
        """Decode and merge one message received at ``received_ns`` (monotonic).

        Returns:
            Whether it was merged, and the merged state it made (None until every joint has been heard).
        """
        try:
            msg = self._decoder.decode(payload)
        except ProtocolError:
            return self._count("bad_states")
        if not (np.all(np.isfinite(msg.position)) and np.all(np.isfinite(msg.velocity))):
            return self._count("bad_states")
        src, dst, unknown = self._name_map(msg.names)
        with self._lock:
            if unknown:
                self.counters["unknown_joints"] += 1
            if dst.size:
                newest = int(self._stamp[dst].max())
                if msg.stamp_ns <= newest:
                    if newest - msg.stamp_ns <= self.clock_step_ns:
                        self.counters["stale_states"] += 1
                        return _REFUSED
                    self.counters["clock_steps"] += 1
            pos, vel = self._pos.copy(), self._vel.copy()
            pos[dst], vel[dst] = msg.position[src], msg.velocity[src]
            self._pos, self._vel = pos, vel
            self._stamp[dst] = msg.stamp_ns
            heard = self._heard_ns.copy()
            heard[dst] = received_ns
            heard.setflags(write=False)
            oldest = int(heard.min())
            self._heard_ns, self._oldest_heard_ns = heard, oldest
            self.counters["states"] += 1
            if oldest <= 0:  # some joint never heard
                return Merge(True, None)
            pos.setflags(write=False)
            vel.setflags(write=False)
            state = JointState(stamp_ns=self.clock.from_wire(msg.stamp_ns), position=pos, velocity=vel)
            self._state = state
        return Merge(True, state)

    def _count(self, name: str) -> Merge:
        with self._lock:
            self.counters[name] += 1
        return _REFUSED

    def _name_map(self, names: tuple[str, ...]) -> tuple[NDArray[np.intp], NDArray[np.intp], bool]:
        m = self._name_maps.get(names)
        if m is None:
            index = self._index
            src = [i for i, n in enumerate(names) if n in index]
            m = (np.array(src, dtype=np.intp), np.array([index[names[i]] for i in src], dtype=np.intp), len(src) < len(names))
            if len(self._name_maps) < 256:  # a publisher inventing names must not grow this without bound
                self._name_maps[names] = m
        return m
