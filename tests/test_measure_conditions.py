"""The loads ``measure all`` runs its condition variants beside: busy processes and the policy at 10 Hz."""

from __future__ import annotations

import time

import pytest

from teleop_rt.measure.conditions import BusyLoad, PolicyLoad, neutral_state_history


def test_busy_load_starts_and_stops_its_processes() -> None:
    load = BusyLoad(1)
    with load:
        time.sleep(0.2)
        assert all(p.is_alive() for p in load._procs)
    assert not any(p.is_alive() for p in load._procs)
    with pytest.raises(ValueError):
        BusyLoad(-1)


def test_policy_load_infers_chunks_beside_the_caller() -> None:
    pytest.importorskip("torch")
    load = PolicyLoad(rate_hz=20.0)
    with load:
        time.sleep(0.6)
    assert len(load.chunk_ms) >= 2 and load.error is None
    assert "chunks" in load.summary() and "20 Hz" in load.summary()
    n = len(load.chunk_ms)
    time.sleep(0.2)
    assert len(load.chunk_ms) == n  # stopped on exit


@pytest.mark.parametrize("bad", [{"rate_hz": 0.0}, {"rate_hz": float("inf")}, {"threads": 0}])
def test_policy_load_refuses_bad_settings(bad: dict) -> None:
    with pytest.raises(ValueError):
        PolicyLoad(**bad)


def test_neutral_history_is_a_valid_policy_history() -> None:
    pytest.importorskip("torch")
    from policy.flow.bundle import bundled_checkpoint
    from policy.flow.inference import ChunkPolicy

    state, target = neutral_state_history(4)
    policy = ChunkPolicy.load(bundled_checkpoint(), threads=1)
    chunk = policy.predict("calm", state, target, seed=0)
    assert chunk.actions.shape[0] == policy.config.horizon
