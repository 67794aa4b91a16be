"""What :meth:`drivers.backend.ZenohBackend.health` answers, computed for the control loop's every tick.

The answer almost never changes, so the steady state costs a few integer
compares: the assembler keeps the oldest receive time of any joint
(:attr:`~drivers.joint_state.JointStateAssembler.oldest_heard_ns`); while it
is within ``state_timeout_s`` and the liveliness flags are as before, the
components built last time are returned again (a fresh list of the same
frozen :class:`~kinematics.robot_interface.ComponentHealth` objects). Only
when a joint is stale or never heard are the per-joint masks computed, and
the components are rebuilt only when the masks, the flags or the connection
differ from the last answer's.

The components and messages are those docs/drivers.md lists: ``driver.<name>``
per required driver (its liveliness token; "frozen" when the token is there
but every joint it serves went silent) and ``zenoh.joint_states`` (every
joint heard within ``state_timeout_s``; the stale ones named, up to four).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from kinematics.robot_interface import ComponentHealth

STATE_COMPONENT = "zenoh.joint_states"
MAX_NAMED_JOINTS = 4  # stale joints named in the detail; the rest counted


def states_ok_detail(state_timeout_s: float) -> str:
    """The healthy ``zenoh.joint_states`` detail (constant: the count of merged states is in ``counters["states"]``)."""
    return f"every joint heard within {state_timeout_s * 1e3:.0f} ms"


class HealthComponents:
    """The backend's health components from its liveliness flags and per-joint receive times; thread-safe.

    Args:
        joint_names: canonical order.
        drivers: required drivers (liveliness token names), in the order reported.
        driver_joints: driver -> canonical indices of the joints it serves (from the deployment's groups);
            a driver without any is never reported frozen.
        state_timeout_s: a joint not heard for longer is stale.
    """

    def __init__(
        self, joint_names: tuple[str, ...], drivers: tuple[str, ...], driver_joints: Mapping[str, NDArray[np.intp]], state_timeout_s: float
    ) -> None:
        self._joint_names = tuple(joint_names)
        self._joints = tuple(np.asarray(driver_joints.get(d, ()), dtype=np.intp) for d in drivers)
        self._timeout_ns = int(state_timeout_s * 1e9)
        ms = f"{state_timeout_s * 1e3:.0f}"
        self._stale_prefix = f"no joint state within {ms} ms for "
        self._present = tuple(ComponentHealth(f"driver.{d}", True, "liveliness token present") for d in drivers)
        self._absent = tuple(ComponentHealth(f"driver.{d}", False, "driver not present (no liveliness token)") for d in drivers)
        frozen = f"frozen: liveliness token present but no joint state within {ms} ms"
        self._frozen = tuple(ComponentHealth(f"driver.{d}", False, frozen) for d in drivers)
        self._disconnected = ComponentHealth(STATE_COMPONENT, False, "not connected")
        self._states_ok = ComponentHealth(STATE_COMPONENT, True, states_ok_detail(state_timeout_s))
        # (key, components) of the last answer, one reference (callers in several threads never see a mixed pair)
        self._last: tuple[tuple[object, ...], tuple[ComponentHealth, ...]] | None = None

    def components(
        self, connected: bool, alive: tuple[bool, ...], oldest_heard_ns: int, heard: NDArray[np.int64], now_ns: int
    ) -> list[ComponentHealth]:
        """The components for this moment (a fresh list of shared frozen objects).

        Args:
            connected: the backend's session is open.
            alive: per required driver (constructor order), its liveliness token exists.
            oldest_heard_ns: the min of ``heard`` (<= 0: a joint never heard); decides the steady state alone.
            heard: per joint, monotonic receive time (0: never); read only when some joint is stale or never heard.
            now_ns: monotonic now.
        """
        cutoff = now_ns - self._timeout_ns
        key: tuple[object, ...]
        stale = never = None
        if oldest_heard_ns > 0 and oldest_heard_ns >= cutoff:
            key = (connected, alive)  # every joint fresh: no driver frozen, nothing to name
        else:
            never = heard == 0
            stale = heard < cutoff  # (now - heard) > timeout
            key = (connected, alive, stale.tobytes(), never.tobytes())
        last = self._last
        if last is not None and last[0] == key:
            return list(last[1])
        if stale is None or never is None:
            stale = never = np.zeros(len(self._joint_names), dtype=bool)
        out = self._build(connected, alive, stale, never)
        self._last = (key, out)
        return list(out)

    def _build(
        self, connected: bool, alive: tuple[bool, ...], stale: NDArray[np.bool_], never: NDArray[np.bool_]
    ) -> tuple[ComponentHealth, ...]:
        out: list[ComponentHealth] = []
        for k, up in enumerate(alive):
            idx = self._joints[k]
            if up and idx.size and bool(np.all(stale[idx] & ~never[idx])):
                out.append(self._frozen[k])
            else:
                out.append(self._present[k] if up else self._absent[k])
        missing = np.flatnonzero(never | stale)
        if not connected:
            out.append(self._disconnected)
        elif missing.size:
            names = [self._joint_names[i] for i in missing]
            shown = ", ".join(names[:MAX_NAMED_JOINTS]) + (f" (+{len(names) - MAX_NAMED_JOINTS})" if len(names) > MAX_NAMED_JOINTS else "")
            out.append(ComponentHealth(STATE_COMPONENT, False, self._stale_prefix + shown))
        else:
            out.append(self._states_ok)
        return tuple(out)
