"""Hypothesis's settings for the suite: a fixed number of examples, derandomised, so the
suite gives the same verdict on every run, and its storage outside the checkout."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

import pytest
from hypothesis import HealthCheck, settings
from hypothesis.configuration import set_hypothesis_home_dir

settings.register_profile(
    "coopcruise", max_examples=40, deadline=None, derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "coopcruise"))


# What Hypothesis stores (its constants cache) goes to a temporary folder of the session's
# own, removed at its end, not into the checkout; so does a test's own Python process's.
_HYPOTHESIS_HOME = tempfile.mkdtemp(prefix="coopcruise-hypothesis-")
set_hypothesis_home_dir(_HYPOTHESIS_HOME)
os.environ["HYPOTHESIS_STORAGE_DIRECTORY"] = _HYPOTHESIS_HOME
atexit.register(shutil.rmtree, _HYPOTHESIS_HOME, True)


@pytest.fixture
def two_sessions():
    """Two Zenoh sessions in this process, the second connected to the first on loopback."""
    import zenoh

    from coopcruise.bus.zenoh.bus import ZenohEndpoints, free_ports, zenoh_config

    port = free_ports(1)[0]
    a = zenoh.open(zenoh_config(ZenohEndpoints(listen=(f"tcp/127.0.0.1:{port}",), gossip=False)))
    b = zenoh.open(zenoh_config(ZenohEndpoints(connect=(f"tcp/127.0.0.1:{port}",), gossip=False)))
    yield a, b
    b.close()
    a.close()
