"""``teleop-rt netem``: the impairment model on synthetic arrivals, and the proxy in front of a local echo server.

The end-to-end checks are statistical (medians and binomial counts against
what was configured), never a wall-clock budget of our own code.
"""

from __future__ import annotations

import math
import random
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from teleop_rt.measure.netem import ChunkScheduler, LinkImpairment, NetemConfig, NetemError, NetemProxy, require_loopback

# -- the model on synthetic clocks -------------------------------------------------------------


def test_scheduler_adds_exactly_the_delay_without_jitter() -> None:
    s = ChunkScheduler(LinkImpairment(delay_ms=30.0), random.Random(1))
    arrivals = np.arange(100) * 0.01
    out = np.array([s.release_time(t) for t in arrivals])
    assert np.allclose(out - arrivals, 0.030)
    assert s.stalls == 0 and s.chunks == 100


@pytest.mark.parametrize("dist", ["normal", "uniform"])
def test_scheduler_jitter_has_the_configured_spread(dist: str) -> None:
    s = ChunkScheduler(LinkImpairment(delay_ms=50.0, jitter_ms=5.0, jitter=dist), random.Random(2))
    arrivals = np.arange(20000) * 1.0  # far apart: no head-of-line blocking
    added_ms = (np.array([s.release_time(t) for t in arrivals]) - arrivals) * 1e3
    assert abs(np.median(added_ms) - 50.0) < 0.2
    expected_sd = 5.0 if dist == "normal" else 5.0 / math.sqrt(3)
    assert abs(np.std(added_ms) - expected_sd) < 0.05 * expected_sd
    if dist == "uniform":
        assert added_ms.min() >= 45.0 - 1e-9 and added_ms.max() <= 55.0 + 1e-9


def test_scheduler_never_releases_out_of_order() -> None:
    s = ChunkScheduler(LinkImpairment(delay_ms=5.0, jitter_ms=20.0, loss=0.05, rto_ms=100.0), random.Random(3))
    arrivals = np.arange(5000) * 0.001  # closer than the jitter: reordering would happen without the rule
    out = np.array([s.release_time(t) for t in arrivals])
    assert np.all(np.diff(out) >= 0)
    assert np.all(out >= arrivals)


def test_scheduler_stall_rate_is_binomial() -> None:
    n, p = 20000, 0.02
    s = ChunkScheduler(LinkImpairment(loss=p, rto_ms=200.0), random.Random(4))
    arrivals = np.arange(n) * 10.0
    added = np.array([s.release_time(t) for t in arrivals]) - arrivals
    stalled = int(np.sum(added > 0.1))
    sd = math.sqrt(n * p * (1 - p))
    assert stalled == s.stalls
    assert abs(stalled - n * p) < 4 * sd
    assert np.allclose(added[added > 0.1], 0.2)


def test_gilbert_elliott_bad_fraction_and_burst_length() -> None:
    enter, leave = 0.01, 0.2
    s = ChunkScheduler(LinkImpairment(burst_enter=enter, burst_exit=leave, burst_loss=1.0, rto_ms=100.0), random.Random(5))
    n = 100_000
    for t in range(n):
        s.release_time(t * 10.0)
    stationary = enter / (enter + leave)
    assert abs(s.bad_chunks / n - stationary) < 0.25 * stationary
    assert s.stalls == s.bad_chunks  # burst_loss 1: every chunk in a bad period stalls
    mean_len = s.bad_chunks / s.bursts
    assert abs(mean_len - 1 / leave) < 0.25 / leave


def test_non_loopback_addresses_are_refused() -> None:
    for host in ("0.0.0.0", "10.0.0.1", "192.168.1.5", "example.com", "::"):
        with pytest.raises(NetemError, match="loopback"):
            require_loopback(host)
    assert require_loopback("127.0.0.1") and require_loopback("::1") and require_loopback("localhost")
    with pytest.raises(NetemError, match="loopback"):
        NetemConfig(listen_port=0, target_port=20000, listen_host="0.0.0.0")
    with pytest.raises(NetemError, match="loopback"):
        NetemConfig(listen_port=0, target_port=20000, target_host="8.8.8.8")
    with pytest.raises(NetemError):
        LinkImpairment(loss=1.5)
    with pytest.raises(NetemError):
        NetemConfig(listen_port=0, target_port=20000, duration_s=0)


def test_cli_refuses_non_loopback_without_a_traceback() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "teleop_rt", "netem", "--listen", "20001", "--target", "20000", "--host", "0.0.0.0", "--duration", "1"],
        capture_output=True,
        text=True,
        check=False,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "loopback" in proc.stderr and "Traceback" not in proc.stderr


# -- the proxy in front of an echo server --------------------------------------------------------


class EchoServer:
    """A threaded TCP echo server on a free loopback port."""

    def __init__(self) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.port = self.sock.getsockname()[1]
        self._thread = threading.Thread(target=self._accept, daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._echo, args=(conn,), daemon=True).start()

    @staticmethod
    def _echo(conn: socket.socket) -> None:
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with conn:
            while data := conn.recv(65536):
                conn.sendall(data)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def echo() -> EchoServer:
    server = EchoServer()
    yield server
    server.close()


def _connect(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def _round_trips_ms(port: int, n: int, size: int = 64) -> np.ndarray:
    out = []
    with _connect(port) as s:
        body = b"x" * size
        for _ in range(n):
            t0 = time.perf_counter()
            s.sendall(body)
            got = 0
            while got < size:
                chunk = s.recv(65536)
                assert chunk, "connection closed"
                got += len(chunk)
            out.append((time.perf_counter() - t0) * 1e3)
            time.sleep(0.002)  # one chunk per message: the next is sent after the echo
    return np.asarray(out)


def _proxy(echo: EchoServer, up: LinkImpairment, down: LinkImpairment | None = None, duration_s: float = 60.0) -> NetemProxy:
    return NetemProxy(
        NetemConfig(listen_port=0, target_port=echo.port, upstream=up, downstream=down or LinkImpairment(), duration_s=duration_s, seed=7)
    )


def test_proxy_adds_the_configured_delay(echo: EchoServer) -> None:
    delay, jitter = 30.0, 3.0
    direct = _round_trips_ms(echo.port, 40)
    with _proxy(echo, LinkImpairment(delay_ms=delay, jitter_ms=jitter)) as proxy:
        through = _round_trips_ms(proxy.port, 120)
        assert proxy.upstream.chunks >= 120
    added = np.median(through) - np.median(direct)
    # Statistical: the median of the added delay is the configured delay (the jitter is symmetric);
    # 20 % leaves room for scheduler noise of a loaded machine, far above the jitter's standard error.
    assert abs(added - delay) < 0.2 * delay, (added, np.median(direct))
    # The spread is the jitter's (interquartile range of a normal: 1.35 sigma), within a loose factor.
    iqr = np.subtract(*np.percentile(through, [75, 25]))
    assert iqr < 4 * 1.35 * jitter + 5.0


def test_proxy_delays_both_directions(echo: EchoServer) -> None:
    direct = _round_trips_ms(echo.port, 20)
    with _proxy(echo, LinkImpairment(delay_ms=15.0), LinkImpairment(delay_ms=15.0)) as proxy:
        through = _round_trips_ms(proxy.port, 60)
    added = np.median(through) - np.median(direct)
    assert abs(added - 30.0) < 0.2 * 30.0


def test_proxy_stalls_at_the_configured_rate(echo: EchoServer) -> None:
    n, p, rto = 150, 0.15, 60.0
    with _proxy(echo, LinkImpairment(loss=p, rto_ms=rto)) as proxy:
        rtt = _round_trips_ms(proxy.port, n)
        stalls = proxy.upstream.stalls
    observed = int(np.sum(rtt > rto * 0.7))
    sd = math.sqrt(n * p * (1 - p))
    assert abs(stalls - n * p) < 4 * sd, stalls  # the draws
    assert abs(observed - stalls) <= max(3, 0.1 * stalls), (observed, stalls)  # each draw is a visible stall


def test_proxy_preserves_order_and_bytes(echo: EchoServer) -> None:
    payload = b"".join(i.to_bytes(4, "big") for i in range(50_000))
    proxy = _proxy(echo, LinkImpairment(delay_ms=2.0, jitter_ms=5.0, loss=0.01, rto_ms=20.0), LinkImpairment(jitter_ms=5.0))
    with proxy, _connect(proxy.port) as s:  # the proxy has started when the second item is evaluated
        received = bytearray()

        def reader() -> None:
            while len(received) < len(payload):
                chunk = s.recv(65536)
                if not chunk:
                    return
                received.extend(chunk)

        t = threading.Thread(target=reader, daemon=True)
        t.start()
        for k in range(0, len(payload), 1000):  # many small writes: many chunks with jitter
            s.sendall(payload[k : k + 1000])
        t.join(30)
    assert bytes(received) == payload


def test_proxy_closes_after_its_duration(echo: EchoServer) -> None:
    proxy = _proxy(echo, LinkImpairment(), duration_s=0.5)
    port = proxy.start()
    conn = _connect(port)
    assert proxy.wait(10.0), "the proxy outlived its duration"
    conn.settimeout(5)
    assert conn.recv(10) == b""  # the open connection was closed too
    conn.close()
    with pytest.raises(OSError):
        _connect(port).close()
    proxy.stop()
