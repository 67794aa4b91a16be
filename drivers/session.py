"""Zenoh session configuration: the shipped configs in ``config/zenoh/`` plus endpoint overrides.

Every process of teleop-rt (runtime, drivers, router) opens its session
through :func:`open_session`, so the defaults are the same everywhere:
loopback peer, multicast scouting off. A Zenoh session whose callbacks are
still declared keeps a process from exiting: whoever opens one closes it
(``with open_session(...) as s:`` or ``s.close()`` in ``finally``).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

CONFIG_DIR = Path(__file__).resolve().parent.parent / "config" / "zenoh"
DEFAULT_CONFIG = CONFIG_DIR / "peer-loopback.json5"

#: Default loopback endpoints: each driver listens on its own port; the runtime connects to all.
DRIVER_PORTS = {"sim": 7447, "camera": 7448, "servos": 7449, "eyes": 7450}


def loopback_endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def default_driver_endpoints() -> tuple[str, ...]:
    return tuple(loopback_endpoint(p) for p in DRIVER_PORTS.values())


def session_config(
    path: str | Path | None = None,
    *,
    mode: str | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A Zenoh config: the file at ``path`` (default: the loopback peer), then the overrides.

    Args:
        path: a JSON5 Zenoh config (see ``config/zenoh/``).
        mode: "peer", "client" or "router" (replaces the file's).
        listen, connect: endpoints such as ``tcp/127.0.0.1:7447`` (replace the file's when given).
        extra: more ``key/path -> value`` settings (values are JSON-encoded), e.g. credentials.

    Raises:
        FileNotFoundError: no such config file.
        ValueError: Zenoh rejects the config.
    """
    cfg_path = Path(path) if path is not None else DEFAULT_CONFIG
    if not cfg_path.is_file():
        raise FileNotFoundError(f"zenoh config not found: {cfg_path}")
    try:
        config = zenoh.Config.from_file(str(cfg_path))
        if mode is not None:
            config.insert_json5("mode", json.dumps(mode))
        if listen is not None:
            config.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect is not None:
            config.insert_json5("connect/endpoints", json.dumps(list(connect)))
        for key, value in (extra or {}).items():
            config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ValueError(f"{cfg_path}: {exc}") from None
    return config


def open_session(config: zenoh.Config | None = None, **kwargs: Any) -> zenoh.Session:
    """Open a session with ``config`` (or ``session_config(**kwargs)``)."""
    return zenoh.open(config if config is not None else session_config(**kwargs))


def undeclare_all(entities: Iterable[Any]) -> None:
    """Undeclare Zenoh entities (subscribers, publishers, queryables, tokens) newest first.

    One that fails is skipped: a closing session may have dropped it already, and the others must still go.
    """
    for entity in reversed(list(entities)):
        try:
            entity.undeclare()
        except Exception:  # any failure means it is gone already
            pass
