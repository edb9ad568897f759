"""run_study / open_study: the CLI's files, Arrow tables, shards, errors, Ctrl-C."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.dataset as pads
import pytest

import quadbatch
from conftest import ROOT, SCENARIOS, short_hover


def test_study_files_and_tables(tmp_path):
    out = tmp_path / "study"
    seen = []
    s = quadbatch.run_study(
        SCENARIOS / "robustness_f450.toml", drones=500, backend="cpu", out=out,
        progress=lambda done, n: seen.append((done, n)),
    )
    assert {p.name for p in out.iterdir()} >= {"summary.json", "outcomes.parquet", "run.json"}
    assert s.summary["drones"] == 500 and s.summary["study"]["engine"] == "cpu"
    counts = s.summary["status_counts"]
    t = s.outcomes
    assert isinstance(t, pa.Table) and t.num_rows == 500
    df = t.to_pandas()
    assert df["index"].tolist() == list(range(500))
    assert (df["status"] == "success").sum() == counts.get("success", 0)
    k = counts.get("success", 0)
    assert s.success_probability == pytest.approx(k / 500, abs=0)
    lo, hi = s.success_interval
    assert lo <= s.success_probability <= hi
    assert s.trajectories is None
    assert s.run["engine"] == "cpu"
    assert all(n == 500 for _, n in seen)
    # Opened again from the folder: the same summary.
    assert quadbatch.open_study(out).summary == s.summary
    # The folder has results: a second run needs overwrite.
    with pytest.raises(quadbatch.StudyError):
        quadbatch.run_study(SCENARIOS / "robustness_f450.toml", drones=10, backend="cpu", out=out)


def test_temporary_study_lives_with_its_object():
    s = quadbatch.run_study(short_hover(), drones=20, backend="cpu")
    path = s.path
    assert (path / "summary.json").is_file()
    del s
    assert not path.exists()


@pytest.mark.skipif(
    not os.environ.get("QUADBATCH_BIN"),
    reason="QUADBATCH_BIN (a quadbatch binary of this checkout) not set; .ci/run sets it",
)
def test_same_bits_as_the_command_line(tmp_path, backend):
    n = 2000 if backend != "reference" else 50
    scen = SCENARIOS / "robustness_f450.toml"
    py = quadbatch.run_study(scen, drones=n, backend=backend, out=tmp_path / "py")
    subprocess.run(
        [os.environ["QUADBATCH_BIN"], "run", str(scen), "--drones", str(n), "--backend",
         backend, "--out", str(tmp_path / "cli"), "--quiet"],
        check=True,
    )
    for f in ("summary.json", "outcomes.parquet"):
        assert (tmp_path / "cli" / f).read_bytes() == (py.path / f).read_bytes(), f


def test_shards_and_trajectories(tmp_path):
    sc = short_hover(duration=0.4)
    sc["record"] = {"every": 20, "fields": ["state", "setpoint"]}
    whole = quadbatch.run_study(sc, drones=30, backend="cpu", out=tmp_path / "whole")
    for k in range(3):
        quadbatch.run_study(sc, drones=30, backend="cpu", out=tmp_path / f"shard-{k}", shard=(k, 3))
    one = whole.trajectories
    assert isinstance(one, pads.Dataset)
    shards = quadbatch.open_study(tmp_path / "whole", trajectories_from=tmp_path)
    assert len(shards.trajectory_files()) == 3
    a = one.to_table().to_pandas().sort_values(["step", "drone"]).reset_index(drop=True)
    b = shards.trajectories.to_table().to_pandas().sort_values(["step", "drone"])
    b = b.reset_index(drop=True)
    assert a.shape[0] == 30 * 10 and sorted(a["drone"].unique()) == list(range(30))
    assert a.equals(b[a.columns])
    with pytest.raises(quadbatch.StudyError):
        quadbatch.open_study(tmp_path)  # shard folders, no merged summary


def test_errors(tmp_path):
    with pytest.raises(quadbatch.StudyError):
        quadbatch.open_study(tmp_path)
    with pytest.raises(quadbatch.InvalidParameterError) as e:
        quadbatch.run_study(short_hover(), drones=10, backend="quantum")
    assert e.value.field == "backend"
    with pytest.raises(quadbatch.QuadbatchError):
        quadbatch.run_study(short_hover(), drones=10, backend="cpu", shard=(3, 3))


def test_keyboard_interrupt_stops_a_study(tmp_path):
    """Ctrl-C during run_study raises KeyboardInterrupt long before the study would end, and
    leaves the folder's earlier results as they were, with no staging folder."""
    out = tmp_path / "s"
    quadbatch.run_study(short_hover(), drones=10, backend="cpu", out=out)
    before = (out / "summary.json").read_bytes()
    # About 2e9 drone-steps: minutes on two cores.
    big = short_hover(duration=10.0, control_rate=500.0, dt=0.001)
    main = threading.main_thread().ident
    timer = threading.Timer(1.0, lambda: signal.pthread_kill(main, signal.SIGINT))
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            quadbatch.run_study(big, drones=200_000, backend="cpu", out=out, overwrite=True)
    finally:
        timer.cancel()
    assert (out / "summary.json").read_bytes() == before
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".quadbatch.lock")) == [
        "outcomes.parquet", "run.json", "summary.json",
    ]
    # The folder is free again.
    quadbatch.run_study(short_hover(), drones=10, backend="cpu", out=out, overwrite=True)


def test_progress_exception_stops_the_study(tmp_path):
    def stop(done, n):
        raise RuntimeError("enough")

    with pytest.raises(RuntimeError, match="enough"):
        quadbatch.run_study(
            short_hover(duration=10.0, control_rate=500.0, dt=0.001), drones=100_000,
            backend="cpu", out=tmp_path / "p", progress=stop,
        )
    assert not (tmp_path / "p" / "summary.json").exists()
