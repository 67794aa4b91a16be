"""The moods an operator link carries, as a feed for the policy (:class:`~teleop_rt.policy_source.PolicySource`'s ``moods``).

Two places say a mood: episode events (v1 ``episode``'s ``mood``, the legacy app's ``ActionName`` at
``start_transmit`` / ``stop_transmit``) and the samples themselves (``OperatorSample.mood``). The authors'
app repeats its ``ActionName`` in every frame, so of the samples only a *change* counts: a mood set
elsewhere (over Zenoh, ``teleop_rt.mood_zenoh``) is not undone by the next frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol


class _HasMood(Protocol):
    @property
    def mood(self) -> str | None: ...


class MoodCarrier(Protocol):
    """What :class:`LinkMoods` reads of :class:`~teleop_rt.operator.server.OperatorLinkServer`."""

    def poll_events(self) -> Sequence[_HasMood]: ...

    def latest(self) -> _HasMood | None: ...


class LinkMoods:
    """Callable: the moods the link carried since the previous call, oldest first. One consumer, one thread.

    It drains the link's events: use it where nobody else reads them (autonomous mode).
    """

    def __init__(self, link: MoodCarrier) -> None:
        self._link = link
        self._last_sample: object = None
        self._last_sample_mood: str | None = None  # the samples' mood last seen (a change of it counts)

    def __call__(self) -> list[str]:
        moods = [e.mood for e in self._link.poll_events() if e.mood]
        sample = self._link.latest()
        if sample is not None and sample is not self._last_sample:
            self._last_sample = sample
            if sample.mood and sample.mood != self._last_sample_mood:  # a change only: the app repeats ActionName in every frame
                self._last_sample_mood = sample.mood
                moods.append(sample.mood)
        return moods
