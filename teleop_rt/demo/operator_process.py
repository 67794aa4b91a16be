"""The built-in operator in a process of its own: ``python -m teleop_rt.demo.operator_process``.

A headset is another machine: the demo's synthetic operator (JSON at 72 Hz,
statuses and the compensated video stream coming back) should not share the
control loop's interpreter lock either. The token comes in the environment
(``TELEOP_RT_TOKEN``), never on the command line. It prints
``operator: ready`` once started and, at the end, one JSON line with what it
sent and received and the scheduling it runs with (``--realtime``, drivers.realtime); it stops after ``--duration`` or when its stdin closes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass, replace

from teleop_rt.demo.trace import OperatorState

READY_LINE = "operator: ready"


@dataclass(frozen=True)
class HoldTrigger:
    """Record one episode: the right trigger is held from 1 s until 1 s before the end."""

    duration_s: float

    def __call__(self, t: float, state: OperatorState) -> OperatorState:
        pressed = 1.0 <= t <= self.duration_s - 1.0
        return replace(state, trigger=(0.0, 1.0 if pressed else 0.0))


def main(argv: Sequence[str] | None = None) -> int:
    from drivers.realtime import add_realtime_argument, apply_process_realtime
    from drivers.testing import exit_with_parent
    from teleop_rt.demo.operator_client import OperatorClient, OperatorClientConfig

    exit_with_parent()
    p = argparse.ArgumentParser(
        prog="python -m teleop_rt.demo.operator_process", description="the built-in operator (a child of teleop-rt demo)"
    )
    p.add_argument("--url", required=True)
    p.add_argument("--protocol", choices=["v1", "legacy"], default="v1")
    p.add_argument("--rate", type=float, default=72.0)
    p.add_argument("--duration", type=float, required=True)
    p.add_argument("--record", action="store_true", help="hold the right trigger from 1 s to 1 s before the end (one episode)")
    add_realtime_argument(p)
    args = p.parse_args(argv)
    if not (0 < args.duration <= 86400):
        p.error("--duration must be in (0, 86400]")
    realtime = apply_process_realtime(args.realtime)  # before the client's threads: they inherit it
    try:
        config = OperatorClientConfig(url=args.url, protocol=args.protocol, token=os.environ.get("TELEOP_RT_TOKEN", ""), rate_hz=args.rate)
    except ValueError as exc:
        p.error(str(exc))
    client = OperatorClient(config, hook=HoldTrigger(args.duration) if args.record else None)
    done = threading.Event()

    def watch_stdin() -> None:
        for _ in sys.stdin:
            pass
        done.set()

    threading.Thread(target=watch_stdin, name="operator-stdin", daemon=True).start()
    client.start()
    print(READY_LINE, flush=True)
    done.wait(args.duration)
    client.stop()
    print(
        json.dumps(
            {
                "sent": client.sent,
                "statuses": len(client.statuses()),
                "received_binary": client.received_binary,
                "error": client.error,
                "realtime": realtime,
            }
        ),
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
