"""quadbatch.Sim: views without copies, actions and masks, scenario forms, errors, threads."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import quadbatch
from conftest import SCENARIOS, scenario_dict, short_hover


def test_views_are_the_engines_memory():
    sim = quadbatch.Sim(short_hover(), drones=37, backend="cpu")
    s1 = sim.state
    assert s1.shape == (37, sim.state_dim) and s1.dtype == np.float32
    assert not s1.flags.writeable
    with pytest.raises(ValueError):
        s1[0, 0] = 1.0
    before = s1.copy()
    sim.step()
    s2 = sim.state
    # The same buffer, updated in place: the earlier view sees the new state.
    assert np.shares_memory(s1, s2)
    assert s1.ctypes.data == s2.ctypes.data
    assert not np.array_equal(before, s1)
    assert np.array_equal(s1, s2)
    for name in ("status", "event_step", "episodes"):
        a, b = getattr(sim, name), getattr(sim, name)
        assert a.shape == (37,) and a.dtype == np.uint32 and a.ctypes.data == b.ctypes.data
    assert sim.state.base is sim
    # A view keeps its Sim alive.
    view = quadbatch.Sim(short_hover(), drones=3, backend="cpu").state
    assert view.shape == (3, 13) and np.isfinite(view).all()


def test_builtin_episode_is_the_study(tmp_path, backend):
    """Episode 0 of drone i is drone i of the study with the same seed (the crate's contract),
    seen from Python: statuses, event steps and final positions against outcomes.parquet, on
    drones that lose a rotor (some fail)."""
    sc = scenario_dict("rotor_failure_f450")
    sc["sim"].update(duration=3.0, dt=0.002, control_rate=50.0)
    n = 300 if backend != "reference" else 40
    sim = quadbatch.Sim(sc, drones=n, backend=backend)
    for _ in range(sim.episode_periods):
        sim.step()
    study = quadbatch.run_study(sc, drones=n, backend=backend, out=tmp_path / "s")
    out = study.outcomes.to_pandas().sort_values("index")
    names = np.array(quadbatch.STATUS_NAMES)[sim.status]
    assert list(names) == list(out["status"])
    ok = names == "success"
    assert 0 < ok.sum() < n, "want both outcomes in the batch"
    assert np.array_equal(sim.event_step[~ok], out["event_step"].to_numpy()[~ok])
    assert (sim.event_step[ok] == sim.episode_steps).all()
    final = out[["final_x", "final_y", "final_z"]].to_numpy().astype(np.float32)
    assert np.array_equal(sim.state[:, :3], final)
    assert study.summary["drones"] == n


def test_actions_in_place_and_converted():
    sc = short_hover()
    a = quadbatch.Sim(sc, drones=5, backend="cpu", actions="position")
    b = quadbatch.Sim(sc, drones=5, backend="cpu", actions="position")
    sp = np.tile(np.array([0.0, 0.0, -10.0, 0.0]), (5, 1))
    a.step(sp.astype(np.float32))  # read in place
    b.step(sp.tolist())  # a list of float64 rows: converted once
    assert np.array_equal(a.state, b.state)
    c = quadbatch.Sim(sc, drones=5, backend="cpu", actions="position")
    c.step(sp.astype(np.float32).ravel())  # flat (N * 4,)
    assert np.array_equal(a.state, c.state)
    assert a.action_fields == ["north [m]", "east [m]", "down [m]", "yaw [rad]"]


def test_bad_actions_name_the_field():
    sim = quadbatch.Sim(short_hover(), drones=4, backend="cpu", actions="thrust_rates")
    with pytest.raises(quadbatch.InvalidParameterError) as e:
        sim.step(np.zeros((3, 4), np.float32))
    assert e.value.field == "actions" and "(4, 4)" in str(e.value)
    bad = np.zeros((4, 4), np.float32)
    bad[2, 1] = np.nan
    with pytest.raises(quadbatch.InvalidParameterError) as e:
        sim.step(bad)
    assert e.value.field == "actions[9]" and "roll rate" in str(e.value)
    with pytest.raises(quadbatch.InvalidParameterError):
        sim.step(None)
    with pytest.raises(quadbatch.InvalidParameterError):
        sim.step("not numbers")
    # Nothing ran: the batch is where it started.
    assert sim.periods == 0


def test_reset_mask():
    sim = quadbatch.Sim(short_hover(), drones=6, backend="cpu")
    x0 = sim.state.copy()
    sim.step()
    mask = np.array([False, True, False, False, True, False])
    sim.reset(mask)
    assert list(sim.episodes) == [0, 1, 0, 0, 1, 0]
    # Episode 1 draws its own initial state; the others fly on.
    assert not np.array_equal(sim.state[1], x0[1])
    assert np.array_equal(sim.event_step[[1, 4]], [0, 0])
    assert (sim.event_step[[0, 2, 3, 5]] == sim.steps_per_period).all()
    with pytest.raises(quadbatch.InvalidParameterError) as e:
        sim.reset([True, False])
    assert e.value.field == "mask"
    sim.reset()
    assert list(sim.episodes) == [1, 2, 1, 1, 2, 1]


def test_scenario_forms_give_the_same_batch():
    path = SCENARIOS / "hover_f450.toml"
    sims = [
        quadbatch.Sim(path, drones=4, backend="cpu"),
        quadbatch.Sim(str(path), drones=4, backend="cpu"),
        quadbatch.Sim(path.read_text(), drones=4, backend="cpu"),
        quadbatch.Sim(scenario_dict("hover_f450"), drones=4, backend="cpu"),
    ]
    for s in sims:
        s.step()
    for s in sims[1:]:
        assert np.array_equal(s.state, sims[0].state)
    s = sims[0]
    assert (s.dt, s.control_rate, s.steps_per_period, s.model) == (0.001, 500.0, 2, "q")
    assert s.episode_steps == 10_000 and s.episode_periods == 5000
    assert len(s.state_names) == 13 and len(s) == 4 and s.num_drones == 4


def test_errors_are_value_errors_naming_the_field(tmp_path):
    sc = scenario_dict("hover_f450")
    sc["vehicle"]["m"] = -1.0
    with pytest.raises(quadbatch.QuadbatchError) as e:
        quadbatch.Sim(sc, drones=2, backend="cpu")
    assert isinstance(e.value, ValueError) and "vehicle.m" in str(e.value)
    sc = scenario_dict("hover_f450")
    sc["sim"]["dtt"] = 0.1
    with pytest.raises(quadbatch.ScenarioError) as e:
        quadbatch.Sim(sc, drones=2, backend="cpu")
    assert "dtt" in str(e.value)
    with pytest.raises(quadbatch.InvalidParameterError) as e:
        quadbatch.Sim(SCENARIOS / "hover_f450.toml", drones=2, backend="fast")
    assert e.value.field == "backend"
    with pytest.raises(quadbatch.InvalidParameterError) as e:
        quadbatch.Sim(SCENARIOS / "hover_f450.toml", drones=2, actions="thrust")
    assert e.value.field == "actions"
    with pytest.raises(quadbatch.FileError) as e:
        quadbatch.Sim(tmp_path / "missing.toml")
    assert e.value.path.endswith("missing.toml")
    with pytest.raises(quadbatch.QuadbatchError):
        quadbatch.Sim("[sim]\nmodel = 3\n")
    with pytest.raises(quadbatch.InvalidParameterError):
        quadbatch.Sim(12345)
    with pytest.raises(quadbatch.InvalidParameterError):
        quadbatch.Sim({"sim": {"dt": float("nan")}})
    with pytest.raises(quadbatch.QuadbatchError):
        quadbatch.Sim(SCENARIOS / "hover_f450.toml", drones=0, backend="cpu")
    with pytest.raises(OverflowError):
        quadbatch.Sim(SCENARIOS / "hover_f450.toml", drones=-1, backend="cpu")


def test_two_sims_in_two_threads_run_at_once():
    """Each step releases the GIL: calls of two threads overlap in time (impossible if one
    held the GIL for its whole call), and each thread's results are those of running alone."""
    sc = short_hover(duration=2.0)
    spans: dict[int, list[tuple[float, float]]] = {0: [], 1: []}
    sims = [quadbatch.Sim(sc, drones=20_000, backend="cpu", seed=s) for s in (1, 2)]

    def fly(k: int) -> None:
        for _ in range(15):
            t0 = time.perf_counter()
            sims[k].step()
            spans[k].append((t0, time.perf_counter()))

    threads = [threading.Thread(target=fly, args=(k,)) for k in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    overlap = any(a0 < b1 and b0 < a1 for a0, a1 in spans[0] for b0, b1 in spans[1])
    assert overlap, "no two step calls of the two threads overlapped"
    for k, s in enumerate((1, 2)):
        alone = quadbatch.Sim(sc, drones=20_000, backend="cpu", seed=s)
        for _ in range(15):
            alone.step()
        assert np.array_equal(alone.state, sims[k].state)


def test_outcomes_dict():
    sim = quadbatch.Sim(short_hover(), drones=8, backend="cpu")
    sim.step()
    o = sim.outcomes()
    assert set(o) == {"drone", "status", "event_step", "rms_error", "max_error", "max_tilt"}
    assert list(o["drone"]) == list(range(8))
    assert (o["max_error"] >= o["rms_error"]).all()
