"""A mood switch in the live path blends into the new mood (issue #17): the chunk executor, on the real policy and stand-in."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")

from kinematics.description import RobotDescription  # noqa: E402
from policy.flow.inference import ChunkPolicy  # noqa: E402
from teleop_rt.measure.mood_switch import figures, rollout  # noqa: E402
from teleop_rt.policy_chunks import ChunkExecutor, ChunkNotReady, step_sizes  # noqa: E402
from teleop_rt.policy_wire import ChunkReply, ChunkRequest, PolicyShape  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_a_blended_mood_switch_steps_less_than_the_naive_one(description: RobotDescription, policy: ChunkPolicy) -> None:
    # the same seeds: both roll-outs are identical until the switch, so the two switches start from the same state
    naive, blended = (rollout(description, policy, ("curious", "angry"), 3.0, 2.0, mb, seed=0) for mb in (False, True))
    s = naive.switch_at[0]
    assert s == blended.switch_at[0] and s > 10
    assert np.array_equal(naive.actions[:s], blended.actions[:s])
    assert naive.holds == blended.holds == 0
    # the blended switch starts at once (a request for the new mood at the next step), the naive one at the next chunk
    first_new = {r.mood_blend: next(i for i, rec in enumerate(r.records) if rec.mood == "angry") for r in (naive, blended)}
    assert first_new[True] <= first_new[False]
    assert any(rec.event == "mood" for rec in blended.records) and not any(rec.event == "mood" for rec in naive.records)
    # both end in the new mood's chunks
    assert naive.records[-1].mood == blended.records[-1].mood == "angry"
    fn, fb = figures(naive, 24), figures(blended, 24)
    p99 = fn.within_p99  # the within-chunk steps of the same roll-out (neither a chunk boundary nor after the switch)
    assert fb.at_switch[0] < fn.at_switch[0] or fb.at_switch[0] <= p99, (fb.at_switch, fn.at_switch, p99)


R6_IDENTITY = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
REST = np.array(R6_IDENTITY + [0.1, 0.2, 1.0] + R6_IDENTITY + [0.1, -0.2, 1.0] + R6_IDENTITY + [0.0, 0.0] + [-0.2, 0.2, 0.0, 0.8, 0, 0] * 2)
MOVING = [6, 7, 8, 15, 16, 17, 24, 25]  # hand positions and ears: what the scripted moods move


class ScriptedService:
    """A ChunkService whose chunks are a pose per mood (calm: rest, happy: hands and ears +1), std 1: the blending's
    arithmetic in the open (a stand-in of the interface, not of our policy: that one is the test above)."""

    def __init__(self) -> None:
        self.shape = PolicyShape(horizon=16, n_action_steps=8, history=2)
        self.action_std = np.ones(38)
        self.requests: list[ChunkRequest] = []
        self.replies: list[ChunkReply] = []

    def request(self, request: ChunkRequest) -> None:
        self.requests.append(request)
        level = {"calm": 0.0, "happy": 1.0}[request.mood]
        ramp = np.linspace(0.0, 0.15, 16)  # a little within-chunk motion: the limit's reference
        chunk = np.tile(REST, (16, 1))
        chunk[:, MOVING] += level + ramp[:, None]
        self.replies.append(ChunkReply(request.mood, chunk, request.request_id, request.stamp_ns))

    def take(self) -> ChunkReply | None:
        return self.replies.pop(0) if self.replies else None

    def failure(self) -> str | None:
        return None


def _run(mood_blend: bool, steps: int = 60, switch: int = 11) -> tuple[np.ndarray, ChunkExecutor]:
    service = ScriptedService()
    ex = ChunkExecutor(service, "calm", mood_blend=mood_blend)
    state, target = np.zeros((1, 32)), np.zeros((1, 7))
    out = []
    for k in range(steps):
        if k == switch:
            ex.set_mood("happy")
        ex.next(state, target, k)
        out.append(ex.last_action)
    return np.array(out), ex


def test_the_cross_fade_and_the_limit_bound_every_step_and_reach_the_new_mood() -> None:
    naive, ex_n = _run(False)
    blended, ex_b = _run(True)
    sn, sb = step_sizes(naive), step_sizes(blended)
    assert ex_b.mood_switches == 1 and ex_n.mood_switches == 0
    gap = len(MOVING) / 26  # the step size of the whole switch (8 of the 26 body dimensions move by 1)
    assert sn.max() >= 0.2 * gap  # the naive switch meets it with a 3-step linear blend: about a quarter a step
    assert sb.max() < 0.75 * sn.max()  # the blended one spreads it
    assert ex_b.limited_steps > 0  # and the limit shortened steps of the catch-up ...
    assert not ex_b._limiting  # ... which ended: it follows the new mood's chunks again
    assert blended[-1, 6] > 1.0 and naive[-1, 6] > 1.0  # calm's hands stay below 0.1 + 0.15


def test_no_step_while_no_chunk_and_a_failure_is_a_reason() -> None:
    class Silent(ScriptedService):
        def request(self, request: ChunkRequest) -> None:
            self.requests.append(request)

    service = Silent()
    ex = ChunkExecutor(service, "calm")
    with pytest.raises(ChunkNotReady, match="first chunk"):
        ex.next(np.zeros((1, 32)), np.zeros((1, 7)))
    with pytest.raises(ChunkNotReady):
        ex.next(np.zeros((1, 32)), np.zeros((1, 7)))
    assert len(service.requests) == 1  # asked once, not once a poll
    with pytest.raises(ChunkNotReady):
        ex.next(np.zeros((1, 32)), np.zeros((1, 7)), 600_000_000)
    assert len(service.requests) == 2 and ex.retries == 1  # unanswered for 0.6 s: asked again (a lost message)

    class Dead(ScriptedService):
        def failure(self) -> str | None:
            return "the inference process exited (code -9)"

    with pytest.raises(ChunkNotReady, match="exited"):
        ChunkExecutor(Dead(), "calm").next(np.zeros((1, 32)), np.zeros((1, 7)))
