"""The policy's inference in a process of its own: ``python -m teleop_rt.policy_process``.

DESIGN.md "Processes": sampling a chunk (torch, a few to tens of ms) must not share the control loop's interpreter
lock. This process loads the checkpoint (a missing or unreadable one: ``policy: error: ...`` on stdout and exit
code 2, before anything else), then listens on its Zenoh endpoint for :class:`~teleop_rt.policy_wire.ChunkRequest`
messages on ``<prefix>/request``, samples one chunk for the newest request (an older one not started yet is
dropped, counted in ``superseded``) on a worker thread, and puts it as a :class:`~teleop_rt.policy_wire.ChunkReply`
on ``<prefix>/chunk``. Every ``1 / STATUS_HZ`` s it puts its status (JSON, ``<prefix>/status``): the checkpoint's
chunking and action scale, its counters, the chunk time; the runtime's side (:mod:`teleop_rt.policy_link`) treats
the status as the heartbeat. A refused request (malformed, oversized, NaN / inf, wrong shape, a history the policy
refuses) is counted in ``rejected`` with its reason in ``last_error`` and answered with nothing.

It prints ``policy: ready`` when its session is up, stops on SIGTERM / SIGINT and gets SIGTERM when its parent dies
(:func:`drivers.testing.exit_with_parent`): no orphan.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.session import undeclare_all
from kinematics.support.samples import SampleRing, summarise
from teleop_rt.policy_wire import VERSION, ChunkReply, ChunkRequest, PolicyKeys, PolicyWireError

if TYPE_CHECKING:
    import zenoh

    from policy.flow.inference import ChunkPolicy

log = logging.getLogger(__name__)

READY_LINE = "policy: ready"
ERROR_PREFIX = "policy: error: "
STATUS_HZ = 5.0


class InferenceServer:
    """The newest request -> one chunk, on a worker thread; the counters of the status message."""

    def __init__(self, policy: ChunkPolicy, publish: Any, seed: int | None = 0) -> None:
        self.policy = policy
        self.publish = publish  # callable(bytes): puts one reply
        self.seed = seed
        self._wake = threading.Condition()
        self._todo: ChunkRequest | None = None
        self._stopped = False
        self._thread: threading.Thread | None = None
        self.counts = {"requests": 0, "rejected": 0, "superseded": 0, "chunks": 0, "failed": 0}
        self.last_error: str | None = None
        self.chunk_ns = SampleRing(1024)

    def start(self) -> InferenceServer:
        self._thread = threading.Thread(target=self._work, name="policy-infer", daemon=True)
        self._thread.start()
        return self

    def on_payload(self, raw: bytes) -> None:
        """One request's bytes (a Zenoh callback thread): checked, then handed to the worker; never waits on it."""
        self.counts["requests"] += 1
        try:
            req = ChunkRequest.decode(raw)
        except PolicyWireError as exc:
            self._reject(str(exc))
            return
        with self._wake:
            if self._todo is not None:
                self.counts["superseded"] += 1
            self._todo = req
            self._wake.notify()

    def _reject(self, reason: str) -> None:
        self.counts["rejected"] += 1
        if self.last_error is None:
            log.warning("policy process: request refused: %s", reason)
        self.last_error = reason

    def _work(self) -> None:
        from policy.flow.errors import InvalidObservationError

        n = 0
        while True:
            with self._wake:
                while self._todo is None and not self._stopped:
                    self._wake.wait()
                if self._stopped:
                    return
                req, self._todo = self._todo, None
            if req is None:
                continue
            seed = None if self.seed is None else self.seed + n
            n += 1
            try:
                chunk = self.policy.predict(req.mood, req.state, req.target, seed)
            except InvalidObservationError as exc:
                self._reject(str(exc))
                continue
            except Exception as exc:  # noqa: BLE001 - counted and reported; the runtime sees no chunk and holds
                self.counts["failed"] += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                log.error("policy process: chunk failed: %s", exc)
                continue
            ms = self.policy.last_chunk_ms or 0.0
            self.chunk_ns.add(int(ms * 1e6))
            try:
                self.publish(ChunkReply(req.mood, chunk.actions, req.request_id, req.stamp_ns, ms).encode())
                self.counts["chunks"] += 1
            except Exception as exc:  # noqa: BLE001 - a closing session
                self.last_error = f"put: {exc}"

    def stop(self) -> None:
        with self._wake:
            self._stopped = True
            self._wake.notify_all()
        if self._thread is not None:
            self._thread.join(5.0)

    def status(self) -> dict[str, Any]:
        cfg = self.policy.config
        out: dict[str, Any] = {
            "version": VERSION,
            "horizon": cfg.horizon,
            "n_action_steps": cfg.n_action_steps,
            "history": cfg.history,
            "action_std": [round(float(x), 6) for x in self.policy.policy.action_norm.std.tolist()],
            "sampler": self.policy.path,
            **self.counts,
            "last_error": self.last_error,
        }
        values = self.chunk_ns.values()
        if values.size:
            s = summarise(values / 1e6)
            out["chunk_ms"] = {"median_ms": round(s.median, 3), "p99_ms": round(s.p99, 3), "n": s.n}
        return out


def run(
    policy: ChunkPolicy,
    zconfig: zenoh.Config,
    keys: PolicyKeys | None = None,
    seed: int | None = 0,
    stop: threading.Event | None = None,
    ready: Any = None,
) -> None:
    """Serve until ``stop`` is set (the CLI sets it on SIGTERM / SIGINT)."""
    import zenoh

    from drivers.realtime import process_realtime

    keys = keys or PolicyKeys()
    stop = stop or threading.Event()
    session = zenoh.open(zconfig)
    entities: list[Any] = []
    server: InferenceServer | None = None
    try:
        chunk_pub = session.declare_publisher(keys.chunk, express=True, congestion_control=zenoh.CongestionControl.DROP)
        status_pub = session.declare_publisher(keys.status, congestion_control=zenoh.CongestionControl.DROP)
        entities += [chunk_pub, status_pub]
        server = InferenceServer(policy, chunk_pub.put, seed).start()
        srv = server

        def on_request(sample: zenoh.Sample) -> None:
            try:
                srv.on_payload(sample.payload.to_bytes())
            except Exception as exc:  # noqa: BLE001 - a callback that raises only ends up in zenoh's log
                log.error("policy process: request handling failed: %s", exc)

        entities.append(session.declare_subscriber(keys.request, on_request))
        if ready is not None:
            ready()
        while True:
            status = {**server.status(), "realtime": process_realtime()}
            status_pub.put(json.dumps(status, separators=(",", ":")))
            if stop.wait(1.0 / STATUS_HZ):
                break
    finally:
        if server is not None:
            server.stop()
        undeclare_all(entities)
        session.close()


def main(argv: Sequence[str] | None = None) -> int:
    from drivers.realtime import add_realtime_argument, apply_process_realtime
    from drivers.session import session_config
    from drivers.signals import stop_on_signals
    from drivers.testing import exit_with_parent

    exit_with_parent()
    p = argparse.ArgumentParser(
        prog="python -m teleop_rt.policy_process", description="the policy's inference in its own process (a child of the runtime)"
    )
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint the runtime connects to (repeatable)")
    p.add_argument("--checkpoint", type=Path, default=None, help="policy checkpoint (default: the bundled one)")
    p.add_argument("--prefix", default=PolicyKeys.prefix, help=f"key prefix (default {PolicyKeys.prefix})")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--seed", type=int, default=0, help="noise seed of the first chunk (+1 a chunk); -1: random")
    p.add_argument("--log-level", default="WARNING")
    add_realtime_argument(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        keys = PolicyKeys(args.prefix)
        zconfig = session_config(listen=args.listen)
        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}")
    except ValueError as exc:
        p.error(str(exc))
    apply_process_realtime(args.realtime)  # before any thread starts: they inherit it
    from policy.flow.bundle import bundled_checkpoint
    from policy.flow.errors import PolicyError
    from policy.flow.inference import ChunkPolicy

    try:
        checkpoint = args.checkpoint if args.checkpoint is not None else bundled_checkpoint()
        policy = ChunkPolicy.load(checkpoint, threads=args.threads)
    except (PolicyError, OSError, RuntimeError, KeyError, ValueError) as exc:  # CheckpointError; torch's load errors
        print(f"{ERROR_PREFIX}{type(exc).__name__}: {exc}", flush=True)
        return 2
    stop = threading.Event()
    stop_on_signals(stop)  # not stop.set in the handler: it can deadlock on the event's own lock (drivers/signals.py)
    run(policy, zconfig, keys, None if args.seed < 0 else args.seed, stop, ready=lambda: print(READY_LINE, flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
