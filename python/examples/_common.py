"""Helpers shared by the examples: the repository's scenarios as dicts, Wilson intervals."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"


def scenario(name: str) -> dict:
    """``scenarios/NAME.toml`` as a dict, to change before handing it to quadbatch."""
    with open(SCENARIOS / f"{name}.toml", "rb") as f:
        return tomllib.load(f)


def wilson_95(k: int, n: int) -> tuple[float, float]:
    """Wilson score interval (95 %) of a success probability ``k / n``, as quadbatch's
    summary.json states it."""
    if n == 0:
        return 0.0, 1.0
    z = 1.959963984540054
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)
