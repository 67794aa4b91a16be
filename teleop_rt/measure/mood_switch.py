"""``teleop-rt measure mood-switch``: the largest step at a mood switch, blended vs. naive, beside the within-chunk steps.

The autonomous policy (the bundled checkpoint unless ``--checkpoint``) drives the MuJoCo stand-in in lock-step
through the real control loop (:func:`teleop_rt.loop_factory.build_loop`, 120 Hz synthetic clock; the policy's
chunks computed inline, :class:`~teleop_rt.policy_chunks.LocalChunkService`, so the figures do not depend on the
machine's load), and the mood is switched several times mid-run. The same run is made twice, same seeds and same
switch times: with the live path's blended switch (:class:`~teleop_rt.policy_chunks.ChunkExecutor`,
``mood_blend=True``) and with the naive one (the new mood from the next regular request, the ordinary 3-step
blend). Step size: :func:`~teleop_rt.policy_chunks.step_sizes` of the executed 10 Hz actions (mean |change| over the
body's 26 dimensions, head, hands and ears, each in units of the policy's action std; the eyes blink by design). Per switch, the largest step in the ``window`` steps after
it; against it the median and p99 of the within-chunk steps (steps that are neither a chunk boundary nor inside a
switch window) of the same roll-out. Writes a JSON and a PNG of action channels and step sizes around one switch.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from kinematics.support.samples import percentile

if TYPE_CHECKING:
    from kinematics.description import RobotDescription
    from policy.flow.inference import ChunkPolicy
    from teleop_rt.policy_chunks import StepRecord

RATE_HZ = 120.0
START_NS = 5_000_000_000
DEFAULT_MOODS = ("calm", "happy", "fear", "bored", "curious", "angry", "sad", "calm")
PLOT_CHANNELS = ("left_ear", "head.r10", "left_ee.z", "right_ee.y", "left_eye.upper_lid")


@dataclass
class Rollout:
    """One roll-out's executed steps and where its switches were."""

    mood_blend: bool
    records: list[StepRecord]
    switch_at: list[int]  # record index of the first step after each set_mood
    moods: list[str]
    std: NDArray[np.float64]
    limited_steps: int = 0
    late: int = 0
    holds: int = 0

    @property
    def actions(self) -> NDArray[np.float64]:
        return np.array([r.action for r in self.records])

    def steps(self) -> NDArray[np.float64]:
        from teleop_rt.policy_chunks import step_sizes

        return step_sizes(self.actions, self.std)


@dataclass
class SwitchFigures:
    """One roll-out's figures."""

    at_switch: list[float]  # per switch: the largest step from the new mood's first step to the end of its blend
    largest: list[float]  # per switch: the largest step within the window after it (the new mood's own motion too)
    within_median: float
    within_p99: float
    boundary_median: float  # regular chunk switches outside the windows
    n_within: int
    extra: dict[str, Any] = field(default_factory=dict)


def rollout(
    description: RobotDescription,
    policy: ChunkPolicy,
    moods: Sequence[str],
    every_s: float,
    first_s: float,
    mood_blend: bool,
    seed: int = 0,
) -> Rollout:
    """Drive the lock-step stand-in through the loop; ``moods[0]`` from the start, each next one ``every_s`` later
    (the first switch at ``first_s``), then ``every_s`` more before the end."""
    from dataclasses import replace

    from sim_backend import SimBackend, SimConfig
    from teleop_rt.loop import LoopConfig
    from teleop_rt.loop_factory import build_loop
    from teleop_rt.policy_chunks import ChunkExecutor, LocalChunkService
    from teleop_rt.policy_source import PolicySource, PolicySourceConfig
    from teleop_rt.timing import SyntheticClock

    sim = SimConfig(realtime=False)
    sim = replace(sim, mouse=replace(sim.mouse, seed=seed))
    period_ns = round(1e9 / RATE_HZ)
    switch_ns = [START_NS + int((first_s + i * every_s) * 1e9) for i in range(len(moods) - 1)]
    end_ns = START_NS + int((first_s + (len(moods) - 1) * every_s) * 1e9)
    with SimBackend(description, sim) as backend:
        service = LocalChunkService(policy, seed=seed, threaded=False)
        cfg = PolicySourceConfig(seed=seed, mood_blend=mood_blend)
        source = PolicySource.from_service(description, backend, service, moods[0], cfg, record=True)
        executor = source.chunker
        if not isinstance(executor, ChunkExecutor) or executor.records is None:
            raise RuntimeError("from_service(record=True) gives a recording ChunkExecutor")
        clock = SyntheticClock(start_ns=START_NS, read_ns=1)
        loop = build_loop(description, backend, source, LoopConfig(rate_hz=RATE_HZ), clock=clock)
        switch_at: list[int] = []
        nxt = 0
        while clock.t_ns < end_ns:
            if nxt < len(switch_ns) and clock.t_ns >= switch_ns[nxt]:
                nxt += 1
                source.set_mood(moods[nxt])
                switch_at.append(len(executor.records))
            loop.tick(clock.t_ns)
            backend.step(1.0 / RATE_HZ)
            clock.t_ns += period_ns
        return Rollout(
            mood_blend,
            list(executor.records),
            switch_at,
            list(moods),
            executor.std,
            limited_steps=executor.limited_steps,
            late=executor.late,
            holds=loop.supervisor.holds,
        )


def _blend_region_max(run: Rollout, steps: NDArray[np.float64], s: int, mood: str, blend: int) -> float:
    """The largest step into the new mood: from the step into its first chunk's first step to the end of the blend with
    the old chunk, i.e. the naive switch's boundary step and its ``blend`` linear steps, the blended switch's whole
    cross-fade (up to the step into the next chunk, a regular same-mood boundary like the naive switch's next ones)."""
    recs = run.records
    e = next((i for i in range(s, len(recs)) if recs[i].mood == mood), None)
    if e is None:
        return float("nan")
    end = e + blend  # steps[i] is the step from record i to i + 1
    if run.mood_blend:
        end = next((i for i in range(e + 1, len(recs)) if recs[i].event == "chunk"), len(recs)) - 1
    lo, hi = max(0, e - 1), min(len(steps), end)
    return float(steps[lo:hi].max()) if hi > lo else float("nan")


def figures(run: Rollout, window: int, blend: int = 3) -> SwitchFigures:
    """Largest step after each switch vs. the within-chunk steps of the same roll-out."""
    steps = run.steps()  # steps[i] = record i -> i + 1
    in_window = np.zeros(len(steps), dtype=bool)
    largest, at_switch = [], []
    for n, s in enumerate(run.switch_at):
        lo, hi = max(0, s - 1), min(len(steps), s - 1 + window)
        in_window[lo:hi] = True
        largest.append(float(steps[lo:hi].max()) if hi > lo else float("nan"))
        at_switch.append(_blend_region_max(run, steps, s, run.moods[n + 1], blend))
    boundary = np.zeros(len(steps), dtype=bool)
    for i, r in enumerate(run.records):
        if r.event in ("chunk", "mood") and i > 0:
            boundary[i - 1] = True
    within = steps[~boundary & ~in_window]
    bsteps = steps[boundary & ~in_window]
    return SwitchFigures(
        at_switch,
        largest,
        percentile(within, 50),
        percentile(within, 99),
        percentile(bsteps, 50) if bsteps.size else float("nan"),
        int(within.size),
        {"limited_steps": run.limited_steps, "late": run.late, "holds": run.holds},
    )


def plot(runs: Sequence[Rollout], switch: int, window: int, path: Path, within: dict[bool, SwitchFigures]) -> None:
    """Action channels and step sizes around switch number ``switch`` (both roll-outs overlaid)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from policy.flow.data import ACTION_NAMES

    fig, axes = plt.subplots(len(PLOT_CHANNELS) + 1, 1, figsize=(9, 2.0 * (len(PLOT_CHANNELS) + 1)), sharex=True)
    for run in runs:
        s = run.switch_at[switch]
        lo, hi = max(0, s - window), min(len(run.records), s + 2 * window)
        t = (np.arange(lo, hi) - s) / 10.0
        label = "blended" if run.mood_blend else "naive"
        style = "-" if run.mood_blend else "--"
        a = run.actions[lo:hi]
        for ax, name in zip(axes, PLOT_CHANNELS):
            ax.plot(t, a[:, ACTION_NAMES.index(name)], style, label=label)
            ax.set_ylabel(name, fontsize=8)
        st = run.steps()[lo : hi - 1]
        axes[-1].plot(t[1:], st, style, label=f"{label} step")
    f = within[True]
    axes[-1].axhline(f.within_median, color="grey", lw=0.8, label="within-chunk median")
    axes[-1].axhline(f.within_p99, color="black", lw=0.8, ls=":", label="within-chunk p99")
    axes[-1].set_ylabel("step (std units)", fontsize=8)
    axes[-1].set_xlabel(f"s after the switch {runs[0].moods[switch]} -> {runs[0].moods[switch + 1]}")
    for ax in axes:
        ax.axvline(0.0, color="red", lw=0.8)
        ax.tick_params(labelsize=7)
    axes[0].legend(fontsize=7, loc="upper left")
    axes[-1].legend(fontsize=7, loc="upper left")
    fig.suptitle("mood switch: blended (live path) vs naive, same seeds (teleop-rt measure mood-switch)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _switches(moods: Sequence[str], seeds: Sequence[int]) -> list[tuple[int, str, str]]:
    return [(seed, a, b) for seed in seeds for a, b in zip(moods[:-1], moods[1:])]


def paired(
    description: RobotDescription,
    policy: ChunkPolicy,
    moods: Sequence[str],
    first_s: float,
    after_s: float,
    seeds: Sequence[int],
    window: int,
) -> tuple[list[tuple[Rollout, Rollout]], dict[bool, SwitchFigures]]:
    """One naive and one blended roll-out per consecutive mood pair and seed: identical up to the switch, so the
    two switches start from the same state. Figures pooled per variant (``largest`` / ``at_switch`` per pair)."""
    pairs = []
    for seed, a, b in _switches(moods, seeds):
        pairs.append(tuple(rollout(description, policy, (a, b), after_s, first_s, mb, seed) for mb in (False, True)))
    out: dict[bool, SwitchFigures] = {}
    for v, mb in enumerate((False, True)):
        per = [figures(p[v], window) for p in pairs]
        within = np.concatenate([_within_steps(p[v], window) for p in pairs])
        bsteps = [f.boundary_median for f in per]
        out[mb] = SwitchFigures(
            [f.at_switch[0] for f in per],
            [f.largest[0] for f in per],
            percentile(within, 50),
            percentile(within, 99),
            float(np.nanmedian(bsteps)),
            int(within.size),
            {
                "limited_steps": sum(p[v].limited_steps for p in pairs),
                "late": sum(p[v].late for p in pairs),
                "holds": sum(p[v].holds for p in pairs),
            },
        )
    return [(p[0], p[1]) for p in pairs], out


def _within_steps(run: Rollout, window: int) -> NDArray[np.float64]:
    steps = run.steps()
    keep = np.ones(len(steps), dtype=bool)
    for s in run.switch_at:
        keep[max(0, s - 1) : s - 1 + window] = False
    for i, r in enumerate(run.records):
        if r.event in ("chunk", "mood") and i > 0:
            keep[i - 1] = False
    return steps[keep]


def run_stage(args: argparse.Namespace) -> int:
    import torch

    from kinematics.description import load_description
    from policy.flow.bundle import bundled_checkpoint
    from policy.flow.inference import ChunkPolicy, check_mood

    moods = tuple(m.strip().lower() for m in args.moods.split(","))
    for m in moods:
        check_mood(m)
    if len(moods) < 2:
        print("teleop-rt: error: --moods needs at least two moods", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    description = load_description(args.robot)
    policy = ChunkPolicy.load(args.checkpoint or bundled_checkpoint(), threads=1)
    load_before = os.getloadavg()
    print(
        f"teleop-rt measure mood-switch: {len(moods) - 1} switches x {args.seeds} seeds, each from the same {args.first:g} s start, naive and blended",
        file=sys.stderr,
        flush=True,
    )
    window = args.window
    seeds = list(range(args.seed, args.seed + args.seeds))
    pairs, figs = paired(description, policy, moods, args.first, args.after, seeds, window)
    rows = []
    print(f"\n== teleop-rt measure mood-switch (step = mean |da| over the body's 26 dims, action-std units; window {window} steps) ==")
    for name, f in (("naive", figs[False]), ("blended", figs[True])):
        print(
            f"{name:8} within-chunk step median {f.within_median:.4f} p99 {f.within_p99:.4f} (n {f.n_within}); "
            f"chunk boundary median {f.boundary_median:.4f}; {f.extra}"
        )
    fn, fb = figs[False], figs[True]
    print("per switch: 'at switch' = the largest step into the new mood (naive: the step into its first chunk and its 3")
    print("  blend steps; blended: the whole cross-fade, up to the next, same-mood chunk); 'window' = the largest in the")
    print(f"  {window} steps after the switch (the new mood's own motion too; the trajectories part after the switch)")
    print(f"{'switch':22}{'naive@':>9}{'/p99':>7}{'blended@':>10}{'/p99':>7}{'naive win':>11}{'blended win':>13}")
    labels = [f"{a}->{b}" for _, a, b in _switches(moods, seeds)]
    for i, label in enumerate(labels):
        n, b = fn.at_switch[i], fb.at_switch[i]
        rows.append(
            {"switch": label, "naive_at_switch": n, "blended_at_switch": b, "naive_window": fn.largest[i], "blended_window": fb.largest[i]}
        )
        print(f"{label:22}{n:9.4f}{n / fn.within_p99:7.2f}{b:10.4f}{b / fb.within_p99:7.2f}{fn.largest[i]:11.4f}{fb.largest[i]:13.4f}")
    for what, xs, ys in (("at switch", fn.at_switch, fb.at_switch), ("window", fn.largest, fb.largest)):
        print(
            f"{what}: largest naive {max(xs):.4f} ({max(xs) / fn.within_p99:.2f}x within-chunk p99, {max(xs) / fn.within_median:.1f}x "
            f"median), blended {max(ys):.4f} ({max(ys) / fb.within_p99:.2f}x, {max(ys) / fb.within_median:.1f}x); mean naive "
            f"{np.mean(xs):.4f}, blended {np.mean(ys):.4f} (blended/naive {np.mean(ys) / np.mean(xs):.2f}); "
            f"blended smaller at {sum(y < x for x, y in zip(xs, ys))} of {len(xs)}"
        )
    load_after = os.getloadavg()
    print(f"load average before {load_before[0]:.2f}, after {load_after[0]:.2f} (lock-step: the figures do not depend on it)")
    out = {
        "stage": "mood-switch",
        "window_steps": window,
        "moods": list(moods),
        "first_s": args.first,
        "after_s": args.after,
        "seeds": seeds,
        "switches": rows,
        "naive": dict(vars(fn)),
        "blended": dict(vars(fb)),
        "load_average": [load_before[0], load_after[0]],
    }
    png = args.png or (args.json.with_suffix(".png") if args.json else Path("out/measure_mood_switch.png"))
    worst = int(np.argmax(fn.at_switch))
    plot(pairs[worst], 0, window, png, figs)
    print(f"wrote {png} (the switch with the largest naive step)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def register(stages: Any) -> None:
    from kinematics.support.cli_args import float_in, int_in

    p = stages.add_parser("mood-switch", help="largest step at a mood switch of the autonomous policy: blended vs naive")
    p.add_argument("--moods", default=",".join(DEFAULT_MOODS), help=f"the mood sequence (default {','.join(DEFAULT_MOODS)})")
    p.add_argument(
        "--first", type=float_in(1.0, 60.0, "seconds"), default=3.0, help="seconds of the first mood before a switch (default 3)"
    )
    p.add_argument("--after", type=float_in(1.0, 60.0, "seconds"), default=4.0, help="seconds after a switch (default 4)")
    p.add_argument(
        "--window", type=int_in(4, 100, "steps"), default=24, help="10 Hz steps after a switch searched for its step (default 24)"
    )
    p.add_argument("--seed", type=int, default=0, help="noise and mouse-path seed of the first roll-out pair")
    p.add_argument("--seeds", type=int_in(1, 100, "a number of seeds"), default=1, help="seeds per switch (default 1)")
    p.add_argument("--checkpoint", type=Path, default=None, help="policy checkpoint (default: the bundled one)")
    p.add_argument("--robot", type=Path, default=None, help="robot description TOML (default: the bundled robot)")
    p.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    p.add_argument("--png", type=Path, default=None, help="plot (default: next to --json, else out/measure_mood_switch.png)")
    p.set_defaults(func=run_stage)
