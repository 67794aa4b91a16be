"""``teleop-rt dataset info | validate | repair | import-unity | replay | synthetic``.

Registered by ``teleop_rt/cli.py`` with ``register(sub)`` on its subparsers.
Each handler returns the exit code: 0 ok, 1 the dataset has problems /
the replay failed, 2 bad input (unknown file, refused import).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from kinematics.support.cli_args import float_in, int_in, seed
from teleop_rt.progress import add_quiet_flag, progress_of


def _cmd_info(args: argparse.Namespace) -> int:
    from policy.dataset.lerobot import DatasetError, LeRobotReader

    try:
        reader = LeRobotReader(args.root)
    except DatasetError as exc:
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2
    info = reader.info
    if args.json:
        print(json.dumps({"info": {k: v for k, v in info.items() if k != "features"}, "episodes": reader.episodes}, indent=2, default=str))
        return 0
    print(f"{args.root}: LeRobot {info.get('codebase_version')}, robot {info.get('robot_type')}, {info.get('fps')} fps")
    print(f"  {info.get('total_episodes')} episode(s), {info.get('total_frames')} frame(s), {info.get('total_tasks')} task(s)")
    print(f"  features: {', '.join(k for k in info.get('features', {}))}")
    for e in reader.episodes:
        flags = " recovered" if e.get("teleop/recovered") else ""
        dropped = f", {e['teleop/rows_dropped']} dropped" if e.get("teleop/rows_dropped") else ""
        dropped += f", {e['teleop/rows_repeated']} repeated" if e.get("teleop/rows_repeated") else ""
        print(
            f"  episode {e['episode_index']:4d}: {', '.join(e['tasks'])}, {e['length']} rows ({e['length'] / info['fps']:.1f} s), {e.get('teleop/source', '?')}{flags}{dropped}"
        )
    return 0


def _cmd_validate(args: argparse.Namespace) -> int:
    from policy.dataset.lerobot import validate

    problems = validate(args.root)
    if problems:
        print(f"{args.root}: {len(problems)} problem(s):")
        for p in problems:
            print(f"  {p}")
        return 1
    print(f"{args.root}: valid LeRobot v3.0 dataset")
    return 0


def _cmd_repair(args: argparse.Namespace) -> int:
    from kinematics.description import load_description
    from policy.dataset import build_features
    from policy.dataset.lerobot import DatasetError
    from policy.dataset.repair import repair

    if not args.root.is_dir():
        print(f"teleop-rt: error: {args.root}: no such folder", file=sys.stderr)
        return 2
    try:
        messages = repair(args.root, build_features(load_description(args.robot).joint_names))
    except DatasetError as exc:  # DatasetLockedError too: a recorder writes it now
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2
    for m in messages:
        print(f"  {m}")
    print(f"{args.root}: {'repaired' if messages else 'nothing to repair'}")
    return 0


def _cmd_import_unity(args: argparse.Namespace) -> int:
    from kinematics.description import load_description
    from policy.dataset.lerobot import DatasetError
    from teleop_rt.recording.unity_import import UnityImportError, import_unity

    for p in args.files:
        if not p.exists():
            print(f"teleop-rt: error: {p}: no such file", file=sys.stderr)
            return 2
    try:
        with progress_of(args, "import-unity", "frame") as progress:
            report = import_unity(
                args.files,
                args.out,
                load_description(args.robot),
                mood=args.mood,
                split_on_label=not args.no_split,
                skip_bad=args.skip_bad,
                progress=progress,
            )
    except (UnityImportError, ValueError, DatasetError) as exc:  # DatasetLockedError: a recorder writes it now
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(report.lines()))
    return 0


def _cmd_synthetic(args: argparse.Namespace) -> int:
    from policy.dataset.lerobot import DatasetError
    from policy.flow.synthetic_demo import generate

    try:
        with progress_of(args, "synthetic demo", "episode") as progress:
            metas = generate(args.root, episodes_per_mood=args.episodes_per_mood, seconds=args.seconds, seed=args.seed, progress=progress)
    except (DatasetError, ValueError) as exc:  # DatasetLockedError: a recorder writes it now
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2
    print(f"{args.root}: wrote {len(metas)} synthetic episode(s), {sum(m.length for m in metas)} frames")
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from kinematics.description import load_description
    from kinematics.robot_interface import BackendError
    from policy.dataset.lerobot import DatasetError
    from teleop_rt.recording.replay import replay_lockstep, replay_realtime

    description = load_description(args.robot)
    try:
        if args.backend == "zenoh":
            from teleop_rt.runtime import RuntimeConfig, build_backend

            backend = build_backend(description, RuntimeConfig(backend="zenoh"))
            backend.connect()
            try:
                with progress_of(args, "replay", "tick") as progress:
                    loop = replay_realtime(args.root, args.episode, description, backend, progress=progress)
            finally:
                backend.disconnect()
            print(
                f"replayed episode {args.episode} over Zenoh: {loop.counters.ticks} ticks, {loop.counters.engagements} engagement(s), "
                f"{loop.supervisor.faults} fault(s), {loop.counters.ik_failures} IK holds"
            )
            return 0
        if args.realtime:
            from dataclasses import replace

            from sim_backend import SimBackend, SimConfig

            with (
                SimBackend(description, replace(SimConfig(realtime=True), stream_cameras=())) as backend,
                progress_of(args, "replay", "tick") as progress,
            ):
                loop = replay_realtime(args.root, args.episode, description, backend, progress=progress)
            print(f"replayed episode {args.episode} in real time: {loop.counters.ticks} ticks, {loop.counters.ik_failures} IK holds")
            return 0
        with progress_of(args, "replay", "tick") as progress:
            result = replay_lockstep(args.root, args.episode, description, progress=progress)
    except (DatasetError, BackendError) as exc:
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"replayed episode {args.episode} on the stand-in (lock-step): {result.frames} frames, {result.ticks} ticks, "
        f"head tracking error median {result.head_error_median_deg:.2f} deg, {result.ik_failures} IK holds"
    )
    return 0


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add ``dataset`` and its subcommands to the ``teleop-rt`` parser."""
    dataset = subparsers.add_parser(
        "dataset", help="demonstration datasets (LeRobot v3.0): info, validate, repair, import-unity, replay, synthetic"
    )
    sub = dataset.add_subparsers(dest="dataset_command", required=True)

    info = sub.add_parser("info", help="totals and episodes of a dataset")
    info.add_argument("root", type=Path)
    info.add_argument("--json", action="store_true", help="machine-readable output")
    info.set_defaults(func=_cmd_info)

    val = sub.add_parser("validate", help="check the LeRobot v3.0 layout, indices, checksums; exit 1 on problems")
    val.add_argument("root", type=Path)
    val.set_defaults(func=_cmd_validate)

    rep_ = sub.add_parser("repair", help="do what the recorder's next start would: recover journals, remove temp and orphan files")
    rep_.add_argument("root", type=Path)
    rep_.add_argument(
        "--robot",
        type=Path,
        default=None,
        help="robot description TOML, for a folder without meta/info.json yet (default: the bundled robot)",
    )
    rep_.set_defaults(func=_cmd_repair)

    imp = sub.add_parser("import-unity", help="import the authors' JSON-lines recordings (Unity frames) as episodes")
    imp.add_argument("files", type=Path, nargs="+")
    imp.add_argument("--out", type=Path, required=True, help="dataset folder (created or appended to)")
    imp.add_argument("--mood", default=None, help="label for frames without ActionName")
    imp.add_argument("--no-split", action="store_true", help="one episode per file instead of one per run of the same ActionName")
    imp.add_argument("--skip-bad", action="store_true", help="drop bad lines (counted) instead of refusing the file")
    imp.add_argument("--robot", type=Path, default=None, help="robot description TOML (default: the bundled robot)")
    add_quiet_flag(imp)
    imp.set_defaults(func=_cmd_import_unity)

    rep = sub.add_parser("replay", help="play an episode's actions through the control loop on the stand-in")
    rep.add_argument("root", type=Path)
    rep.add_argument("--episode", type=int, default=0)
    rep.add_argument("--realtime", action="store_true", help="run the stand-in in real time instead of lock-step")
    rep.add_argument(
        "--backend",
        choices=["sim", "zenoh"],
        default="sim",
        help="sim: the in-process stand-in; zenoh: whatever drivers are up (real time)",
    )
    rep.add_argument("--robot", type=Path, default=None, help="robot description TOML (default: the bundled robot)")
    add_quiet_flag(rep)
    rep.set_defaults(func=_cmd_replay)

    syn = sub.add_parser(
        "synthetic", help="write SYNTHETIC demonstrations of the seven moods (policy.flow.synthetic_demo) with a progress bar"
    )
    syn.add_argument("root", type=Path, help="dataset folder (created or appended to)")
    syn.add_argument(
        "--episodes-per-mood", type=int_in(1, 1000, "a number of episodes"), default=1, help="episodes of each mood (default 1)"
    )
    syn.add_argument(
        "--seconds", type=float_in(0.1, 3600.0, "a number of seconds"), default=60.0, help="length of each episode (default 60)"
    )
    syn.add_argument("--seed", type=seed, default=0, help="seed of the mouse's paths and the demonstrator's noise")
    add_quiet_flag(syn)
    syn.set_defaults(func=_cmd_synthetic)
    return dataset
