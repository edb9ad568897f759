"""Shared fixtures: the repository's scenarios, and the engines to run on.

GPU cases run on any wgpu adapter (lavapipe in CI). Without one they skip, unless
``QUADBATCH_REQUIRE_GPU=1``, which makes them fail (as the Rust suite does).
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

import pytest

import quadbatch

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "scenarios"
EXAMPLES = ROOT / "python" / "examples"


def scenario_dict(name: str) -> dict:
    with open(SCENARIOS / f"{name}.toml", "rb") as f:
        return tomllib.load(f)


def short_hover(duration: float = 0.2, control_rate: float = 50.0, dt: float = 0.002) -> dict:
    """The randomised f450 hover of robustness_f450.toml, short: ``duration / control_rate``
    periods."""
    sc = scenario_dict("robustness_f450")
    sc["sim"].update(duration=duration, control_rate=control_rate, dt=dt)
    return sc


_gpu = None


def gpu_or_skip() -> None:
    global _gpu
    if _gpu is None:
        _gpu = quadbatch.gpu_available()
    if not _gpu:
        if os.environ.get("QUADBATCH_REQUIRE_GPU") == "1":
            pytest.fail("QUADBATCH_REQUIRE_GPU=1 but no wgpu adapter was found")
        pytest.skip("no wgpu adapter (set QUADBATCH_REQUIRE_GPU=1 to fail instead)")


@pytest.fixture(params=["cpu", "reference", "gpu"])
def backend(request) -> str:
    if request.param == "gpu":
        gpu_or_skip()
    return request.param
