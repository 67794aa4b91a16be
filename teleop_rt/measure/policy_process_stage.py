"""``teleop-rt measure policy-process``: the policy's inference in its own process against a thread of the loop's.

Two parts, each interleaved (process, thread, process, thread, ...) so a shared machine's load hits both alike:

1. **chunk time**: the bundled checkpoint's chunk (Tp of the checkpoint, its sampler, one torch thread) computed
   in this process (``ChunkPolicy.predict``) and asked of the inference process over Zenoh (request put -> reply
   received here, and the child's own sampling time);
2. **the loop in autonomous mode**: ``Runtime`` with the stand-in as a child process and the policy in its own
   process vs. on a thread of the loop's process (``policy_process`` True / False), ``--rounds`` runs of
   ``--duration`` s each: tick median / p99, wake-up error p99, overruns.

Prints the load average beside the figures (the machine is shared; figures are not asserted anywhere).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from kinematics.support.samples import summarise


def _fig(values_ms: list[float] | np.ndarray) -> dict[str, float]:
    s = summarise(values_ms)
    return {"median_ms": round(s.median, 3), "p99_ms": round(s.p99, 3), "n": s.n}


def chunk_times(repeats: int, checkpoint: Path | None) -> dict[str, Any]:
    """Interleaved chunk times: in this process, and round trips to the inference process."""
    import torch

    from policy.flow.bundle import bundled_checkpoint
    from policy.flow.inference import ChunkPolicy
    from teleop_rt.policy_link import PolicyProcess
    from teleop_rt.policy_wire import ChunkRequest

    torch.set_num_threads(1)
    policy = ChunkPolicy.load(checkpoint or bundled_checkpoint(), threads=1)
    proc = PolicyProcess(checkpoint).start()
    try:
        rng = np.random.default_rng(0)
        state = np.tile(np.r_[0, 0, 0, 1, 0.1, 0.2, 1.0, 0, 0, 0, 1, 0.1, -0.2, 1.0, 0, 0, 0, 1, np.zeros(14)], (2, 1))
        target = np.tile([0.5, 0.0, 1.0, 0, 0, 0, 1.0], (2, 1))
        local, remote, child = [], [], []
        for i in range(repeats + 3):
            s = state + rng.normal(scale=1e-3, size=state.shape)
            t0 = time.perf_counter()
            policy.predict("calm", s, target, seed=i)
            t_local = (time.perf_counter() - t0) * 1e3
            req = ChunkRequest.of("calm", s, target, i, i)
            t0 = time.perf_counter()
            proc.request(req)
            while True:
                reply = proc.take()
                if reply is not None and reply.request_id == req.request_id:
                    break
                if proc.failure() is not None or time.perf_counter() - t0 > 30:
                    raise RuntimeError(f"no reply from the inference process: {proc.failure()}")
                time.sleep(0.0002)
            t_remote = (time.perf_counter() - t0) * 1e3
            if i >= 3:  # warm-up
                local.append(t_local)
                remote.append(t_remote)
                child.append(reply.chunk_ms)
        return {"in_process": _fig(local), "process_round_trip": _fig(remote), "process_child_sampling": _fig(child)}
    finally:
        proc.stop()


def loop_run(policy_process: bool, duration_s: float) -> dict[str, Any]:
    """One autonomous run with the stand-in as a child process: the loop's figures."""
    from drivers.backend import ZenohBackend
    from teleop_rt.loop import LoopConfig
    from teleop_rt.measure.standin import wait_alive
    from teleop_rt.operator.server import OperatorLinkConfig
    from teleop_rt.runtime import Runtime, RuntimeConfig
    from video import VideoConfig

    config = RuntimeConfig(
        backend="standin",
        link=OperatorLinkConfig(port=0, allow_legacy=True),
        loop=LoopConfig(realtime=False),
        stream_cameras=(),
        video=VideoConfig(enabled=False),
        autonomous=True,
        mood="happy",
        policy_process=policy_process,
    )
    runtime = Runtime(config)
    runtime.start()
    try:
        if isinstance(runtime.backend, ZenohBackend):
            wait_alive(runtime.backend, 60.0)
        time.sleep(1.0)  # past the first chunk and the engagement
        loop = runtime.loop
        t0 = loop.counters.ticks
        stats0 = loop.timer.stats()
        time.sleep(duration_s)
        ticks = loop.times.samples("tick")[-(loop.counters.ticks - t0) :] / 1e6
        stats = loop.timer.stats()
        wake = stats.wake_errors_ns / 1e3
        return {
            "policy_process": policy_process,
            "tick": _fig(ticks),
            "wake_error_p99_us": round(float(np.percentile(wake, 99)), 1) if wake.size else None,
            "overruns": stats.overruns - stats0.overruns,
            "ticks": stats.ticks - stats0.ticks,
            "policy_steps": runtime.policy.steps if runtime.policy is not None else 0,
            "holds": loop.supervisor.holds,
        }
    finally:
        runtime.stop()


def run_stage(args: argparse.Namespace) -> int:
    load = [os.getloadavg()[0]]
    print("teleop-rt measure policy-process: chunk times, then the loop (process / thread interleaved)", file=sys.stderr, flush=True)
    chunks = chunk_times(args.repeats, args.checkpoint)
    load.append(os.getloadavg()[0])
    runs = []
    for r in range(args.rounds):
        for pp in (True, False) if r % 2 == 0 else (False, True):
            runs.append(loop_run(pp, args.duration))
            print(f"  round {r + 1}: policy_process={pp}: {runs[-1]['tick']}", file=sys.stderr, flush=True)
    load.append(os.getloadavg()[0])
    print("\n== teleop-rt measure policy-process ==")
    for name, f in chunks.items():
        print(f"chunk {name:26} median {f['median_ms']:8.3f} ms  p99 {f['p99_ms']:8.3f} ms  (n {f['n']})")
    by: dict[bool, dict[str, Any]] = {}
    for pp in (True, False):
        mine = [r for r in runs if r["policy_process"] is pp]
        ticks = [r["tick"] for r in mine]
        by[pp] = {
            "tick_median_ms": float(np.median([t["median_ms"] for t in ticks])),
            "tick_p99_ms": float(np.median([t["p99_ms"] for t in ticks])),
            "wake_error_p99_us": float(np.median([r["wake_error_p99_us"] or 0 for r in mine])),
            "overruns": int(sum(r["overruns"] for r in mine)),
            "ticks": int(sum(r["ticks"] for r in mine)),
        }
        name = "inference process" if pp else "thread of the loop"
        b = by[pp]
        print(
            f"loop, policy on a {name:18} tick median {b['tick_median_ms']:.3f} ms p99 {b['tick_p99_ms']:.3f} ms (median of runs); "
            f"wake-up p99 {b['wake_error_p99_us']:.0f} us; overruns {b['overruns']} / {b['ticks']} ticks"
        )
    if by[False]["tick_p99_ms"] > 0:
        print(f"ratio process / thread: tick p99 {by[True]['tick_p99_ms'] / by[False]['tick_p99_ms']:.2f}")
    print(f"load average (1 min) before, between, after: {', '.join(f'{x:.2f}' for x in load)} (shared machine)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps({"chunks": chunks, "runs": runs, "summary": {str(k): v for k, v in by.items()}, "load": load}, indent=2)
        )
        print(f"wrote {args.json}")
    return 0


def register(stages: Any) -> None:
    from kinematics.support.cli_args import float_in, int_in

    p = stages.add_parser(
        "policy-process", help="the policy's inference in its own process vs a thread of the loop's: chunk time, loop tick"
    )
    p.add_argument("--repeats", type=int_in(1, 10_000, "a number"), default=30, help="chunks timed each way (default 30)")
    p.add_argument("--rounds", type=int_in(1, 20, "a number"), default=2, help="loop runs each way, interleaved (default 2)")
    p.add_argument("--duration", type=float_in(2.0, 600.0, "seconds"), default=10.0, help="seconds a loop run is measured (default 10)")
    p.add_argument("--checkpoint", type=Path, default=None, help="policy checkpoint (default: the bundled one)")
    p.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    p.set_defaults(func=run_stage)
