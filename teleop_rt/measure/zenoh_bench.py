"""The engine of ``teleop-rt measure zenoh``: command -> state round trip over Zenoh on loopback, beside a raw zenoh ping-pong.

(:mod:`teleop_rt.measure.zenoh_stage` turns its result into the stage's report and holds the CLI.)

Ours: the runtime's :class:`~drivers.backend.ZenohBackend` sends one tick's
command (one ``Float64MultiArray`` per joint group, velocity feed-forward
on: 5 messages, 80-156 bytes each) to the stand-in driver process
(``python -m drivers sim``, real-time physics running); the figure is the
time from the start of ``send_command`` to the arrival of the first
``JointState`` (20 joints, ~520 bytes) whose attachment acknowledges that
command's sequence number. It includes CDR encoding on both sides, the
driver's validation and limit checks, and the hand-over to the physics.

Floor (same run): a raw zenoh ping-pong between this process and a plain
echo process (no project code, no CDR) with the same payload sizes: a
command-sized ping, a state-sized pong.

The loop-side calls per tick (``health``, ``send_command``, ``command_ack``),
back to back and paced like the loop, beside the pre-#13 implementation in
the same run: :mod:`teleop_rt.measure.backend_calls`.

Also: what ``send_command`` costs the loop, CDR encode/decode of the real
messages, the driver's idle state rate (inter-arrival times), and the
driver's clock offset against the runtime's (NTP-style exchanges on its
``<ns>/drivers/<name>/clock`` queryable, :mod:`drivers.clock_sync`): on one
machine it must contain 0.

Impaired link: with ``proxy`` (a callable ``driver port -> context manager
yielding the port to connect to``, e.g. the netem proxy of
:func:`teleop_rt.measure.zenoh_stage.netem_port_proxy`), the same driver
process is measured a second time by a second backend that connects
through that port only; the clean and the impaired round trips come from
the same run.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from drivers.clock_sync import ClockOffset, ClockSyncEstimator, clock_exchanges, same_machine_offset_ns
from drivers.protocol import decode_joint_state, encode_command, encode_joint_state
from drivers.testing import DriverProcess, free_port
from drivers.wire_commands import CommandEncoder
from teleop_rt.measure.backend_calls import BackendCallsResult

PING_KEY = "bench/ping"
PONG_KEY = "bench/pong"


#: ``driver port -> context manager yielding the port the runtime side connects to`` (a proxy in between).
PortProxy = Callable[[int], AbstractContextManager[int]]


@dataclass(frozen=True)
class ZenohBenchConfig:
    samples: int = 2000
    warmup: int = 200
    port: int = 0  # 0: a free port
    spacing_s: float = 0.002  # between round trips (the loop's own rate would be 8.3 ms)
    idle_s: float = 1.0  # window for the idle state rate
    clock_exchanges: int = 32  # NTP-style exchanges with the driver's clock queryable, per link
    impaired_samples: int = 200  # round trips through the proxy (each is at least the added delay)
    impaired_warmup: int = 10
    impaired_ack_timeout_s: float = 5.0  # a stalled chunk (netem "loss") holds a round trip for its RTO
    secured: bool = False  # also through a router: plain tcp, then TLS + user/password + the ACL of secure-router.json5
    secured_samples: int = 1000  # round trips per router run
    # the loop-side backend calls per tick, new beside the pre-#13 implementation (teleop_rt/measure/backend_calls.py);
    # ticks per implementation, back to back and paced (0: not measured)
    call_ticks: int = 2000
    paced_call_ticks: int = 500
    # The control loop's interpreter switch interval (teleop_rt.loop.LoopConfig.gil_switch_interval_s, 0.2 ms) in
    # this process while it measures, as the loop's process runs with it; False: Python's own (5 ms by default).
    loop_switch_interval: bool = True

    def __post_init__(self) -> None:
        for name in ("samples", "impaired_samples", "clock_exchanges", "secured_samples"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        for name in ("warmup", "impaired_warmup", "port", "call_ticks", "paced_call_ticks"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{name} must be an int >= 0, got {v!r}")
        if not (self.spacing_s >= 0 and self.idle_s > 0 and self.impaired_ack_timeout_s > 0):
            raise ValueError("spacing_s must be >= 0, idle_s and impaired_ack_timeout_s > 0")


@dataclass
class ZenohBenchResult:
    """Raw samples [us] (or [Hz]); the CLI glue turns them into a StageReport."""

    rtt_us: np.ndarray
    raw_rtt_us: np.ndarray
    send_us: np.ndarray
    encode_us: np.ndarray
    decode_us: np.ndarray
    state_interval_us: np.ndarray
    command_bytes: int
    state_bytes: int
    lost: int
    raw_lost: int
    clock: ClockOffset | None = None  # the sim driver's clock against the runtime's, direct link
    clock_rtt_us: np.ndarray | None = None  # delay of every clock exchange (server hold excluded)
    clock_lost: int = 0
    clock_same_machine_ns: int | None = None  # what the offset must be on this machine (drivers.clock_sync.same_machine_offset_ns)
    impaired_clock_same_machine_ns: int | None = None
    impaired_rtt_us: np.ndarray | None = None  # the same round trip through the proxy (None: no proxy)
    impaired_lost: int = 0
    impaired_clock: ClockOffset | None = None
    impaired_clock_rtt_us: np.ndarray | None = None
    impaired_clock_lost: int = 0
    routed_rtt_us: np.ndarray | None = None  # through a plain tcp router (the hop alone; None: not measured)
    secured_rtt_us: np.ndarray | None = None  # through the secured router: TLS + user/password + ACL
    routed_lost: int = 0
    secured_lost: int = 0
    prefix_encode_us: np.ndarray | None = None  # the 5 group commands by drivers/wire_commands.py (what the runtime sends)
    switch_interval_s: float = 0.005  # the interpreter switch interval this process measured with (sys.getswitchinterval)
    loop_switch_interval: bool = False  # ... and it was the control loop's (LoopConfig.gil_switch_interval_s)
    backend_calls: BackendCallsResult | None = None  # health / send_command / command_ack per tick, new and old
    # the raw ping-pong with both callbacks on Zenoh's receiving threads (Callback(indirect=False)), as ours run
    raw_direct_rtt_us: np.ndarray | None = None
    raw_direct_lost: int = 0


def _echo_main(port: int, pong_size: int, direct: bool = False) -> None:
    """The floor's echo peer: every ping is answered by a pong of ``pong_size`` bytes (plain zenoh).

    ``direct``: the ping's callback runs on the Zenoh thread that received it (``Callback(indirect=False)``, as the
    driver's command handlers do); else on a Python thread of the subscriber's own (zenoh-python's default).
    """
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    s = zenoh.open(conf)
    pong = s.declare_publisher(PONG_KEY, express=True)
    body = bytes(pong_size)

    def on_ping(sample: zenoh.Sample) -> None:
        pong.put(body, attachment=sample.attachment)

    sub = s.declare_subscriber(PING_KEY, zenoh.handlers.Callback(on_ping, indirect=not direct))
    print("driver echo: ready", flush=True)
    try:
        sys.stdin.read()  # until the parent closes our stdin or kills us
    finally:
        sub.undeclare()
        s.close()


def _router_main(config_path: str, listen: str, extra_json: str) -> None:
    """A router process for the routed runs: ``config_path`` with ``listen`` and ``extra`` settings, until stdin closes."""
    from drivers.session import session_config

    s = zenoh.open(session_config(config_path, mode="router", listen=[listen], extra=json.loads(extra_json)))
    print("driver router: ready", flush=True)
    try:
        sys.stdin.read()
    finally:
        s.close()


def _routed_round_trips(d: Any, config: ZenohBenchConfig, secure: bool) -> tuple[list[float], int]:
    """The round trip with router, driver and runtime in three processes; ``secure``: TLS + user/password + ACL."""
    import tempfile
    from pathlib import Path

    from drivers.backend import ZenohBackend, ZenohBackendConfig
    from drivers.session import CONFIG_DIR
    from drivers.testing import make_test_certs

    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        port = free_port()
        if secure:
            make_test_certs(t)
            (t / "users.txt").write_text("runtime:rt-bench\ndriver:drv-bench\n")
            endpoint, router_cfg = f"tls/localhost:{port}", CONFIG_DIR / "secure-router.json5"
            extra: dict[str, Any] = {
                "transport/link/tls/listen_private_key": str(t / "router.key"),
                "transport/link/tls/listen_certificate": str(t / "router.pem"),
                "transport/auth/usrpwd/dictionary_file": str(t / "users.txt"),
            }
            tls = {"link": {"tls": {"root_ca_certificate": str(t / "ca.pem")}}}
            drv_transport = {**tls, "auth": {"usrpwd": {"user": "driver", "password": "drv-bench"}}}
            rt_extra: dict[str, Any] = {
                "transport/link/tls/root_ca_certificate": str(t / "ca.pem"),
                "transport/auth/usrpwd/user": "runtime",
                "transport/auth/usrpwd/password": "rt-bench",
            }
            rt_config = str(CONFIG_DIR / "secure-client.json5")
        else:
            endpoint, router_cfg, extra, drv_transport = f"tcp/127.0.0.1:{port}", CONFIG_DIR / "router.json5", {}, {}
            rt_extra, rt_config = {}, str(CONFIG_DIR / "client.json5")
        (t / "driver.json5").write_text(
            json.dumps(
                {
                    "mode": "client",
                    "connect": {"endpoints": [endpoint]},
                    "scouting": {"multicast": {"enabled": False}},
                    "transport": drv_transport,
                }
            )
        )
        router = subprocess.Popen(
            [
                sys.executable,
                "-c",
                f"from teleop_rt.measure.zenoh_bench import _router_main; _router_main({str(router_cfg)!r}, {endpoint!r}, {json.dumps(extra)!r})",
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            if router.stdout is None or "ready" not in router.stdout.readline():
                raise RuntimeError("the router did not start")
            with DriverProcess(["sim", "--zenoh-config", str(t / "driver.json5"), "--cameras", "none"]):
                b = ZenohBackend(
                    d, ZenohBackendConfig(config_path=rt_config, connect=(endpoint,), session_extra=rt_extra, velocity_feedforward=True)
                )
                b.connect()
                try:
                    state = _wait_state(b, 30.0)
                    rtt, _, lost = _round_trips(
                        b, np.array(state.position), config.secured_samples + config.warmup, config.warmup, config.spacing_s, 0.5
                    )
                finally:
                    b.disconnect()
        finally:
            _stop_child(router)
    return rtt, lost


def _wait_state(b: Any, timeout_s: float) -> Any:
    deadline = time.monotonic() + timeout_s
    while b.read_state() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    state = b.read_state()
    if state is None:
        raise RuntimeError("no joint state from the sim driver")
    return state


def _round_trips(
    b: Any, hold: np.ndarray, n_total: int, warmup: int, spacing_s: float, ack_timeout_s: float
) -> tuple[list[float], list[float], int]:
    """``n_total`` ticks: send one command, wait for the state acknowledging it; (rtt, send cost) [us] past ``warmup``, lost."""
    from kinematics.robot_interface import JointCommand

    zeros = np.zeros_like(hold)
    rtt, send = [], []
    lost = 0
    for k in range(n_total):
        cmd = JointCommand(time.monotonic_ns(), hold, zeros)
        t0 = time.monotonic_ns()
        b.send_command(cmd)
        t1 = time.monotonic_ns()
        if b.wait_ack(b.last_seq, ack_timeout_s):
            if k >= warmup:
                rtt.append((b.state_ack_ns - t0) / 1e3)
                send.append((t1 - t0) / 1e3)
        else:
            lost += 1
        time.sleep(spacing_s)
    return rtt, send, lost


def _clock(b: Any, name: str, exchanges: int, timeout_s: float) -> tuple[ClockOffset | None, np.ndarray, int]:
    """The driver's clock offset from ``exchanges`` exchanges, their delays [us], unanswered queries."""
    clock = b.clock
    got, lost = clock_exchanges(b._session, b.keys.clock(name), exchanges, timeout_s, lambda: clock.to_wire(time.monotonic_ns()))
    if not got:
        return None, np.zeros(0), lost
    est = ClockSyncEstimator(window=len(got), filter_size=None)
    for e in got:
        est.add_exchange(e)
    return est.estimate(), np.array([e.delay_ns / 1e3 for e in got]), lost


def run_zenoh_bench(config: ZenohBenchConfig = ZenohBenchConfig(), proxy: PortProxy | None = None) -> ZenohBenchResult:
    """The benchmark: the sim driver in its own process, our round trip beside a raw ping-pong.

    With ``config.loop_switch_interval`` this process measures with the control loop's interpreter switch
    interval (0.2 ms, as the loop's process runs), put back afterwards; the interval used is in the result.

    Args:
        config: sample counts and pacing.
        proxy: also measure through this (``driver port -> context yielding the port to connect to``):
            a second backend connects to the yielded port only and repeats the round trips and
            the clock exchanges (``impaired_*`` in the result).

    Raises:
        RuntimeError: the driver does not start or sends no state.
    """
    from teleop_rt.timing import set_switch_interval

    previous = sys.getswitchinterval()
    interval = None
    if config.loop_switch_interval:
        from teleop_rt.loop import LoopConfig

        interval = LoopConfig().gil_switch_interval_s
        if interval is not None:
            set_switch_interval(interval)
    try:
        result = _run_zenoh_bench(config, proxy)
        result.switch_interval_s = sys.getswitchinterval()
        result.loop_switch_interval = interval is not None
        return result
    finally:
        set_switch_interval(previous)


def _run_zenoh_bench(config: ZenohBenchConfig, proxy: PortProxy | None) -> ZenohBenchResult:
    from drivers.backend import ZenohBackend, ZenohBackendConfig
    from kinematics.description import load_description
    from teleop_rt.measure.backend_calls import measure_backend_calls

    d = load_description()
    n_total = config.samples + config.warmup
    groups = {g: d.group_indices(g) for g in d.groups}
    cmd_sizes = [len(encode_command(g, d.rest[idx], d.rest[idx] * 0)) for g, idx in groups.items()]
    state_payload = encode_joint_state(time.time_ns(), d.joint_names, d.rest, d.rest * 0)

    # CDR costs of the real messages; the runtime's prefix encoder (drivers/wire_commands.py) beside rosbags.
    prefix = CommandEncoder(d, dict.fromkeys(groups, True))
    zeros = d.rest * 0
    enc, dec, enc_prefix = [], [], []
    for _ in range(500):
        t0 = time.perf_counter_ns()
        for g, idx in groups.items():
            encode_command(g, d.rest[idx], d.rest[idx] * 0)
        t1 = time.perf_counter_ns()
        decode_joint_state(state_payload)
        t2 = time.perf_counter_ns()
        prefix.encode(d.rest, zeros)
        t3 = time.perf_counter_ns()
        enc.append((t1 - t0) / 1e3)
        dec.append((t2 - t1) / 1e3)
        enc_prefix.append((t3 - t2) / 1e3)

    port = config.port or free_port()
    intervals: list[float] = []
    imp_rtt: list[float] | None = None
    imp_lost, imp_clock, imp_clock_rtt, imp_clock_lost = 0, None, None, 0
    status: Any = None
    same_machine = imp_same_machine = None
    with DriverProcess(["sim", "--listen", f"tcp/127.0.0.1:{port}", "--cameras", "none"]):
        b = ZenohBackend(d, ZenohBackendConfig(connect=(f"tcp/127.0.0.1:{port}",), velocity_feedforward=True))
        b.connect()
        try:
            state = _wait_state(b, 20.0)
            # Idle state rate: the driver publishes at its rate when not commanded.
            arrivals: list[int] = []
            time.sleep(0.2)  # the watchdog has braked: idle
            session = b._session  # the backend's own session: the same transport the states arrive on
            if session is None:
                raise RuntimeError("the Zenoh backend has no session after connect()")
            sub = session.declare_subscriber(b.keys.joint_states, lambda s: arrivals.append(time.monotonic_ns()))
            time.sleep(config.idle_s)
            sub.undeclare()
            intervals = list(np.diff(arrivals) / 1e3)
            clock, clock_rtt, clock_lost = _clock(b, "sim", config.clock_exchanges, 5.0)
            # The driver's start-up wire-clock offset: on this machine the exchanges must find the difference to ours.
            status = b.driver_status("sim", 5.0)
            same_machine = same_machine_offset_ns(status, b.clock.offset_ns)
            hold = np.array(state.position)
            rtt, send, lost = _round_trips(b, hold, n_total, config.warmup, config.spacing_s, 0.5)
        finally:
            b.disconnect()
        calls = None
        if config.call_ticks or config.paced_call_ticks:
            calls = measure_backend_calls(d, (f"tcp/127.0.0.1:{port}",), config.call_ticks, config.paced_call_ticks)
        if proxy is not None:
            with proxy(port) as proxied_port:
                # Only the proxy's port: every byte between the two sessions crosses it (no scouting).
                bi = ZenohBackend(d, ZenohBackendConfig(connect=(f"tcp/127.0.0.1:{proxied_port}",), velocity_feedforward=True))
                bi.connect()
                try:
                    state = _wait_state(bi, 30.0)
                    imp_clock, imp_clock_rtt, imp_clock_lost = _clock(bi, "sim", config.clock_exchanges, 30.0)
                    imp_same_machine = same_machine_offset_ns(status, bi.clock.offset_ns)
                    n_imp = config.impaired_samples + config.impaired_warmup
                    hold = np.array(state.position)
                    imp_rtt, _, imp_lost = _round_trips(
                        bi, hold, n_imp, config.impaired_warmup, config.spacing_s, config.impaired_ack_timeout_s
                    )
                finally:
                    bi.disconnect()

    routed = secured = None
    routed_lost = secured_lost = 0
    if config.secured:  # interleaved would be fairer; sequential keeps one driver process at a time on two cores
        routed, routed_lost = _routed_round_trips(d, config, secure=False)
        secured, secured_lost = _routed_round_trips(d, config, secure=True)

    # The floor: raw zenoh, same sizes, an echo process in the same language.
    raw, raw_lost = _raw_pingpong(n_total, config, ping_size=max(cmd_sizes), pong_size=len(state_payload))
    # ... and with the callbacks ours use: the driver's command handlers and the runtime's state callback run on
    # the Zenoh threads that received the sample (no Python thread hand-over), so the fair floor does too.
    raw_direct, raw_direct_lost = _raw_pingpong(n_total, config, ping_size=max(cmd_sizes), pong_size=len(state_payload), direct=True)
    return ZenohBenchResult(
        rtt_us=np.asarray(rtt),
        raw_rtt_us=np.asarray(raw[config.warmup :]),
        send_us=np.asarray(send),
        encode_us=np.asarray(enc),
        decode_us=np.asarray(dec),
        state_interval_us=np.asarray(intervals),
        command_bytes=sum(cmd_sizes),
        state_bytes=len(state_payload),
        lost=lost,
        raw_lost=raw_lost,
        raw_direct_rtt_us=np.asarray(raw_direct[config.warmup :]),
        raw_direct_lost=raw_direct_lost,
        clock=clock,
        clock_rtt_us=clock_rtt,
        clock_lost=clock_lost,
        clock_same_machine_ns=same_machine,
        impaired_clock_same_machine_ns=imp_same_machine,
        impaired_rtt_us=None if imp_rtt is None else np.asarray(imp_rtt),
        impaired_lost=imp_lost,
        impaired_clock=imp_clock,
        impaired_clock_rtt_us=imp_clock_rtt,
        impaired_clock_lost=imp_clock_lost,
        routed_rtt_us=None if routed is None else np.asarray(routed),
        secured_rtt_us=None if secured is None else np.asarray(secured),
        routed_lost=routed_lost,
        secured_lost=secured_lost,
        prefix_encode_us=np.asarray(enc_prefix),
        backend_calls=calls,
    )


def _raw_pingpong(n: int, config: ZenohBenchConfig, ping_size: int, pong_size: int, direct: bool = False) -> tuple[list[float], int]:
    """``n`` raw ping-pongs [us] and the lost ones; ``direct``: both callbacks on Zenoh's own threads (see _echo_main)."""
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-c", f"from teleop_rt.measure.zenoh_bench import _echo_main; _echo_main({port}, {pong_size}, {direct})"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline() if proc.stdout is not None else ""
        if "ready" not in line:
            raise RuntimeError(f"echo peer did not start: {line!r}")
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        s = zenoh.open(conf)
        try:
            got = threading.Event()
            recv_ns = [0]

            def on_pong(sample: zenoh.Sample) -> None:
                recv_ns[0] = time.monotonic_ns()
                got.set()

            sub = s.declare_subscriber(PONG_KEY, zenoh.handlers.Callback(on_pong, indirect=not direct))
            ping = s.declare_publisher(PING_KEY, express=True)
            body = bytes(ping_size)
            deadline = time.monotonic() + 10
            while True:  # wait until the echo is routed
                got.clear()
                ping.put(body)
                if got.wait(0.1) or time.monotonic() > deadline:
                    break
            out, lost = [], 0
            for _ in range(n):
                got.clear()
                t0 = time.monotonic_ns()
                ping.put(body)
                if got.wait(0.5):
                    out.append((recv_ns[0] - t0) / 1e3)
                else:
                    lost += 1
                time.sleep(config.spacing_s)
            sub.undeclare()
            ping.undeclare()
        finally:
            s.close()
    finally:
        _stop_child(proc)
    return out, lost


def _stop_child(proc: subprocess.Popen[Any]) -> None:
    """End a helper process that exits when its stdin closes; killed if it has not after 5 s."""
    if proc.stdin is not None:
        proc.stdin.close()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
