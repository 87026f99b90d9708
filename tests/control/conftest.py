"""Fixtures for the control-loop tests: robots are built once per session (the loop copies them)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def wam():
    from reactive_dmp.robot import RobotModel

    return RobotModel.wam()


@pytest.fixture(scope="session")
def panda():
    from reactive_dmp.robot import RobotModel

    return RobotModel.panda()
