"""``teleop-rt measure check``: how long the pre-flight takes against the stand-in, beside its floor.

The stand-in runs as its own process (``driver sim --config``, a deployment written for a free
loopback port). Figures: ``run_check`` in this process (session open to verdict, the 0.5 s
listening window included), and the whole ``teleop-rt check`` command as a new process (Python
start-up and imports included: what an operator waits for). Baseline, same run: the least any
check needs (a session opened with the same file, the driver's liveliness token seen, one status get, closed).
Budget: the command < 2 s (issue 14), p99.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

CHECK_BUDGET_S = 2.0
IN_PROCESS = "check, in process (session -> verdict, 0.5 s window)"
COMMAND = "teleop-rt check, the whole command (new process)"
FLOOR = "session open + the driver's token + status get + close"

DEPLOYMENT = """backend = "zenoh"
[zenoh]
connect = ["tcp/127.0.0.1:{port}"]
[drivers.sim]
groups = ["torso", "left_arm", "right_arm", "neck", "ears"]
cameras = ["head"]
[drivers.sim.zenoh]
listen = ["tcp/127.0.0.1:{port}"]
[cameras.head]
driver = "sim"
"""


def _floor(deployment: Any) -> float:
    import zenoh

    from drivers.protocol import Keys
    from drivers.session import session_config

    s = deployment.session
    keys = Keys(deployment.namespace)
    t0 = time.perf_counter()
    session = zenoh.open(session_config(s.config, mode=s.mode, listen=s.listen, connect=s.connect))
    try:
        seen = threading.Event()  # as check does: a liveliness subscriber with history (a get may wait out its timeout)
        sub = session.liveliness().declare_subscriber(keys.liveliness("sim"), lambda _s: seen.set(), history=True)
        seen.wait(5.0)
        [r for r in session.get(keys.status("sim"), timeout=1.0)]
        sub.undeclare()
    finally:
        session.close()
    return time.perf_counter() - t0


def run_check_stage(runs: int = 10, command_runs: int = 5) -> Any:
    from drivers.deployment import load_deployment
    from drivers.testing import REPO_ROOT, DriverProcess, free_port
    from teleop_rt.check import run_check
    from teleop_rt.measure.report import Figure, StageReport

    report = StageReport("check")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "deploy.toml"
        path.write_text(DEPLOYMENT.format(port=free_port()))
        dep = load_deployment(path)
        inproc, command, floor, verdicts = [], [], [], []
        with DriverProcess(["sim", "--config", str(path)]):
            run_check(dep)  # warm-up: imports, first connection
            for k in range(max(runs, command_runs)):  # interleaved, so load changes hit all three alike
                if k < runs:
                    floor.append(_floor(dep))
                    rep = run_check(dep)
                    inproc.append(rep.elapsed_s)
                    verdicts.append(rep.ok)
                if k < command_runs:
                    t0 = time.perf_counter()
                    out = subprocess.run(
                        [sys.executable, "-m", "teleop_rt", "--log-level", "WARNING", "check", "--config", str(path)],
                        cwd=REPO_ROOT,
                        capture_output=True,
                        text=True,
                        timeout=300,
                    )
                    command.append(time.perf_counter() - t0)
                    verdicts.append(out.returncode == 0)
    report.figures[IN_PROCESS] = Figure.of(inproc, "s")
    report.figures[COMMAND] = Figure.of(command, "s")
    report.baselines[FLOOR] = Figure.of(floor, "s")
    report.add_ratio(IN_PROCESS, FLOOR)
    report.add_budget(COMMAND, "p99", CHECK_BUDGET_S)
    report.notes.append(f"{sum(verdicts)} of {len(verdicts)} checks said ready (the stand-in was there each time)")
    report.notes.append(
        "the in-process figure includes the 0.5 s listening window (--window) for the rates; the command adds Python start-up and imports"
    )
    return report


def _cmd(args: Any) -> int:
    report = run_check_stage(args.runs, args.command_runs)
    report.print()
    if args.json:
        report.write_json(args.json)
        print(f"wrote {args.json}")
    return 0


def register(measure_stages: Any) -> None:
    from kinematics.support.cli_args import int_in

    p = measure_stages.add_parser(
        "check", help="teleop-rt check against the stand-in process, in process and as a command, beside a bare session's floor"
    )
    p.add_argument("--runs", type=int_in(1, 1000, "a number of runs"), default=10, help="in-process checks (default 10)")
    p.add_argument("--command-runs", type=int_in(1, 100, "a number of runs"), default=5, help="teleop-rt check commands (default 5)")
    p.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    p.set_defaults(func=_cmd)
