"""Type stubs of the compiled extension ``quadbatch._quadbatch`` (units SI; frames NED / FRD)."""

from __future__ import annotations

import os
from typing import Any, Callable

import numpy as np
import numpy.typing as npt

__version__: str
OBS_DIM: int
"""Values per drone of an environment observation (16)."""
ACTION_DIM: int
"""Values per drone of an action (4)."""
_NAME_LEN: int
"""Characters of the longest status name: the width of ``info["status"]``'s ``str`` dtype."""

class QuadbatchError(ValueError):
    """Base of every quadbatch error: the library's one-line message, naming the field."""

    field: str | None
    """The field at fault (a scenario path such as ``vehicle.m.max``, ``actions``), if any."""
    path: str | None
    """The file or folder involved, if any."""

class InvalidParameterError(QuadbatchError):
    """A parameter, state, action or setting failed validation."""

class LengthMismatchError(QuadbatchError):
    """Two lengths that must match do not."""

class ScenarioError(QuadbatchError):
    """A scenario has an unknown key or a value of the wrong type (``field``: its path)."""

class StudyError(QuadbatchError):
    """A study folder cannot be used as asked (in use, incomplete, not matching its summary)."""

class BackendUnavailableError(QuadbatchError):
    """The requested engine or GPU adapter is not available on this machine."""

class BatchTooLargeError(QuadbatchError):
    """The batch does not fit the machine's or the device's memory."""

class GpuError(QuadbatchError):
    """The GPU reported an error (validation, out of memory, device lost)."""

class FileError(QuadbatchError):
    """Reading or writing a file failed, or a JSON file did not parse."""

def status_names() -> list[str]:
    """Status names in code order: ``active`` (0), ``diverged``, ``ground``, ``tilt``,
    ``position_error``, ``pitch_guard``, ``success`` (6)."""

def gpu_available() -> bool:
    """Whether the GPU engine can run here (any wgpu adapter, software ones too)."""

class Sim:
    """The stepping API: ``drones`` drones of ``scenario`` held on one engine, advanced one
    control period (``control_period`` [s], ``steps_per_period`` physics steps of ``dt``) per
    :meth:`step`.

    Args:
        scenario: a path (``str`` or ``os.PathLike``), TOML text (a ``str`` with a newline or
            ``=``), or a dict of the TOML's tables.
        drones: drones in the batch (the scenario's ``sim.drones`` when None).
        seed: seed (the scenario's ``sim.seed`` when None); episode ``e`` of drone ``i`` is a pure
            function of (seed, i, e), and episode 0 is drone ``i`` of ``quadbatch run``.
        backend: ``"auto"`` (a hardware GPU adapter, else the CPU engine), ``"gpu"`` (any
            adapter), ``"cpu"`` (f32 SIMD twin), ``"reference"`` (f64).
        actions: what :meth:`step` takes per drone (4 values): ``"builtin"`` (nothing: the
            scenario's own controller), ``"motors"`` (speeds [rad/s], model B thrusts [N]),
            ``"thrust_rates"`` (collective thrust [N], FRD body rates p, q, r [rad/s]),
            ``"velocity"`` (NED velocity [m/s], yaw [rad]), ``"position"`` (NED position [m],
            yaw [rad]).
        first_drone: global index of the first drone (several batches of one study).
        adapter: GPU adapter name (substring).

    The engine runs with the GIL released: two Sims in two threads run at the same time.
    """

    def __init__(
        self,
        scenario: str | os.PathLike[str] | dict[str, Any],
        drones: int | None = None,
        seed: int | None = None,
        backend: str = "auto",
        actions: str = "builtin",
        first_drone: int = 0,
        adapter: str | None = None,
    ) -> None: ...
    def step(self, actions: npt.ArrayLike | None = None) -> None:
        """One control period of every flying drone. ``actions``: float32 ``(N, 4)`` (or
        ``(N * 4,)``), drone-major, in the units of :attr:`action_fields`; read in place when
        float32 and C-contiguous, else converted once. Stopped drones ignore theirs. None for
        ``"builtin"``. Raises :class:`InvalidParameterError` naming ``actions[k]`` for a
        non-finite value."""
    def reset(self, mask: npt.ArrayLike | None = None) -> None:
        """Starts the drones where ``mask`` (bool, ``(N,)``) is true again with the draws of their
        next episode; every drone when None. The others go on untouched."""
    def reset_stopped(self) -> int:
        """Resets every stopped drone; returns how many."""
    @property
    def state(self) -> npt.NDArray[np.float32]:
        """``(N, state_dim)`` float32, read-only view of the engine's buffer (no copy), the
        model's own layout and units (:attr:`state_names`); updated in place by every
        :meth:`step` / :meth:`reset`: copy it to keep a value."""
    @property
    def status(self) -> npt.NDArray[np.uint32]:
        """``(N,)`` status codes, read-only view: 0 (``active``) while flying, else why the drone
        stopped (``STATUS_NAMES[code]``); 6 (``success``) after the whole duration."""
    @property
    def event_step(self) -> npt.NDArray[np.uint32]:
        """``(N,)`` physics steps flown in the current episode, read-only view: for a stopped
        drone the step of its event (or the episode's length)."""
    @property
    def episodes(self) -> npt.NDArray[np.uint32]:
        """``(N,)`` episode counter of each drone (0 until its first reset), read-only view."""
    def outcomes(self) -> dict[str, npt.NDArray[Any]]:
        """Each drone's outcome of its current episode so far: ``drone`` (global index),
        ``status`` (code), ``event_step``, ``rms_error`` [m], ``max_error`` [m], ``max_tilt``
        [rad]."""
    @property
    def num_drones(self) -> int:
        """Drones in the batch (N)."""
    def __len__(self) -> int: ...
    @property
    def state_dim(self) -> int:
        """Values per drone in :attr:`state` (12 for models A and B, 13 for Q)."""
    @property
    def state_names(self) -> list[str]:
        """Names (with units) of the state's columns."""
    @property
    def model(self) -> str:
        """The model: ``a``, ``b`` or ``q``."""
    @property
    def engine(self) -> str:
        """The engine that runs: ``reference``, ``cpu`` or ``gpu``."""
    @property
    def description(self) -> str:
        """One line saying what runs the numbers and, for ``auto``, why."""
    @property
    def actions(self) -> str:
        """The action kind :meth:`step` takes."""
    @property
    def action_fields(self) -> list[str]:
        """What each of the 4 action values is, with its unit (empty for ``builtin``)."""
    @property
    def dt(self) -> float:
        """Physics step [s] (``sim.dt``)."""
    @property
    def control_rate(self) -> float:
        """Control periods per simulated second [Hz] (``sim.control_rate``)."""
    @property
    def control_period(self) -> float:
        """Simulated time one :meth:`step` advances [s]."""
    @property
    def steps_per_period(self) -> int:
        """Physics steps per control period (run inside the engine, per call)."""
    @property
    def episode_steps(self) -> int:
        """Physics steps of a whole episode (``sim.duration / sim.dt``)."""
    @property
    def episode_periods(self) -> int:
        """Control periods of a whole episode."""
    @property
    def periods(self) -> int:
        """Calls of :meth:`step` so far."""
    @property
    def seed(self) -> int:
        """The batch's seed."""

class _EnvCore:
    """Batched core of ``quadbatch.VecEnv`` / ``Env`` (use those)."""

    def __init__(
        self,
        scenario: str | os.PathLike[str] | dict[str, Any],
        num_envs: int | None = None,
        seed: int | None = None,
        backend: str = "auto",
        actions: str = "thrust_rates",
        frame: str = "ned",
        autoreset: str = "next_step",
        adapter: str | None = None,
    ) -> None: ...
    def reset(
        self, seed: int | None = None, seeds: list[int] | None = None
    ) -> npt.NDArray[np.float32]:
        """New episodes: a batch drawn from ``seed``, env ``i`` from ``seeds[i]``, or (neither)
        each drone's next episode; the observations ``(N, 16)``."""
    def step(
        self, actions: npt.ArrayLike, want_post: bool = False
    ) -> tuple[
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.bool_],
        npt.NDArray[np.bool_],
        npt.NDArray[np.uint32],
        npt.NDArray[np.float32] | None,
        npt.NDArray[np.bool_] | None,
        npt.NDArray[np.uint32] | None,
    ]:
        """One control period: ``(obs, reward, terminated, truncated, names, final_obs, reset,
        status)``; ``names`` holds the status names' UCS-4 code points (view it as the names'
        ``str`` dtype), ``reset`` / ``status`` are None when no drone was reset."""
    def sim_state(self) -> npt.NDArray[np.float32]: ...
    def setpoints(self) -> npt.NDArray[np.float64]: ...
    @property
    def num_envs(self) -> int: ...
    @property
    def info(self) -> dict[str, Any]: ...

def _run_study(
    scenario: str | os.PathLike[str] | dict[str, Any],
    out: str,
    drones: int | None = None,
    seed: int | None = None,
    backend: str | None = None,
    overwrite: bool = False,
    adapter: str | None = None,
    progress: Callable[[int, int], Any] | None = None,
    shard: tuple[int, int] | None = None,
) -> str: ...
def _headless_vulkan_env() -> tuple[str, str] | None: ...
