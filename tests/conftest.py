"""Shared fixtures. Hypothesis runs a fixed number of examples, derandomised, so the suite
gives the same verdict on every run."""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

settings.register_profile(
    "coopcruise", max_examples=40, deadline=None, derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "coopcruise"))
