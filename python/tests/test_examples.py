"""The examples of python/examples, run in a short mode."""

from __future__ import annotations

import importlib.util
import sys

import numpy as np

from conftest import EXAMPLES


def load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(EXAMPLES))
    spec.loader.exec_module(mod)
    return mod


def test_lqr_hover(capsys):
    p = load("lqr_hover").main(["--envs", "400", "--seconds", "4", "--backend", "cpu"])
    out = capsys.readouterr().out
    assert "success" in out and "95 % CI" in out
    # Gusts and a weakened rotor: the LQR still holds most drones (the zero policy holds none).
    assert 0.5 < p <= 1.0


def test_cem_improves_with_a_fixed_seed(capsys):
    history = load("cem_policy").main(
        ["--iterations", "20", "--population", "64", "--episodes", "16", "--seed", "0"]
    )
    assert len(history) == 20
    # The mean policy flies the same drones every iteration (one seed): a fixed objective, so
    # a higher return is an improvement, not luck of the draw. It starts at the zero policy.
    assert np.mean(history[-3:]) > history[0], history


def test_pid_grid(capsys):
    rows = load("pid_grid").main(
        ["--drones", "100", "--seconds", "2", "--backend", "cpu",
         "--position-p", "0.5", "1.0", "--velocity-p", "3.0"]
    )
    assert [(r[0], r[1]) for r in rows] == [(0.5, 3.0), (1.0, 3.0)]
    for _, _, p, lo, hi in rows:
        assert 0 <= lo <= p <= hi <= 1
    assert "best:" in capsys.readouterr().out
