"""Realtime settings of a process or thread: scheduling class and priority, nice, CPU affinity, locked memory.

One implementation for every part. The control loop's thread (``teleop_rt.loop``) and every child the runtime
starts (the stand-in ``python -m drivers sim``, the demo's operator and composer) apply their own settings inside
themselves, first thing in ``main``: on Linux scheduling class, priority, nice and affinity belong to a thread and
are inherited by the threads it starts later (Zenoh's, the physics and render threads), so applying them before
anything else starts covers the whole process. It lives here, not in ``kinematics/support`` (pure pieces, no
system calls), because drivers may not import ``teleop_rt`` and ``teleop_rt`` may import drivers.

Settings are written as a short spec, the form the runtime passes on a child's command line (``--realtime``):

- ``off``: leave everything as it is;
- ``fifo:P``: ``SCHED_FIFO`` at priority ``P`` (1-99);
- ``nice:N``: normal scheduling (``SCHED_OTHER``) at nice ``N`` (-20..19);

each optionally followed by ``@CPUS`` (CPU affinity, e.g. ``@1`` or ``@0-1`` or ``@0,2``) and ``+mlock``
(``mlockall``: no page faults on the way). Where the OS refuses a step (no ``CAP_SYS_NICE``, a container, not
Linux) it logs one warning per refused step and kind per process and runs on; :func:`scheduling` says what the
thread actually got, which is what a child reports in its status or summary.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
from dataclasses import dataclass
from typing import Literal

log = logging.getLogger(__name__)

_warned: set[str] = set()  # each kind of refusal is logged once per process
_SPEC = re.compile(r"^(off|fifo:(-?\d+)|nice:(-?\d+))(?:@([0-9,\-]+))?(\+mlock)?$")
_POLICIES = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE") if hasattr(os, n)}


@dataclass(frozen=True)
class RealtimeSettings:
    """What a process (or thread) asks the OS for; :meth:`parse` reads the spec form."""

    policy: Literal["off", "fifo", "nice"] = "off"
    priority: int = 0  # SCHED_FIFO priority (fifo)
    nice: int = 0  # nice value (nice)
    cpus: frozenset[int] | None = None  # CPU affinity; None: leave as is
    lock_memory: bool = False  # mlockall(MCL_CURRENT | MCL_FUTURE)

    def __post_init__(self) -> None:
        if self.policy not in ("off", "fifo", "nice"):
            raise ValueError(f"realtime policy must be off, fifo or nice, got {self.policy!r}")
        if self.policy == "fifo" and not (1 <= self.priority <= 99):
            raise ValueError(f"SCHED_FIFO priority must be in 1..99, got {self.priority}")
        if self.policy == "nice" and not (-20 <= self.nice <= 19):
            raise ValueError(f"nice must be in -20..19, got {self.nice}")
        if self.cpus is not None and (not self.cpus or any(c < 0 or c > 4095 for c in self.cpus)):
            raise ValueError(f"cpus must be a non-empty set of CPU numbers in 0..4095, got {sorted(self.cpus)}")

    @classmethod
    def parse(cls, text: str) -> RealtimeSettings:
        """``off | fifo:P | nice:N``, then optionally ``@CPUS`` and ``+mlock`` (module docstring).

        Raises:
            ValueError: not that form, or a value out of range.
        """
        m = _SPEC.match(text.strip()) if isinstance(text, str) and len(text) <= 64 else None
        if m is None:
            raise ValueError(
                f"realtime settings must be off, fifo:PRIORITY or nice:N, optionally @CPUS and +mlock (e.g. fifo:40@1+mlock), got {text!r}"
            )
        kind = m.group(1).split(":")[0]
        cpus = _parse_cpus(m.group(4)) if m.group(4) else None
        policy: Literal["off", "fifo", "nice"] = "fifo" if kind == "fifo" else "nice" if kind == "nice" else "off"
        return cls(policy, int(m.group(2) or 0), int(m.group(3) or 0), cpus, bool(m.group(5)))

    def spec(self) -> str:
        """The spec form (``parse(s.spec()) == s``)."""
        head = {"off": "off", "fifo": f"fifo:{self.priority}", "nice": f"nice:{self.nice}"}[self.policy]
        cpus = "@" + ",".join(str(c) for c in sorted(self.cpus)) if self.cpus else ""
        return head + cpus + ("+mlock" if self.lock_memory else "")


def _parse_cpus(text: str) -> frozenset[int]:
    cpus: set[int] = set()
    for part in text.split(","):
        lo, sep, hi = part.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"CPU list must be like 0,2 or 0-1, got {text!r}")
        first, last = int(lo), int(hi) if sep else int(lo)
        if last < first or last > 4095:
            raise ValueError(f"CPU range {part!r} is empty or beyond 4095")
        cpus.update(range(first, last + 1))
    return frozenset(cpus)


def apply_realtime(settings: RealtimeSettings) -> list[str]:
    """Apply ``settings`` to the calling thread (and so to the threads it starts later); returns what was refused.

    Each step degrades to a warning (logged once per kind per process) where the OS or permissions refuse it;
    nothing raises.
    """
    problems: list[str] = []
    if settings.policy == "fifo":
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(settings.priority))
        except (AttributeError, OSError) as exc:
            problems.append(f"SCHED_FIFO {settings.priority} refused ({exc}); running with normal scheduling")
    elif settings.policy == "nice":
        try:
            if os.sched_getscheduler(0) != os.SCHED_OTHER:  # from a realtime parent: back to normal scheduling first
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            os.setpriority(os.PRIO_PROCESS, 0, settings.nice)  # on Linux PRIO_PROCESS 0 is the calling thread
        except (AttributeError, OSError) as exc:
            problems.append(f"nice {settings.nice} refused ({exc}); running at nice {_nice()}")
    if settings.cpus:
        try:
            os.sched_setaffinity(0, settings.cpus)
        except (AttributeError, OSError) as exc:
            problems.append(f"CPU affinity {sorted(settings.cpus)} refused ({exc})")
    if settings.lock_memory:
        try:
            import ctypes

            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            mcl_current, mcl_future = 1, 2
            if libc.mlockall(mcl_current | mcl_future) != 0:
                problems.append(f"mlockall failed (errno {ctypes.get_errno()}); memory may page")
        except OSError as exc:
            problems.append(f"mlockall unavailable ({exc})")
    for p in problems:
        kind = p.split(" (")[0]
        if kind not in _warned:
            _warned.add(kind)
            log.warning("%s", p)
    return problems


@dataclass(frozen=True)
class ThreadLift:
    """What :func:`lift_normal_threads` did: the threads it moved to ``SCHED_FIFO``, and what the OS refused."""

    priority: int
    lifted: int
    refused: tuple[str, ...] = ()

    def as_dict(self) -> dict[str, object]:
        return {"policy": "SCHED_FIFO", "priority": self.priority, "lifted": self.lifted, "refused": list(self.refused)}


def lift_normal_threads(priority: int, skip: frozenset[int] = frozenset()) -> ThreadLift:
    """``SCHED_FIFO`` ``priority`` for every thread of this process that runs with normal scheduling now, but ``skip``.

    ``skip`` holds native thread ids (``threading.get_native_id()``). Threads started later inherit the setting of
    the thread that starts them. Linux only (``/proc/self/task``); elsewhere, and where the OS refuses, nothing
    changes and the refusal is reported (and logged once).

    Raises:
        ValueError: ``priority`` outside 1..99.
    """
    if isinstance(priority, bool) or not isinstance(priority, int) or not 1 <= priority <= 99:
        raise ValueError(f"SCHED_FIFO priority must be an int in 1..99, got {priority!r}")
    try:
        tids = [int(name) for name in os.listdir("/proc/self/task")]
    except (OSError, ValueError) as exc:
        return _lift_refused(priority, 0, [f"threads not listed ({exc})"])
    lifted, refused = 0, []
    for tid in tids:
        if tid in skip:
            continue
        try:
            if os.sched_getscheduler(tid) != os.SCHED_OTHER:
                continue  # already realtime (the loop), or idle / batch on purpose
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            lifted += 1
        except ProcessLookupError:
            continue  # ended since the listing
        except (AttributeError, OSError) as exc:
            refused.append(f"SCHED_FIFO {priority} for thread {tid} refused ({exc})")
    return _lift_refused(priority, lifted, refused)


def _lift_refused(priority: int, lifted: int, refused: list[str]) -> ThreadLift:
    if refused and "thread lift" not in _warned:
        _warned.add("thread lift")
        log.warning("%s%s", refused[0], f" (and {len(refused) - 1} more)" if len(refused) > 1 else "")
    return ThreadLift(priority, lifted, tuple(refused))


_process: dict[str, object] | None = None  # what apply_process_realtime asked for and got


def apply_process_realtime(settings: RealtimeSettings) -> dict[str, object]:
    """A process's main applies its settings with this, first thing: :func:`apply_realtime`, and the outcome kept
    for :func:`process_realtime` (the child's status or summary reports it). Returns that record."""
    global _process
    refused = apply_realtime(settings)
    _process = {"requested": settings.spec(), "refused": refused, **scheduling()}
    return dict(_process)


def process_realtime() -> dict[str, object] | None:
    """``{"requested": spec, "refused": [...], "policy", "priority", "nice", "cpus", "memory_locked"}`` as applied by
    :func:`apply_process_realtime` in this process's main thread; None if it never ran."""
    return None if _process is None else dict(_process)


def scheduling() -> dict[str, object]:
    """What the calling thread runs with now: ``{"policy", "priority", "nice", "cpus", "memory_locked"}``."""
    try:
        policy = _POLICIES.get(os.sched_getscheduler(0), "unknown")
        priority = os.sched_getparam(0).sched_priority
    except (AttributeError, OSError):
        policy, priority = "unknown", 0
    try:
        cpus: list[int] | None = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = None
    return {"policy": policy, "priority": priority, "nice": _nice(), "cpus": cpus, "memory_locked": _memory_locked()}


def _nice() -> int:
    try:
        return os.getpriority(os.PRIO_PROCESS, 0)
    except (AttributeError, OSError):
        return 0


def _memory_locked() -> bool:
    """Locked memory (``VmLck`` in /proc/self/status) above zero."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmLck:"):
                    return int(line.split()[1]) > 0
    except (OSError, ValueError, IndexError):
        pass
    return False


def realtime_arg(text: str) -> RealtimeSettings:
    """argparse type for ``--realtime SPEC``."""
    try:
        return RealtimeSettings.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_realtime_argument(parser: argparse.ArgumentParser, default: str = "off") -> None:
    """``--realtime SPEC`` for a process's main (drivers, the demo's children)."""
    parser.add_argument(
        "--realtime",
        type=realtime_arg,
        default=RealtimeSettings.parse(default),
        metavar="SPEC",
        help=f"this process's scheduling: off, fifo:PRIORITY or nice:N, optionally @CPUS and +mlock (docs/drivers.md, Realtime settings; default {default})",
    )
