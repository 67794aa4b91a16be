"""The deployment file: one TOML naming the robot, the Zenoh session, the drivers and their keys.

``teleop-rt serve/autonomous/demo/check/driver/measure chain --connect --config FILE``
read it; the format is docs/deployment.md. :func:`load_deployment` validates every field
and raises :class:`DeploymentError` naming the file and the field (``drivers.sim.watchdog_ms:
expected a number > 0, got 'fast'``); nothing is half-applied. Paths in the file are relative
to the file. It lives in ``drivers`` (not ``teleop_rt``) because a robot computer running only
drivers reads the same file.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, overload

from drivers.protocol import FLOAT64_MULTI_ARRAY, Keys

LAYOUTS = ("positions", "positions+velocities")
BACKENDS = ("sim", "standin", "zenoh")
MODES = ("peer", "client", "router")
WATCHDOGS = ("brake", "hold-last")
DEPLOY_DIR = Path(__file__).resolve().parent.parent / "config" / "deploy"


class DeploymentError(ValueError):
    """A deployment file that cannot be used: the message names the file and the field."""


@dataclass(frozen=True)
class ZenohSession:
    """``[zenoh]``: how a process opens its session (the file's values replace the JSON5 config's)."""

    config: Path | None = None  # JSON5 session config (TLS, user/password live there); None: config/zenoh/peer-loopback.json5
    mode: str | None = None
    connect: tuple[str, ...] | None = None
    listen: tuple[str, ...] | None = None


@dataclass(frozen=True)
class DriverSpec:
    """``[drivers.<name>]``: one driver process (or a bridge) and what it serves."""

    name: str
    token: bool = True  # declares <ns>/drivers/<name>; False for zenoh-bridge-ros2dds (ros2_kortex), which declares none
    required: bool = True  # the loop does not run without it
    groups: tuple[str, ...] = ()  # joint groups it serves
    cameras: tuple[str, ...] = ()
    eye_display: bool = False
    rate_hz: float = 250.0
    watchdog: str = "brake"
    watchdog_ms: float = 50.0
    hold_last_ms: float = 1000.0
    session: ZenohSession = field(default_factory=ZenohSession)  # the driver process's own session (driver --config)


@dataclass(frozen=True)
class GroupSpec:
    """``[groups.<group>]``: the command key, message type and array layout of one joint group."""

    name: str
    key: str
    message: str = FLOAT64_MULTI_ARRAY
    layout: str = "positions"
    driver: str = ""


@dataclass(frozen=True)
class CameraSpec:
    """``[cameras.<camera>]``: a stream the runtime expects (``check`` compares what arrives)."""

    name: str
    driver: str = ""
    width: int | None = None
    height: int | None = None
    fps: float | None = None


@dataclass(frozen=True)
class Deployment:
    path: Path
    robot: Path | None
    backend: str
    namespace: str
    session: ZenohSession
    drivers: Mapping[str, DriverSpec]
    groups: Mapping[str, GroupSpec]
    cameras: Mapping[str, CameraSpec]
    state_timeout_s: float = 0.25

    @property
    def required_tokens(self) -> tuple[str, ...]:
        """Drivers whose liveliness token must exist."""
        return tuple(d.name for d in self.drivers.values() if d.required and d.token)

    def driver(self, name: str) -> DriverSpec:
        try:
            return self.drivers[name]
        except KeyError:
            raise DeploymentError(f"{self.path}: no [drivers.{name}] table (drivers: {', '.join(self.drivers) or 'none'})") from None

    def backend_config(self) -> Any:
        """The :class:`~drivers.backend.ZenohBackendConfig` of the runtime's session."""
        from drivers.backend import ZenohBackendConfig

        s = self.session
        return ZenohBackendConfig(
            namespace=self.namespace,
            config_path=None if s.config is None else str(s.config),
            mode=s.mode,
            connect=s.connect,
            listen=s.listen,
            drivers=self.required_tokens,
            state_timeout_s=self.state_timeout_s,
            command_keys={g.name: g.key for g in self.groups.values()},
            group_layouts={g.name: g.layout for g in self.groups.values()},
            cameras=tuple(self.cameras),
            driver_groups={d.name: d.groups for d in self.drivers.values() if d.groups},
        )


# --- loading ------------------------------------------------------------------------------


class _Fields:
    """Typed reads of one TOML table with errors naming file and field; unknown fields are errors."""

    def __init__(self, path: Path, prefix: str, table: Any, known: tuple[str, ...]) -> None:
        self.path, self.prefix = path, prefix
        if not isinstance(table, dict):
            raise self.error("", f"expected a table, got {type(table).__name__}")
        self.t = table
        unknown = sorted(set(table) - set(known))
        if unknown:
            raise self.error(unknown[0], f"unknown field (known: {', '.join(known)})")

    def error(self, key: str, why: str) -> DeploymentError:
        name = f"{self.prefix}.{key}" if self.prefix and key else (self.prefix or key)
        return DeploymentError(f"{self.path}: {name}: {why}")

    # (Named text/flag/integer, not str/bool/int: a method named after a builtin hides it from the annotations below.)
    @overload
    def text(self, key: str, default: str, choices: tuple[str, ...] | None = None) -> str: ...

    @overload
    def text(self, key: str, default: None = None, choices: tuple[str, ...] | None = None) -> str | None: ...

    def text(self, key: str, default: str | None = None, choices: tuple[str, ...] | None = None) -> str | None:
        v = self.t.get(key, default)
        if v is None:
            return None
        if not isinstance(v, str) or not v:
            raise self.error(key, f"expected a non-empty string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.error(key, f"expected one of {', '.join(choices)}, got {v!r}")
        return v

    def flag(self, key: str, default: bool) -> bool:
        v = self.t.get(key, default)
        if not isinstance(v, bool):
            raise self.error(key, f"expected true or false, got {v!r}")
        return v

    def number(self, key: str, default: float | None, lo: float = 0.0, hi: float = 1e9) -> float | None:
        v = self.t.get(key, default)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo < v <= hi:
            raise self.error(key, f"expected a number > {lo:g} and <= {hi:g}, got {v!r}")
        return float(v)

    def integer(self, key: str, lo: int = 1, hi: int = 100_000) -> int | None:
        v = self.t.get(key)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise self.error(key, f"expected an integer in [{lo}, {hi}], got {v!r}")
        return v

    def names(self, key: str) -> tuple[str, ...]:
        v = self.t.get(key, [])
        if not isinstance(v, list) or not all(isinstance(x, str) and x and not any(c in x for c in "/*$?#@ ") for x in v):
            raise self.error(key, f"expected a list of names (one key chunk each), got {v!r}")
        if len(set(v)) != len(v):
            raise self.error(key, f"names repeat: {v!r}")
        return tuple(v)

    def endpoints(self, key: str) -> tuple[str, ...] | None:
        v = self.t.get(key)
        if v is None:
            return None
        if not isinstance(v, list) or not all(isinstance(x, str) and "/" in x and len(x) < 300 for x in v):
            raise self.error(key, f'expected a list of endpoints such as "tcp/127.0.0.1:7447", got {v!r}')
        return tuple(v)

    def file(self, key: str) -> Path | None:
        v = self.text(key)
        if v is None:
            return None
        p = Path(v).expanduser()
        p = p if p.is_absolute() else (self.path.parent / p)
        if not p.is_file():
            raise self.error(key, f"no such file: {p}")
        return p.resolve()


def _session(f: _Fields) -> ZenohSession:
    return ZenohSession(
        config=f.file("config"), mode=f.text("mode", choices=MODES), connect=f.endpoints("connect"), listen=f.endpoints("listen")
    )


_SESSION_FIELDS = ("config", "mode", "connect", "listen")


def load_deployment(path: str | Path) -> Deployment:
    """Read and validate a deployment TOML (format: docs/deployment.md).

    Raises:
        DeploymentError: no such file, not TOML, or a field that is missing, unknown, of the wrong type or
            out of range; joint groups that the description does not have, or that no driver or two drivers serve.
    """
    p = Path(path)
    if not p.is_file():
        raise DeploymentError(f"{p}: no such deployment file")
    try:
        spec = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise DeploymentError(f"{p}: not valid TOML: {exc}") from None
    p = p.resolve()
    top = _Fields(p, "", spec, ("robot", "backend", "namespace", "state_timeout_ms", "zenoh", "drivers", "groups", "cameras"))
    robot = top.file("robot")
    backend = top.text("backend", "zenoh", BACKENDS)
    namespace = top.text("namespace", "robot")
    try:
        keys = Keys(namespace)
    except ValueError as exc:
        raise top.error("namespace", str(exc)) from None
    state_timeout = top.number("state_timeout_ms", 250.0, 0.0, 60_000.0)
    session = _session(_Fields(p, "zenoh", spec.get("zenoh", {}), _SESSION_FIELDS))

    drivers: dict[str, DriverSpec] = {}
    dtab = spec.get("drivers", {})
    if not isinstance(dtab, dict):
        raise top.error("drivers", "expected a table of [drivers.<name>] tables")
    for name, table in dtab.items():
        if not name or any(c in name for c in "/*$?#@ "):
            raise top.error(f"drivers.{name}", "a driver name is one key chunk")
        f = _Fields(
            p,
            f"drivers.{name}",
            table,
            ("token", "required", "groups", "cameras", "eye_display", "rate_hz", "watchdog", "watchdog_ms", "hold_last_ms", "zenoh"),
        )
        drivers[name] = DriverSpec(
            name=name,
            token=f.flag("token", True),
            required=f.flag("required", True),
            groups=f.names("groups"),
            cameras=f.names("cameras"),
            eye_display=f.flag("eye_display", False),
            rate_hz=f.number("rate_hz", 250.0, 0.0, 10_000.0) or 250.0,
            watchdog=f.text("watchdog", "brake", WATCHDOGS),
            watchdog_ms=f.number("watchdog_ms", 50.0, 0.0, 60_000.0) or 50.0,
            hold_last_ms=f.number("hold_last_ms", 1000.0, 0.0, 600_000.0) or 1000.0,
            session=_session(_Fields(p, f"drivers.{name}.zenoh", table.get("zenoh", {}), _SESSION_FIELDS)),
        )

    from kinematics.description import load_description
    from kinematics.errors import DescriptionError

    try:
        description = load_description(robot)
    except DescriptionError as exc:
        raise top.error("robot", str(exc)) from None
    served: dict[str, str] = {}
    for d in drivers.values():
        for g in d.groups:
            if g not in description.groups:
                raise top.error(
                    f"drivers.{d.name}.groups", f"the description has no joint group {g!r} (groups: {', '.join(description.groups)})"
                )
            if g in served:
                raise top.error(f"drivers.{d.name}.groups", f"group {g!r} is already served by driver {served[g]!r}")
            served[g] = d.name
    if backend == "zenoh":
        missing = [g for g in description.groups if g not in served]
        if missing:
            raise top.error("drivers", f"no driver serves the joint groups {missing} (list them in a driver's groups)")

    groups: dict[str, GroupSpec] = {}
    gtab = spec.get("groups", {})
    if not isinstance(gtab, dict):
        raise top.error("groups", "expected a table of [groups.<group>] tables")
    for name in gtab:
        if name not in description.groups:
            raise top.error(f"groups.{name}", f"the description has no joint group {name!r} (groups: {', '.join(description.groups)})")
    for name in description.groups:
        f = _Fields(p, f"groups.{name}", gtab.get(name, {}), ("key", "message", "layout"))
        key = f.text("key", keys.commands(name))
        if any(c in key for c in "*$?#") or key.startswith("/") or key.endswith("/"):
            raise f.error("key", f"expected a plain key expression (no wildcards), got {key!r}")
        message = f.text("message", FLOAT64_MULTI_ARRAY)
        if message != FLOAT64_MULTI_ARRAY:
            raise f.error(
                "message", f"only {FLOAT64_MULTI_ARRAY} (a ros2_control forward command controller) is supported, got {message!r}"
            )
        groups[name] = GroupSpec(name, key, message, f.text("layout", "positions", LAYOUTS), served.get(name, ""))

    cameras: dict[str, CameraSpec] = {}
    ctab = spec.get("cameras", {})
    if not isinstance(ctab, dict):
        raise top.error("cameras", "expected a table of [cameras.<camera>] tables")
    for name, table in ctab.items():
        f = _Fields(p, f"cameras.{name}", table, ("driver", "width", "height", "fps"))
        drv = f.text("driver", "") if "driver" in table else ""
        if drv and drv not in drivers:
            raise f.error("driver", f"no [drivers.{drv}] table")
        cameras[name] = CameraSpec(
            name, drv or "", f.integer("width", 1, 16384), f.integer("height", 1, 16384), f.number("fps", None, 0.0, 1000.0)
        )

    return Deployment(p, robot, backend, namespace, session, drivers, groups, cameras, (state_timeout or 250.0) * 1e-3)
