"""The operator link: the headset's WebSocket protocol(s), parsed into :class:`OperatorSample`.

* :mod:`~teleop_rt.operator.sample`: what a message means (robot axes).
* :mod:`~teleop_rt.operator.legacy`: the authors' Quest app protocol (parser, autonomous-mode encoder).
* :mod:`~teleop_rt.operator.v1`: the project's versioned protocol (``schema/operator_v1.schema.json``).
* :mod:`~teleop_rt.operator.server`: the WebSocket server (public API, lifecycle, dispatch), built from
  :mod:`~teleop_rt.operator.config`, :mod:`~teleop_rt.operator.handshake` (first message, token),
  :mod:`~teleop_rt.operator.outbox` (newest wins, any thread -> loop), :mod:`~teleop_rt.operator.writer`
  (a client's slots, status throttle), :mod:`~teleop_rt.operator.events`, :mod:`~teleop_rt.operator.stats`,
  :mod:`~teleop_rt.operator.connection` and :mod:`~teleop_rt.operator.loop_thread`.
* :mod:`~teleop_rt.operator.moods`: the moods an operator link carries, for the policy.
* :mod:`~teleop_rt.operator.errors`: :class:`RejectedMessage` and its reasons.

Specification with examples: ``docs/operator_link.md``.
"""

from teleop_rt.operator.config import OperatorLinkConfig
from teleop_rt.operator.errors import RejectedMessage
from teleop_rt.operator.events import OperatorEvent
from teleop_rt.operator.legacy import LegacyControl, legacy_robot_frame, parse_legacy
from teleop_rt.operator.sample import BLEND_SHAPES, MOODS, ControllerInput, OperatorSample, TrackedPose
from teleop_rt.operator.server import OperatorLinkServer
from teleop_rt.operator.stats import OperatorLinkStats
from teleop_rt.operator.v1 import Episode, Hello, Ping, parse_v1
from teleop_rt.operator.wire import decode_json

__all__ = [
    "BLEND_SHAPES",
    "MOODS",
    "ControllerInput",
    "Episode",
    "Hello",
    "LegacyControl",
    "OperatorEvent",
    "OperatorLinkConfig",
    "OperatorLinkServer",
    "OperatorLinkStats",
    "OperatorSample",
    "Ping",
    "RejectedMessage",
    "TrackedPose",
    "decode_json",
    "legacy_robot_frame",
    "parse_legacy",
    "parse_v1",
]
