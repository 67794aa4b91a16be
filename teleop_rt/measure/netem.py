"""``teleop-rt netem``: a loopback TCP proxy that degrades a link (delay, jitter, stalls, bursts).

(About 500 lines on purpose: one tool, its impairment model, scheduler, proxy and flags together, so the
model described here, the code and the flags that set it cannot drift apart.)

Both links of the project are TCP (the operator WebSocket and the Zenoh
``tcp/`` endpoints), so one proxy serves both: put it between the two ends
(``--listen P`` in front, ``--target Q`` behind) and point the client at P::

    teleop-rt netem --listen 20001 --target 20000 --delay-ms 40 --jitter-ms 10 --loss 0.01 --duration 60

Model, per direction and per chunk (one ``read()`` of the stream, usually one
message for the small messages of these links):

- **delay**: each chunk is released ``delay + jitter`` after it arrived, with
  jitter drawn from a normal (``sigma = jitter_ms``) or a uniform
  (``[-jitter_ms, +jitter_ms]``) distribution, clipped at 0 added delay.
- **order**: a chunk is never released before the one ahead of it
  (``release = max(release, previous release)``). A TCP stream has no
  reordering visible to the application; jitter that would reorder shows up
  as head-of-line blocking instead, as on a real TCP link.
- **loss**: TCP cannot lose bytes. A lost segment is retransmitted after a
  retransmission timeout (RTO), and everything behind it waits
  (head-of-line blocking). So "loss p" here is: with probability ``p`` a
  chunk is held for an extra ``rto_ms`` (default 200 ms, Linux's minimum
  RTO), and the chunks behind it wait with it. The bytes all arrive, late.
- **bursts**: a Gilbert-Elliott two-state chain stepped once per chunk: from
  *good* to *bad* with probability ``burst_enter``, back with
  ``burst_exit``; in the bad state the stall probability is ``burst_loss``
  and ``burst_delay_ms`` is added (a Wi-Fi fade).

Everything is on loopback only (both the listen and the target address;
anything else is refused), and bounded in time: the proxy closes its
listener and every connection after ``duration_s``. The random draws come
from one seeded generator per direction of each connection, so a run is
reproducible given the same chunking.
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import logging
import math
import random
import socket
import sys
import threading
from dataclasses import dataclass, field
from typing import Any, Literal, Self

from kinematics.support.cli_args import float_in, int_in

log = logging.getLogger(__name__)

MAX_DURATION_S = 24 * 3600.0
CHUNK_BYTES = 65536


class NetemError(ValueError):
    """A refused configuration (non-loopback address, out-of-range parameter)."""


def require_loopback(host: str) -> str:
    """``host`` if it names a loopback address (``localhost``, 127.0.0.0/8, ``::1``).

    Raises:
        NetemError: any other address (the proxy must not degrade or expose a real network).
    """
    if host == "localhost":
        return host
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        raise NetemError(f"netem works on loopback only: {host!r} is not a loopback IP address (use 127.0.0.1)") from None
    if not addr.is_loopback:
        raise NetemError(f"netem works on loopback only: refusing {host} (use 127.0.0.1)")
    return host


@dataclass(frozen=True)
class LinkImpairment:
    """What one direction of the link suffers (times in ms, probabilities per chunk)."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    jitter: Literal["normal", "uniform"] = "normal"
    loss: float = 0.0  # probability that a chunk stalls for rto_ms (TCP: a retransmission)
    rto_ms: float = 200.0
    burst_enter: float = 0.0  # Gilbert-Elliott: P(good -> bad) per chunk
    burst_exit: float = 0.5  # P(bad -> good) per chunk
    burst_loss: float = 0.0  # stall probability in the bad state
    burst_delay_ms: float = 0.0  # extra delay in the bad state

    def __post_init__(self) -> None:
        for name in ("delay_ms", "jitter_ms", "rto_ms", "burst_delay_ms"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 60_000.0):
                raise NetemError(f"{name} must be in [0, 60000] ms, got {v!r}")
        for name in ("loss", "burst_enter", "burst_exit", "burst_loss"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise NetemError(f"{name} must be a probability in [0, 1], got {v!r}")
        if self.jitter not in ("normal", "uniform"):
            raise NetemError(f"jitter must be 'normal' or 'uniform', got {self.jitter!r}")

    def describe(self) -> str:
        """Short human-readable form, e.g. ``delay 40 ms, jitter 10 ms normal, loss 0.01 (RTO 200 ms)``."""
        if self.is_clean:
            return "clean"
        parts = [f"delay {self.delay_ms:g} ms"]
        if self.jitter_ms:
            parts.append(f"jitter {self.jitter_ms:g} ms {self.jitter}")
        if self.loss:
            parts.append(f"loss {self.loss:g} (stall {self.rto_ms:g} ms)")
        if self.burst_enter:
            parts.append(f"bursts enter {self.burst_enter:g} exit {self.burst_exit:g} loss {self.burst_loss:g} +{self.burst_delay_ms:g} ms")
        return ", ".join(parts)

    @property
    def is_clean(self) -> bool:
        """No impairment at all: chunks pass straight through."""
        return (
            self.delay_ms == 0
            and self.jitter_ms == 0
            and self.loss == 0
            and (self.burst_enter == 0 or (self.burst_loss == 0 and self.burst_delay_ms == 0))
        )


@dataclass(frozen=True)
class NetemConfig:
    """One proxy: where it listens, where it forwards, what each direction suffers, for how long."""

    listen_port: int
    target_port: int
    upstream: LinkImpairment = field(default_factory=LinkImpairment)  # client -> target
    downstream: LinkImpairment = field(default_factory=LinkImpairment)  # target -> client
    duration_s: float = 60.0
    listen_host: str = "127.0.0.1"
    target_host: str = "127.0.0.1"
    seed: int = 0

    def __post_init__(self) -> None:
        require_loopback(self.listen_host)
        require_loopback(self.target_host)
        for name in ("listen_port", "target_port"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 65535:
                raise NetemError(f"{name} must be a port in [0, 65535], got {v!r}")
        if self.target_port == 0:
            raise NetemError("target_port must be a real port, not 0")
        if not (math.isfinite(self.duration_s) and 0 < self.duration_s <= MAX_DURATION_S):
            raise NetemError(f"duration_s must be in (0, {MAX_DURATION_S:g}] s, got {self.duration_s!r}")


class ChunkScheduler:
    """The impairment model of one direction: arrival time in, release time out (seconds, any clock).

    Pure and seeded: tests feed it synthetic arrival times.
    """

    def __init__(self, link: LinkImpairment, rng: random.Random) -> None:
        self.link = link
        self.rng = rng
        self.bad = False
        self._last_release = -math.inf
        self.chunks = 0
        self.stalls = 0
        self.bad_chunks = 0
        self.bursts = 0

    def release_time(self, arrival_s: float) -> float:
        """When the chunk that arrived at ``arrival_s`` may be forwarded (never before the previous one)."""
        link, rng = self.link, self.rng
        self.chunks += 1
        if link.burst_enter > 0:  # Gilbert-Elliott: one step per chunk
            if self.bad:
                self.bad = rng.random() >= link.burst_exit
            else:
                self.bad = rng.random() < link.burst_enter
                self.bursts += self.bad
        delay_ms = link.delay_ms
        if link.jitter_ms > 0:
            if link.jitter == "normal":
                delay_ms += rng.gauss(0.0, link.jitter_ms)
            else:
                delay_ms += rng.uniform(-link.jitter_ms, link.jitter_ms)
        delay_ms = max(0.0, delay_ms)
        p_stall = link.loss
        if self.bad:
            self.bad_chunks += 1
            delay_ms += link.burst_delay_ms
            p_stall = max(p_stall, link.burst_loss)
        if p_stall > 0 and rng.random() < p_stall:
            self.stalls += 1
            delay_ms += link.rto_ms
        release = max(arrival_s + delay_ms / 1e3, self._last_release)
        self._last_release = release
        return release


@dataclass
class DirectionStats:
    """Counters of one direction, over all connections."""

    chunks: int = 0
    bytes: int = 0
    stalls: int = 0
    bursts: int = 0
    bad_chunks: int = 0

    def line(self) -> str:
        return f"{self.chunks} chunks, {self.bytes} B, {self.stalls} stalls, {self.bursts} bursts ({self.bad_chunks} chunks in bad state)"


class NetemProxy:
    """The proxy, on its own asyncio loop in a background thread: ``start()`` returns the listening port."""

    def __init__(self, config: NetemConfig) -> None:
        self.config = config
        self.upstream = DirectionStats()
        self.downstream = DirectionStats()
        self.connections = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._done = threading.Event()
        self._stop: asyncio.Event | None = None
        self._port: int | None = None
        self._error: BaseException | None = None
        self._conn_seq = 0

    @property
    def port(self) -> int:
        """The listening port (known once started)."""
        if self._port is None:
            raise RuntimeError("the proxy is not started")
        return self._port

    @property
    def finished(self) -> bool:
        """True once the proxy has closed (duration reached or stopped)."""
        return self._done.is_set()

    def start(self, timeout_s: float = 5.0) -> int:
        """Start listening in a background thread; returns the port.

        Raises:
            OSError: the listen port is taken (re-raised from the proxy's thread).
        """
        if self._thread is not None:  # started already
            return self.port
        self._thread = threading.Thread(target=self._thread_main, name="netem", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError("netem proxy did not start")
        if self._error is not None:
            raise self._error
        return self.port

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close the listener and every connection (bounded join)."""
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not self._done.is_set():
            try:
                loop.call_soon_threadsafe(stop.set)
            except RuntimeError:  # the loop closed already
                pass
        if self._thread is not None:
            self._thread.join(timeout_s)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the proxy closes; True when it did."""
        return self._done.wait(timeout_s)

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def summary(self) -> str:
        """Counters, one line."""
        return f"netem: {self.connections} connection(s); upstream {self.upstream.line()}; downstream {self.downstream.line()}"

    # -- the asyncio side -------------------------------------------------------------------------

    def _thread_main(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # noqa: BLE001 - surfaced by start()
            self._error = exc
            self._ready.set()
        finally:
            self._done.set()

    async def _main(self) -> None:
        cfg = self.config
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        tasks: set[asyncio.Task[None]] = set()

        async def on_client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            task = asyncio.current_task()
            if task is not None:
                tasks.add(task)
            try:
                await self._serve(reader, writer)
            except asyncio.CancelledError:
                # stop() cancels open connections; ending quietly here keeps asyncio's stream
                # callback from logging the cancellation as an error (Python 3.11).
                pass
            finally:
                if task is not None:
                    tasks.discard(task)

        server = await asyncio.start_server(on_client, cfg.listen_host, cfg.listen_port)
        self._port = int(server.sockets[0].getsockname()[1])
        self._ready.set()
        try:
            try:
                await asyncio.wait_for(self._stop.wait(), timeout=cfg.duration_s)
            except TimeoutError:
                log.info("netem: duration of %g s reached; closing", cfg.duration_s)
        finally:
            server.close()
            for t in list(tasks):
                t.cancel()
            if tasks:
                await asyncio.gather(*tasks, return_exceptions=True)
            await server.wait_closed()

    async def _serve(self, client_r: asyncio.StreamReader, client_w: asyncio.StreamWriter) -> None:
        cfg = self.config
        self.connections += 1
        self._conn_seq += 1
        _nodelay(client_w)
        try:
            target_r, target_w = await asyncio.open_connection(cfg.target_host, cfg.target_port)
        except OSError as exc:
            log.warning("netem: cannot reach the target 127.0.0.1:%d: %s", cfg.target_port, exc)
            client_w.close()
            return
        _nodelay(target_w)
        seed = (cfg.seed * 1_000_003 + self._conn_seq) & 0xFFFFFFFF
        up = ChunkScheduler(cfg.upstream, random.Random(seed * 2))
        down = ChunkScheduler(cfg.downstream, random.Random(seed * 2 + 1))
        pipes = [
            asyncio.ensure_future(self._pipe(client_r, target_w, up, self.upstream)),
            asyncio.ensure_future(self._pipe(target_r, client_w, down, self.downstream)),
        ]
        try:
            await asyncio.wait(pipes, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for p in pipes:
                p.cancel()
            await asyncio.gather(*pipes, return_exceptions=True)
            for w in (client_w, target_w):
                w.close()
            for w in (client_w, target_w):
                try:
                    await asyncio.wait_for(w.wait_closed(), 1.0)
                except (TimeoutError, OSError, asyncio.CancelledError):
                    pass

    async def _pipe(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, sched: ChunkScheduler, stats: DirectionStats) -> None:
        """Read chunks, stamp their release time, forward them in order when due."""
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[tuple[float, bytes] | None] = asyncio.Queue()

        async def forward() -> None:
            while True:
                item = await queue.get()
                if item is None:
                    break
                release, data = item
                wait = release - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                writer.write(data)
                await writer.drain()
            if writer.can_write_eof():
                writer.write_eof()

        fwd = asyncio.ensure_future(forward())
        try:
            while True:
                data = await reader.read(CHUNK_BYTES)
                if not data:
                    break
                before = (sched.stalls, sched.bursts, sched.bad_chunks)
                release = sched.release_time(loop.time())
                stats.chunks += 1
                stats.bytes += len(data)
                stats.stalls += sched.stalls - before[0]
                stats.bursts += sched.bursts - before[1]
                stats.bad_chunks += sched.bad_chunks - before[2]
                queue.put_nowait((release, data))
                if fwd.done():
                    break
            queue.put_nowait(None)
            await fwd
        except (ConnectionError, OSError):
            pass
        finally:
            fwd.cancel()
            await asyncio.gather(fwd, return_exceptions=True)


def _nodelay(writer: asyncio.StreamWriter) -> None:
    sock = writer.get_extra_info("socket")
    if sock is not None:
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass


# -- CLI -------------------------------------------------------------------------------------------


def add_impairment_flags(p: argparse.ArgumentParser) -> None:
    """The impairment flags (shared by ``netem`` and ``measure all --netem``)."""
    ms = float_in(0.0, 60_000.0, "milliseconds")
    prob = float_in(0.0, 1.0, "a probability")
    p.add_argument("--delay-ms", type=ms, default=0.0, help="added one-way delay per direction [ms] (default 0)")
    p.add_argument(
        "--jitter-ms", type=ms, default=0.0, help="jitter of that delay [ms]: sigma (normal) or half-width (uniform) (default 0)"
    )
    p.add_argument("--jitter-dist", choices=["normal", "uniform"], default="normal", help="jitter distribution (default normal)")
    p.add_argument(
        "--loss",
        type=prob,
        default=0.0,
        help="per-chunk stall probability: TCP retransmits, so a 'loss' holds the chunk --rto-ms (default 0)",
    )
    p.add_argument(
        "--rto-ms",
        type=ms,
        default=200.0,
        help="stall of a 'lost' chunk, the retransmission timeout [ms] (default 200, Linux's minimum RTO)",
    )
    p.add_argument(
        "--burst-enter",
        type=prob,
        default=0.0,
        help="Gilbert-Elliott: per-chunk probability of entering a bad period (default 0: no bursts)",
    )
    p.add_argument("--burst-exit", type=prob, default=0.5, help="per-chunk probability of leaving it (default 0.5)")
    p.add_argument("--burst-loss", type=prob, default=0.3, help="stall probability in a bad period (default 0.3)")
    p.add_argument("--burst-delay-ms", type=ms, default=0.0, help="extra delay in a bad period [ms] (default 0)")
    p.add_argument(
        "--direction",
        choices=["both", "upstream", "downstream"],
        default="both",
        help="which way is impaired: upstream = client -> target (default both)",
    )


def impairments_from_args(args: argparse.Namespace) -> tuple[LinkImpairment, LinkImpairment]:
    """(upstream, downstream) from the flags of :func:`add_impairment_flags`."""
    link = LinkImpairment(
        delay_ms=args.delay_ms,
        jitter_ms=args.jitter_ms,
        jitter=args.jitter_dist,
        loss=args.loss,
        rto_ms=args.rto_ms,
        burst_enter=args.burst_enter,
        burst_exit=args.burst_exit,
        burst_loss=args.burst_loss,
        burst_delay_ms=args.burst_delay_ms,
    )
    clean = LinkImpairment()
    return (link if args.direction in ("both", "upstream") else clean, link if args.direction in ("both", "downstream") else clean)


def _cmd_netem(args: argparse.Namespace) -> int:
    try:
        up, down = impairments_from_args(args)
        config = NetemConfig(
            listen_port=args.listen,
            target_port=args.target,
            upstream=up,
            downstream=down,
            duration_s=args.duration,
            listen_host=args.host,
            target_host=args.target_host,
            seed=args.seed,
        )
    except NetemError as exc:
        print(f"teleop-rt: error: {exc}", file=sys.stderr)
        return 2
    proxy = NetemProxy(config)
    try:
        port = proxy.start()
    except OSError as exc:
        print(f"teleop-rt: error: cannot listen on {args.host}:{args.listen}: {exc}", file=sys.stderr)
        return 1
    print(
        f"teleop-rt netem: {args.host}:{port} -> {args.target_host}:{args.target} for {args.duration:g} s "
        f"(delay {args.delay_ms:g} ms, jitter {args.jitter_ms:g} ms {args.jitter_dist}, loss {args.loss:g}, direction {args.direction}); Ctrl-C stops",
        flush=True,
    )
    try:
        proxy.wait()
    except KeyboardInterrupt:
        proxy.stop()
    print(proxy.summary(), flush=True)
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``netem`` to the ``teleop-rt`` subcommands."""
    p = subparsers.add_parser("netem", help="a loopback TCP proxy adding delay, jitter, stalls (TCP 'loss') and bursts, for a bounded time")
    p.add_argument("--listen", type=int_in(1, 65535, "a port number"), required=True, help="port to listen on (127.0.0.1)")
    p.add_argument("--target", type=int_in(1, 65535, "a port number"), required=True, help="port to forward to (127.0.0.1)")
    p.add_argument("--host", default="127.0.0.1", help="listen address: loopback only (default 127.0.0.1)")
    p.add_argument("--target-host", default="127.0.0.1", help="target address: loopback only (default 127.0.0.1)")
    p.add_argument(
        "--duration", type=float_in(0.001, MAX_DURATION_S, "seconds"), default=60.0, help="close after this many seconds (default 60)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the random draws")
    add_impairment_flags(p)
    p.set_defaults(func=_cmd_netem)
    return p


__all__ = [
    "ChunkScheduler",
    "LinkImpairment",
    "NetemConfig",
    "NetemError",
    "NetemProxy",
    "add_impairment_flags",
    "impairments_from_args",
    "register",
    "require_loopback",
]
