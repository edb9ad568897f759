"""Monte Carlo studies from Python: :func:`run_study` runs one (the files of ``quadbatch run``:
``summary.json``, ``outcomes.parquet``, ``run.json``, and ``trajectories.parquet`` or
``trajectories.npz`` with a ``[record]`` section), :func:`open_study` reads a study folder, a
merged one, or the shard folders of one, as :class:`Study`."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

from . import _quadbatch


class Study:
    """A study folder, read lazily.

    Attributes:
        path: the folder.
        summary: ``summary.json`` as a dict (success probability with its Wilson 95 % interval
            under ``success_probability``, ``status_counts``, metrics [m, rad], sensitivity).
    """

    def __init__(self, path: str | os.PathLike[str], _tmp: Any = None) -> None:
        self.path = Path(path)
        # A temporary folder of run_study(out=None) lives as long as this object.
        self._tmp = _tmp
        summary = self.path / "summary.json"
        shards = sorted(self.path.glob("shard-*/summary.json"))
        if summary.is_file():
            text = summary.read_text()
        elif shards:
            raise _quadbatch.StudyError(
                f"{self.path}: holds shard folders but no merged summary.json: run `quadbatch "
                f"merge {self.path}/merged {self.path}/shard-*` and open the merged folder, "
                "passing this folder as trajectories_from"
            )
        else:
            raise _quadbatch.StudyError(
                f"{self.path}: no summary.json: not a study folder, or its run has not completed"
            )
        try:
            self.summary: dict[str, Any] = json.loads(text)
        except json.JSONDecodeError as e:
            raise _quadbatch.FileError(f"{summary}: {e}") from None
        self._trajectory_roots = [self.path]

    @property
    def run(self) -> dict[str, Any]:
        """``run.json``: engine, adapter, threads, drone range, timings (absent after merge)."""
        p = self.path / "run.json"
        return json.loads(p.read_text()) if p.is_file() else {}

    @property
    def success_probability(self) -> float:
        """The estimated success probability (``summary["success_probability"]["estimate"]``)."""
        return float(self.summary["success_probability"]["estimate"])

    @property
    def success_interval(self) -> tuple[float, float]:
        """Its Wilson 95 % interval ``(low, high)``."""
        sp = self.summary["success_probability"]
        return float(sp["ci95"][0]), float(sp["ci95"][1])

    @property
    def outcomes(self):
        """``outcomes.parquet`` as a ``pyarrow.Table`` (one row per drone, with its draws);
        ``.to_pandas()`` gives a DataFrame."""
        import pyarrow.parquet as pq

        return pq.read_table(self.path / "outcomes.parquet")

    def trajectory_files(self) -> list[Path]:
        """The ``trajectories.parquet`` files of the folder, or else of its ``shard-*`` folders
        (each shard's file holds its own drones under their global indices)."""
        files: list[Path] = []
        for root in self._trajectory_roots:
            own = root / "trajectories.parquet"
            files += [own] if own.is_file() else sorted(root.glob("shard-*/trajectories.parquet"))
        return files

    @property
    def trajectories(self):
        """A ``pyarrow.dataset.Dataset`` over :meth:`trajectory_files` (``.to_table()``,
        filters, ``.to_pandas()``), or None when the study recorded no Parquet trajectories
        (see :attr:`trajectories_npz` for ``format = "npy"``)."""
        import pyarrow.dataset as ds

        files = self.trajectory_files()
        if not files:
            return None
        return ds.dataset([str(f) for f in files], format="parquet")

    @property
    def trajectories_npz(self):
        """``trajectories.npz`` (``format = "npy"``) opened with ``numpy.load``, or None."""
        import numpy as np

        p = self.path / "trajectories.npz"
        return np.load(p) if p.is_file() else None

    def __repr__(self) -> str:
        lo, hi = self.success_interval
        return (
            f"quadbatch.Study({str(self.path)!r}: success {self.success_probability:.4f} "
            f"[{lo:.4f}, {hi:.4f}])"
        )


def run_study(
    scenario: Any,
    drones: int | None = None,
    seed: int | None = None,
    backend: str | None = None,
    out: str | os.PathLike[str] | None = None,
    *,
    overwrite: bool = False,
    adapter: str | None = None,
    progress: Callable[[int, int], Any] | None = None,
    shard: tuple[int, int] | None = None,
) -> Study:
    """Runs a Monte Carlo study of ``scenario`` (path, TOML text or dict) as ``quadbatch run``
    does and returns it as a :class:`Study`.

    Args:
        drones: drones of the study (the scenario's ``sim.drones`` when None).
        seed: seed (the scenario's ``sim.seed`` when None).
        backend: ``"auto"``, ``"gpu"``, ``"cpu"``, ``"reference"`` (the scenario's
            ``sim.backend`` when None).
        out: the study folder (created; locked while the run writes); a temporary folder that
            lives as long as the returned Study when None.
        overwrite: replace the folder's earlier results (only once the new ones are complete).
        progress: called about every 50 ms with ``(drones_done, drones)``; an exception it raises
            stops the run.
        shard: ``(k, M)``: only the k-th of M contiguous slices of the drones (``--shard k/M``),
            to merge with ``quadbatch merge``.

    The files are the same bits as the command line's for the same scenario, drones, seed and
    engine. Ctrl-C (``KeyboardInterrupt``) stops the run within a slice of drones and leaves the
    folder as it was.
    """
    tmp = None
    if out is None:
        tmp = tempfile.TemporaryDirectory(prefix="quadbatch-study-")
        out = Path(tmp.name) / "study"
    _quadbatch._run_study(
        scenario,
        os.fspath(out),
        drones=drones,
        seed=seed,
        backend=backend,
        overwrite=overwrite,
        adapter=adapter,
        progress=progress,
        shard=shard,
    )
    return Study(out, _tmp=tmp)


def open_study(
    path: str | os.PathLike[str], *, trajectories_from: str | os.PathLike[str] | None = None
) -> Study:
    """Opens a study folder written by ``quadbatch run`` / ``merge`` or :func:`run_study`.

    ``trajectories_from``: a folder whose ``shard-*`` folders hold the recorded trajectories of
    a merged study (``merge`` does not copy them), read as one dataset.
    """
    s = Study(path)
    if trajectories_from is not None:
        s._trajectory_roots = [Path(trajectories_from)]
    return s
