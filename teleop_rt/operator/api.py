"""What the runtime uses of an operator link (:class:`OperatorLink`): the in-process server or the link process's proxy."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

from teleop_rt.operator.events import LinkProtocol, OperatorEvent
from teleop_rt.operator.sample import OperatorSample
from teleop_rt.operator.stats import OperatorLinkStats


class OperatorLink(Protocol):
    """:class:`~teleop_rt.operator.server.OperatorLinkServer` (threads of this process) or
    :class:`~teleop_rt.link_proxy.LinkProcess` (its own process): the loop, the video link and the recorder
    cannot tell them apart. Every method returns at once; the publishing ones are thread-safe."""

    def start(self) -> OperatorLink: ...

    def stop(self) -> bool: ...

    @property
    def port(self) -> int: ...

    @property
    def running(self) -> bool: ...

    def latest(self) -> OperatorSample | None: ...

    def poll_events(self) -> list[OperatorEvent]: ...

    def take_max_send_gap_ns(self) -> int | None: ...

    def stats(self) -> OperatorLinkStats: ...

    def rejection_counts(self) -> dict[str, Any]: ...

    @property
    def active_protocol(self) -> LinkProtocol | None: ...

    @property
    def active_client(self) -> tuple[LinkProtocol, str] | None: ...

    def publish_status(self, status: Mapping[str, Any]) -> bool: ...

    def publish_robot_head(self, message: Mapping[str, Any]) -> bool: ...

    def send_binary(self, data: bytes) -> bool: ...

    def send_legacy_robot_frame(self, frame: Mapping[str, Any]) -> bool: ...
