"""Shared fixtures: every test that uses the bus gets its own hub port and rig name, so tests (and
engineers running them side by side) never hear each other."""

from __future__ import annotations

import uuid

import matplotlib
import pytest
from hypothesis import HealthCheck, settings

matplotlib.use("Agg")
# Import pyplot once, here, in the main thread: matplotlib's first import is not thread-safe
# (a node thread and a test importing it together raise KeyError('PolyCollection:kwdoc')).
import matplotlib.pyplot

from spinemotion.bus import free_port
from spinemotion.config import RigConfig, ZenohSettings

# Property tests judge results, not speed: a shared 2-core CI machine must not fail them on a deadline.
settings.register_profile("spinemotion", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("spinemotion")


@pytest.fixture
def zenoh_settings() -> ZenohSettings:
    return ZenohSettings(hub=f"tcp/127.0.0.1:{free_port()}")


@pytest.fixture
def rig_config(zenoh_settings: ZenohSettings) -> RigConfig:
    return RigConfig(rig=f"t{uuid.uuid4().hex[:8]}", zenoh=zenoh_settings)
