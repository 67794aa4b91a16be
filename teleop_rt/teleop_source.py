"""Teleoperation as a target source: the operator link's newest sample, retargeted in the tick."""

from __future__ import annotations

import logging
from dataclasses import dataclass

from kinematics.errors import InvalidTargetError
from kinematics.targets import BodyTargets, Pose
from teleop_rt.operator.api import OperatorLink
from teleop_rt.operator.events import OperatorEvent
from teleop_rt.operator.sample import OperatorSample
from teleop_rt.retarget import Retargeter
from teleop_rt.sources import SourceUpdate

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TeleopSourceConfig:
    """How operator input becomes targets."""

    # The authors' app sends 10 Hz: a 100 ms staleness bound would hold on
    # every late frame, so legacy clients get a bound of three frame periods.
    legacy_stale_after_s: float = 0.3
    # The authors' app has no button to re-engage with: after this much
    # uninterrupted input (a new session or start_transmit engage at once) it
    # engages on its own. v1 clients always re-engage explicitly (re-centre).
    legacy_reengage_s: float = 1.0


class TeleopSource:
    """Polls the operator link (the in-process server or the link process: :class:`OperatorLink`) without waiting and retargets new samples."""

    name = "teleop"

    def __init__(self, link: OperatorLink, retargeter: Retargeter, config: TeleopSourceConfig | None = None) -> None:
        self.link = link
        self.retargeter = retargeter
        self.config = config or TeleopSourceConfig()
        self._sample: OperatorSample | None = None
        self._targets: BodyTargets | None = None
        self.rejected_samples = 0  # schema-valid samples whose retargeted targets were out of range
        self.clamped_blend_shapes = 0
        self.events: list[OperatorEvent] = []  # kept for consumers such as the recorder (bounded)
        self._streak_start_ns: int | None = None  # first sample of the current uninterrupted legacy stream
        self._link_generation = 0  # the link process's deaths seen (teleop_rt/link_proxy.py)

    @property
    def last_sample(self) -> OperatorSample | None:
        """The sample behind :attr:`latest_targets` (None before the first)."""
        return self._sample

    @property
    def latest_targets(self) -> BodyTargets | None:
        """The targets of the newest retargeted sample (None before the first)."""
        return self._targets

    def poll(self, now_ns: int) -> SourceUpdate:
        """Newest targets; retargets only when a new sample arrived."""
        engage = False
        generation = getattr(self.link, "generation", 0)  # the link process counts its children's deaths
        if generation != self._link_generation:  # its session died with it: hold now; only a new engage moves again
            self._link_generation = generation
            self._sample = self._targets = None
            self._streak_start_ns = None
        for event in self.link.poll_events():
            self.events.append(event)
            if event.kind == "recentre":
                engage = True
                latest = self.link.latest()
                if latest is not None:
                    self.retargeter.recentre(latest)
            elif event.kind in ("connected", "episode_start") and event.protocol == "legacy":
                engage = True  # the authors' app has no button: a new session or transmit engages
        del self.events[:-256]
        sample = self.link.latest()
        if sample is not None and sample is not self._sample:
            self._sample = sample
            try:
                result = self.retargeter.retarget(sample)
            except InvalidTargetError as exc:
                self.rejected_samples += 1
                log.warning("sample %d refused by retargeting: %s", sample.seq, exc)
            else:
                self._targets = result.targets
                self.clamped_blend_shapes += result.clamped_blend_shapes
        send_gap = self.link.take_max_send_gap_ns()
        stale = None
        if sample is not None and sample.protocol == "legacy":
            stale = self.config.legacy_stale_after_s
            engage = engage or self._legacy_streak(now_ns, sample.receive_ns)
        current = self._sample
        if current is None:
            return SourceUpdate(targets=self._targets, sample_ns=None, engage_requested=engage, stale_after_s=stale)
        return SourceUpdate(
            targets=self._targets,
            sample_ns=current.receive_ns,
            engage_requested=engage,
            stale_after_s=stale,
            sample_seq=current.seq,
            sample_sent_ns=current.sent_ns,
            send_gap_ns=send_gap,
        )

    def status_fields(self) -> dict[str, object]:
        """``head_reach``: is the operator's heading past what the neck can follow (``beyond``, ``hint``)."""
        return {"head_reach": self.retargeter.reach.status()}

    def _legacy_streak(self, now_ns: int, sample_ns: int) -> bool:
        """True once legacy input has arrived without a stale gap for ``legacy_reengage_s``."""
        if now_ns - sample_ns > int(self.config.legacy_stale_after_s * 1e9):
            self._streak_start_ns = None
            return False
        if self._streak_start_ns is None:
            self._streak_start_ns = sample_ns
        return now_ns - self._streak_start_ns >= int(self.config.legacy_reengage_s * 1e9)

    def anchor(self, hands: dict[str, Pose]) -> None:
        """Continue from where the robot's hands are."""
        if self._sample is not None:
            self.retargeter.anchor_hands(self._sample, hands)
            result = self.retargeter.retarget(self._sample)
            self._targets = result.targets
