"""Gymnasium environments over the stepping API: :class:`VecEnv` (a batched
``gymnasium.vector.VectorEnv``, one engine call per step for every environment) and :class:`Env`
(one drone, a ``gymnasium.Env``).

One ``step`` is one control period of the scenario (``1 / control_rate`` seconds, the scenario's
``sim.control_rate``); the engine integrates ``steps_per_period`` physics steps of ``sim.dt``
inside it, with the scenario's vehicles, rotor spread, faults, wind, gusts, impulses and motor
lag, and its outcome checks.

Observation (16 float32 values per drone, ``OBSERVATION_FIELDS``)
    ``x, y, z`` position [m]; ``vx, vy, vz`` velocity [m/s]; ``qx, qy, qz, qw`` attitude, a unit
    quaternion rotating body vectors into the inertial frame, scalar last, sign chosen with
    ``qw >= 0``; ``p, q, r`` body rates [rad/s]; ``ex, ey, ez`` setpoint error, the task's
    setpoint minus the position [m]. ``frame="ned"`` (default): inertial NED (z down), body
    FRD, model A's frames. ``frame="enu"``: inertial ENU (z up), body FLU: ``(x, y, z)_enu =
    (y, x, -z)_ned``, body rates ``(p, -q, -r)``.

    The setpoint is the one the engine's outcome checks measure: the hover point, the step
    task's point in effect, or the current waypoint (advanced, as the engine does at each control
    tick, once the drone is within the acceptance radius); for an open-loop scenario the
    episode's start position.

Actions (4 float32 values per drone in ``[-1, 1]``, clipped), by ``actions=``
    - ``"motors"``: motor ``k`` command ``w_min + (a_k + 1) / 2 (w_max - w_min)``, the scenario's
      actuator limits [rad/s] (model B: rotor thrusts [N]).
    - ``"thrust_rates"`` (default): collective thrust ``(a_0 + 1) m g`` [N] of the nominal
      vehicle (``a_0 = 0`` hovers it), body rates ``a_1..3 * max_rate`` [rad/s]
      (``controller.gains.max_rate``), tracked by the built-in rate loop.
    - ``"velocity"``: velocity setpoint ``a_0..2 * max_velocity`` [m/s] in the env's frame, yaw
      ``a_3 * pi`` [rad] (ENU: from east, counter-clockwise), through the built-in velocity,
      attitude and rate loops.
    - ``"position"``: position setpoint ``setpoint + a_0..2 * max_position_error`` [m], an
      offset from the task's setpoint in the env's frame (``outcome.max_position_error``), yaw as
      for velocity; the whole built-in cascade.
    - ``"builtin"``: the scenario's own controller; actions are ignored (baselines).

Reward (default, per control period)
    ``1 - min(|e| / max_position_error, 1)``, ``|e|`` the distance to the setpoint [m] after the
    period: 1 on the setpoint, 0 at the outcome check's limit; 0 on the step that terminates.
    Staying up earns reward, so a crash forfeits the rest of the episode. Pass
    ``reward_fn(obs, actions, terminated, truncated) -> (N,)`` to replace it; it gets the batched
    observations after the period (before any autoreset), the actions as given, and the flags.

Episode ends
    ``terminated``: an outcome check stopped the drone (``diverged``, ``ground``, ``tilt``,
    ``position_error``, ``pitch_guard``); ``truncated``: it flew the scenario's ``sim.duration``.
    ``info["status"]`` holds each drone's status name after the step (``quadbatch.STATUS_NAMES``).

Reproducibility
    ``reset(seed=s)`` draws a new batch from seed ``s``: the same seed gives the same bits on the
    same engine. ``reset(seed=[s_0, ..., s_N-1])`` gives env ``i`` a seed of its own: it flies
    drone 0 of the scenario seeded ``s_i``, the same bits wherever it sits in the batch and
    whatever the other seeds (and ``Env`` reset with ``s_i``), in this episode and in every
    later one. ``reset()`` without a seed starts every drone's next episode (a pure function of
    seed, drone and episode); an autoreset does the same for one drone.
"""

from __future__ import annotations

import numbers
from typing import Any, Callable

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _quadbatch
from ._quadbatch import OBS_DIM

OBSERVATION_FIELDS: tuple[str, ...] = (
    "x", "y", "z", "vx", "vy", "vz", "qx", "qy", "qz", "qw", "p", "q", "r", "ex", "ey", "ez",
)
"""Names of the observation's 16 values, in order (units and frames: module docstring)."""

_NAMES = np.array(_quadbatch.status_names())
# The engine core writes the status names as this dtype's bytes (UCS-4, the longest name's
# width), so that `info["status"]` is one view per step, not an indexing of strings.
_NAME_DTYPE = np.dtype(("U", _quadbatch._NAME_LEN))

# Bounds of the observation space: the quaternion's components in [-1, 1], every other value
# any finite float32 (a stopped drone keeps its last finite state).
_OBS_LOW = np.full(OBS_DIM, -np.finfo(np.float32).max, dtype=np.float32)
_OBS_LOW[6:10] = -1.0

RewardFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], Any]


def _mode(autoreset_mode: AutoresetMode | str) -> AutoresetMode:
    if isinstance(autoreset_mode, AutoresetMode):
        mode = autoreset_mode
    else:
        # "next_step", "NEXT_STEP", "next-step" or the enum's value "NextStep".
        key = str(autoreset_mode).lower().replace("_", "").replace("-", "")
        mode = {m.value.lower(): m for m in AutoresetMode}.get(key)
    if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
        raise _quadbatch.InvalidParameterError(
            f"invalid `autoreset_mode` = {autoreset_mode}: expected AutoresetMode.NEXT_STEP or "
            "AutoresetMode.SAME_STEP"
        )
    return mode


def _seed(seed: Any) -> int | None:
    if seed is None:
        return None
    if not isinstance(seed, numbers.Integral):
        raise _quadbatch.InvalidParameterError(
            f"invalid `seed` = {seed!r}: expected an int >= 0, a list of them (one per env), "
            "or None"
        )
    seed = int(seed)
    if seed < 0 or seed >= 2**64:
        raise _quadbatch.InvalidParameterError(
            f"invalid `seed` = {seed}: expected 0 <= seed < 2**64"
        )
    return seed


def _seeds(seed: Any, num_envs: int) -> tuple[int | None, list[int] | None]:
    """``(seed, None)`` for one seed (or None), ``(None, seeds)`` for one seed per env."""
    if not isinstance(seed, (list, tuple, np.ndarray)):
        return _seed(seed), None
    seeds = list(seed.ravel()) if isinstance(seed, np.ndarray) else list(seed)
    if len(seeds) != num_envs:
        raise _quadbatch.InvalidParameterError(
            f"invalid `seed` = a list of {len(seeds)}: expected one seed per env ({num_envs})"
        )
    out = []
    for k, s in enumerate(seeds):
        if s is None:
            raise _quadbatch.InvalidParameterError(
                f"invalid `seed[{k}]` = None: a list of seeds needs an int for every env "
                "(reset(seed=None) starts every env's next episode)"
            )
        try:
            out.append(_seed(s))
        except _quadbatch.InvalidParameterError as e:
            raise _quadbatch.InvalidParameterError(
                str(e).replace("`seed`", f"`seed[{k}]`", 1)
            ) from None
    return None, out


class VecEnv(VectorEnv):
    """``num_envs`` drones of ``scenario`` as a Gymnasium vector environment (see the module
    docstring for observations, actions, reward and episode ends).

    Args:
        scenario: path of a scenario file, TOML text, or a dict of its tables.
        num_envs: drones (the scenario's ``sim.drones`` when None).
        seed: seed of the first ``reset()`` without one (the scenario's ``sim.seed`` when None).
        backend: ``"auto"`` (a hardware GPU, else the CPU), ``"gpu"``, ``"cpu"``, ``"reference"``.
        actions: ``"thrust_rates"``, ``"motors"``, ``"velocity"``, ``"position"``, ``"builtin"``.
        frame: ``"ned"`` (NED / FRD) or ``"enu"`` (ENU / FLU) for observations and actions.
        autoreset_mode: ``AutoresetMode.NEXT_STEP`` (default) or ``SAME_STEP``, with
            Gymnasium's semantics (``info["final_obs"]`` for same-step).
        reward_fn: replaces the default reward, called on the batched arrays.
        adapter: GPU adapter name (substring) for ``gpu`` and ``auto``.
    """

    def __init__(
        self,
        scenario: Any,
        num_envs: int | None = None,
        *,
        seed: int | None = None,
        backend: str = "auto",
        actions: str = "thrust_rates",
        frame: str = "ned",
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        reward_fn: RewardFn | None = None,
        adapter: str | None = None,
    ) -> None:
        mode = _mode(autoreset_mode)
        self._core = _quadbatch._EnvCore(
            scenario,
            num_envs=num_envs,
            seed=_seed(seed),
            backend=backend,
            actions=actions,
            frame=frame,
            autoreset="same_step" if mode == AutoresetMode.SAME_STEP else "next_step",
            adapter=adapter,
        )
        self._reward_fn = reward_fn
        self._same_step = mode == AutoresetMode.SAME_STEP
        self.sim_info: dict[str, Any] = self._core.info
        """The batch's conditions: ``dt`` [s], ``control_rate`` [Hz], ``steps_per_period``,
        ``episode_periods``, ``model``, ``engine``, ``description``, ``actions``,
        ``action_fields``, the action scales and ``task``."""
        self.num_envs = self._core.num_envs
        self.dt: float = self.sim_info["dt"]
        """Physics step [s] (``sim.dt``)."""
        self.control_rate: float = self.sim_info["control_rate"]
        """Environment steps per simulated second [Hz] (``sim.control_rate``)."""
        self.metadata = {
            "autoreset_mode": mode,
            "render_modes": [],
            "render_fps": self.control_rate,
        }
        self.single_observation_space = gym.spaces.Box(_OBS_LOW, -_OBS_LOW, dtype=np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._ones = np.ones(self.num_envs, dtype=bool)

    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Every drone starts a new episode. ``seed``: an int draws a new batch from it (drone
        ``i`` of the scenario seeded so, as ``quadbatch run --seed``); a list of ``num_envs``
        ints gives env ``i`` its own seed ``seed[i]`` (it flies drone 0 of the scenario seeded
        so, in this episode and in every later one: the same seed gives the same bits whatever
        the env's place or the other seeds, and equals ``quadbatch.Env`` reset with it); None
        starts each drone's next episode. Returns ``(obs (N, 16), info)``."""
        one, each = _seeds(seed, self.num_envs)
        if one is not None:
            self._np_random, self._np_random_seed = gym.utils.seeding.np_random(one)
            self.action_space.seed(one)
        obs = self._core.reset(one, each)
        return obs, {}

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One control period of every drone with ``actions`` ``(N, 4)`` in ``[-1, 1]``; returns
        ``(obs, reward, terminated, truncated, info)``."""
        # One call steps the engine and computes observations, reward, flags, the status names
        # (after the step: a drone reset in this call is flying its new episode) and the
        # autoresets; `reset` and `status` (codes before the resets) are None when no drone
        # was reset.
        obs, reward, terminated, truncated, names, post, reset, status = self._core.step(
            actions, self._reward_fn is not None
        )
        info: dict[str, Any] = {"status": names.view(_NAME_DTYPE), "_status": self._ones}
        if self._reward_fn is not None:
            reward = np.asarray(
                self._reward_fn(post, np.asarray(actions), terminated, truncated),
                dtype=np.float32,
            ).reshape(self.num_envs)
            if reset is not None and not self._same_step:
                reward = np.where(reset, np.float32(0.0), reward)
        if self._same_step and reset is not None:
            final = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(reset):
                final[i] = post[i]
            info["final_obs"] = final
            info["_final_obs"] = reset
            info["final_info"] = {"status": np.where(reset, _NAMES[status], ""), "_status": reset}
            info["_final_info"] = reset
        return obs, reward, terminated, truncated, info

    def setpoints(self) -> np.ndarray:
        """Each drone's setpoint for the next period, NED [m], ``(N, 3)`` (a copy)."""
        return self._core.setpoints()

    def sim_state(self) -> np.ndarray:
        """The engine's state of each drone in the model's own layout, ``(N, state_dim)``."""
        return self._core.sim_state()

    def __repr__(self) -> str:
        return (
            f"quadbatch.VecEnv({self.num_envs} envs, {self.sim_info['actions']}, "
            f"{self.sim_info['description']})"
        )


class Env(gym.Env):
    """One drone of ``scenario`` as a ``gymnasium.Env``: the spaces, scaling, reward and episode
    ends of :class:`VecEnv` (module docstring), without autoreset. It flies drone 0 of the
    scenario seeded ``seed`` (its draws: vehicle, faults, initial state, noise), the drone that
    env ``i`` of a :class:`VecEnv` reset with ``seed[i]`` equal to that seed flies. ``backend``:
    ``"cpu"`` (default), ``"reference"``, ``"gpu"`` or ``"auto"``."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        scenario: Any,
        *,
        seed: int | None = None,
        backend: str = "cpu",
        actions: str = "thrust_rates",
        frame: str = "ned",
        reward_fn: RewardFn | None = None,
        adapter: str | None = None,
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None:
            raise _quadbatch.InvalidParameterError(
                f"invalid `render_mode` = {render_mode}: quadbatch.Env renders nothing"
            )
        self.render_mode = None
        self._vec = VecEnv(
            scenario,
            1,
            seed=seed,
            backend=backend,
            actions=actions,
            frame=frame,
            reward_fn=reward_fn,
            adapter=adapter,
        )
        self.sim_info = self._vec.sim_info
        self.dt = self._vec.dt
        self.control_rate = self._vec.control_rate
        self.metadata = {"render_modes": [], "render_fps": self.control_rate}
        self.observation_space = self._vec.single_observation_space
        self.action_space = self._vec.single_action_space

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        obs, _ = self._vec.reset(seed=seed)
        return obs[0], {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=np.float32).reshape(1, 4)
        obs, reward, terminated, truncated, info = self._vec.step(a)
        return (
            obs[0],
            float(reward[0]),
            bool(terminated[0]),
            bool(truncated[0]),
            {"status": str(info["status"][0])},
        )


ENV_ID = "quadbatch/Quadrotor-v0"
"""Gymnasium id of :class:`Env`: ``gymnasium.make(ENV_ID, scenario=...)``."""

if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point="quadbatch.env:Env", disable_env_checker=False)
