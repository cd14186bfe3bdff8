"""Shared fixtures: every test that uses the bus gets its own hub port and rig name, so tests (and
engineers running them side by side) never hear each other."""

from __future__ import annotations

import uuid

import pytest

from spinemotion.bus import free_port
from spinemotion.config import RigConfig, ZenohSettings


@pytest.fixture
def zenoh_settings() -> ZenohSettings:
    return ZenohSettings(hub=f"tcp/127.0.0.1:{free_port()}")


@pytest.fixture
def rig_config(zenoh_settings: ZenohSettings) -> RigConfig:
    return RigConfig(rig=f"t{uuid.uuid4().hex[:8]}", zenoh=zenoh_settings)
