"""The restart policy of the runtime's children (teleop_rt/child_restart.py): validation, backoff, budget, causes."""

from __future__ import annotations

import math
import signal

import pytest

from teleop_rt.child_restart import RestartBudget, RestartPolicy, describe_exit


def test_the_backoff_doubles_up_to_its_cap_and_the_budget_gives_up_past_its_window_count() -> None:
    budget = RestartBudget(RestartPolicy(backoff_s=0.5, backoff_max_s=3.0, max_restarts=5, window_s=60.0))
    delays = [budget.next_delay(float(t)) for t in range(5)]
    assert delays == [0.5, 1.0, 2.0, 3.0, 3.0]
    assert budget.next_delay(5.0) is None  # a sixth within 60 s: given up


def test_restarts_older_than_the_window_no_longer_count_and_a_long_run_resets_the_backoff() -> None:
    budget = RestartBudget(RestartPolicy(backoff_s=0.5, max_restarts=2, window_s=10.0))
    assert budget.next_delay(0.0) == 0.5
    assert budget.next_delay(1.0) == 1.0
    assert budget.next_delay(2.0) is None
    assert budget.next_delay(20.0, ran_s=15.0) == 0.5  # both left the window, and the child ran a whole window


def test_no_restarts_gives_up_at_the_first_death() -> None:
    assert RestartBudget(RestartPolicy(max_restarts=0)).next_delay(0.0) is None


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("backoff_s", math.nan, "finite"),
        ("backoff_s", math.inf, "finite"),
        ("backoff_s", 0.0, "backoff_s"),
        ("backoff_s", "1", "finite"),
        ("backoff_s", True, "finite"),
        ("backoff_max_s", 0.1, "backoff_max_s"),
        ("backoff_max_s", 1e9, "backoff_max_s"),
        ("window_s", -1.0, "window_s"),
        ("check_period_s", 0.0, "check_period_s"),
        ("max_restarts", -1, "max_restarts"),
        ("max_restarts", 1.5, "max_restarts"),
        ("max_restarts", True, "max_restarts"),
        ("max_restarts", 10**6, "max_restarts"),
    ],
)
def test_bad_restart_settings_are_refused_with_the_field_named(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        RestartPolicy(**{field: value})  # type: ignore[arg-type]  # wrong types on purpose


def test_the_cause_names_the_signal_or_the_exit_code() -> None:
    assert describe_exit(-signal.SIGKILL) == "killed by SIGKILL"
    assert describe_exit(3) == "exit code 3"
    assert describe_exit(None) == "still running"


def test_the_command_line_flags_make_the_policy_of_both_children() -> None:
    from teleop_rt.cli import _restart_policy, build_parser

    args = build_parser().parse_args(["serve", "--token", "x", "--child-restarts", "0", "--child-restart-backoff", "20"])
    assert _restart_policy(args) == RestartPolicy(backoff_s=20.0, backoff_max_s=20.0, max_restarts=0)
    assert _restart_policy(build_parser().parse_args(["demo"])) == RestartPolicy()
