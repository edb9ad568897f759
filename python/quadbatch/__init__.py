"""quadbatch from Python: batched quadrotor simulation on the f32 SIMD CPU engine, the WGSL
kernels (any wgpu adapter) or the f64 reference.

- :class:`Sim`: the stepping API. A scenario's drones held on one engine, advanced one control
  period per ``step(actions)``; ``state``, ``status`` and ``event_step`` are read-only NumPy views
  of the engine's memory (no copy), updated in place by each call.
- :class:`VecEnv` / :class:`Env`: Gymnasium environments (``quadbatch.env``), one control period
  per step, actions scaled to ``[-1, 1]``.
- :func:`run_study` / :func:`open_study`: Monte Carlo studies (the files of ``quadbatch run``) as
  a dict and Arrow tables (``quadbatch.study``).

Units are SI throughout: m, m/s, rad, rad/s, N, s. Frames: model A's NED inertial and FRD body
frames unless a call says otherwise (the environments also offer an ENU / FLU view).

Every error is a :class:`QuadbatchError` (a ``ValueError``) carrying the library's one-line
message that names the field; Ctrl-C stops a long call with ``KeyboardInterrupt``.
"""

from __future__ import annotations

import os as _os

from . import _quadbatch

# Headless Vulkan: the variable the command-line binary sets first thing in main, set here
# before the first GPU instance exists (without a valid XDG_RUNTIME_DIR Mesa's device-select
# layer has nothing to choose by); never overrides the user's own.
_env = _quadbatch._headless_vulkan_env()
if _env is not None:
    _os.environ.setdefault(*_env)

from ._quadbatch import (  # noqa: E402
    ACTION_DIM,
    OBS_DIM,
    BackendUnavailableError,
    BatchTooLargeError,
    FileError,
    GpuError,
    InvalidParameterError,
    LengthMismatchError,
    QuadbatchError,
    ScenarioError,
    Sim,
    StudyError,
    __version__,
    gpu_available,
    status_names,
)
from .study import Study, open_study, run_study  # noqa: E402

STATUS_NAMES: tuple[str, ...] = tuple(status_names())
"""Status names in code order: ``STATUS_NAMES[sim.status[i]]`` is drone ``i``'s."""


def __getattr__(name: str):
    # The Gymnasium environments import gymnasium only when asked for.
    if name in ("VecEnv", "Env", "OBSERVATION_FIELDS"):
        from . import env

        return getattr(env, name)
    raise AttributeError(f"module 'quadbatch' has no attribute {name!r}")


__all__ = [
    "ACTION_DIM",
    "OBS_DIM",
    "OBSERVATION_FIELDS",
    "STATUS_NAMES",
    "BackendUnavailableError",
    "BatchTooLargeError",
    "Env",
    "FileError",
    "GpuError",
    "InvalidParameterError",
    "LengthMismatchError",
    "QuadbatchError",
    "ScenarioError",
    "Sim",
    "Study",
    "StudyError",
    "VecEnv",
    "__version__",
    "gpu_available",
    "open_study",
    "run_study",
    "status_names",
]
