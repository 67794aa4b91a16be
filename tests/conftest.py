"""Shared fixtures: the bundled robot description, built once per session."""

from __future__ import annotations

import pytest

from kinematics.description import RobotDescription, load_description


@pytest.fixture(scope="session")
def description() -> RobotDescription:
    return load_description()
