"""Shared fixtures: the bundled robot description (once per session), Zenoh pairs, a lock-step sim backend, the
bundled policy, an eye-display driver process, operator link servers. Shared plain helpers: ``tests/helpers.py``."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest

from kinematics.description import RobotDescription, load_description


@pytest.fixture(scope="session")
def description() -> RobotDescription:
    return load_description()


@pytest.fixture()
def pair() -> Iterator[tuple[Any, Any]]:
    """Two Zenoh sessions on loopback, the second connected to the first; closed afterwards."""
    import zenoh

    from drivers.session import session_config
    from drivers.testing import free_port

    port = free_port()
    a = zenoh.open(session_config(listen=[f"tcp/127.0.0.1:{port}"]))
    b = zenoh.open(session_config(connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        yield a, b
    finally:
        b.close()
        a.close()


@pytest.fixture()
def backend(description: RobotDescription) -> Iterator[Any]:
    """The MuJoCo stand-in in lock-step (``realtime=False``): the test steps it."""
    from sim_backend import SimBackend, SimConfig

    with SimBackend(description, SimConfig(realtime=False)) as sim:
        yield sim


@pytest.fixture(scope="module")
def policy() -> Any:
    """The bundled checkpoint as a ``ChunkPolicy`` (once per module; skipped without torch)."""
    pytest.importorskip("torch")
    from policy.flow.bundle import bundled_checkpoint
    from policy.flow.inference import ChunkPolicy

    return ChunkPolicy.load(bundled_checkpoint())


@pytest.fixture(scope="module")
def eyes_port() -> Iterator[int]:
    """An eye-display driver process (64x24 at 2 fps) listening on a free loopback port; the port."""
    from drivers.testing import DriverProcess, free_port

    port = free_port()
    with DriverProcess(["eyes", "--listen", f"tcp/127.0.0.1:{port}", "--size", "64x24", "--fps", "2"]):
        yield port


@pytest.fixture()
def one_torch_thread() -> Iterator[None]:
    """torch on one CPU thread for the test (restored after): the policy's setting, and steadier on shared cores."""
    torch = pytest.importorskip("torch")
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def make_server(request: pytest.FixtureRequest) -> Iterator[Callable[..., Any]]:
    """Start operator link servers on free ports (the requesting module's ``TOKEN`` by default); stopped after the test."""
    from teleop_rt.operator.server import OperatorLinkConfig, OperatorLinkServer

    servers: list[OperatorLinkServer] = []

    def make(**kwargs: Any) -> OperatorLinkServer:
        kwargs.setdefault("port", 0)
        kwargs.setdefault("token", getattr(request.module, "TOKEN", None))
        server = OperatorLinkServer(OperatorLinkConfig(**kwargs)).start()
        servers.append(server)
        return server

    yield make
    for server in servers:
        assert server.stop()
