"""quadbatch.VecEnv and quadbatch.Env: spaces, scaling, frames, reward, terminations, both
autoreset modes with Gymnasium's semantics, reproducible resets, check_env."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import quadbatch
from conftest import short_hover

N = 16


def make(**kw) -> quadbatch.VecEnv:
    kw.setdefault("backend", "cpu")
    return quadbatch.VecEnv(kw.pop("scenario", short_hover()), num_envs=kw.pop("n", N), **kw)


def test_spaces_and_metadata():
    env = make()
    assert isinstance(env, gym.vector.VectorEnv)
    box = env.single_observation_space
    assert isinstance(box, gym.spaces.Box) and box.shape == (16,) and box.dtype == np.float32
    assert (box.low[6:10] == -1).all() and (box.high[6:10] == 1).all()
    assert np.isfinite(box.low).all() and np.isfinite(box.high).all()
    assert env.single_action_space == gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
    assert env.observation_space.shape == (N, 16) and env.action_space.shape == (N, 4)
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert make(autoreset_mode=AutoresetMode.SAME_STEP).metadata["autoreset_mode"] == (
        AutoresetMode.SAME_STEP
    )
    assert (env.control_rate, env.dt) == (50.0, 0.002)
    assert env.sim_info["steps_per_period"] == 10 and env.sim_info["episode_periods"] == 10
    obs, info = env.reset(seed=0)
    assert obs.shape == (N, 16) and obs.dtype == np.float32 and info == {}
    assert env.observation_space.contains(obs)
    with pytest.raises(quadbatch.InvalidParameterError):
        make(autoreset_mode=AutoresetMode.DISABLED)
    # The documented string forms.
    for name, mode in (("same_step", AutoresetMode.SAME_STEP), ("NextStep", AutoresetMode.NEXT_STEP)):
        assert make(autoreset_mode=name).metadata["autoreset_mode"] == mode
    for name in ("disabled", "sometimes"):
        with pytest.raises(quadbatch.InvalidParameterError, match="autoreset_mode"):
            make(autoreset_mode=name)
    with pytest.raises(quadbatch.InvalidParameterError):
        make(frame="nwu")


def test_observation_is_the_documented_view_of_the_state():
    env = make(actions="builtin")
    obs, _ = env.reset(seed=3)
    x = env.sim_state()  # model q: x y z vx vy vz qx qy qz qw p q r (NED, FRD)
    q = x[:, 6:10] * np.sign(x[:, 9:10])
    assert np.allclose(obs[:, 0:6], x[:, 0:6], atol=0, rtol=0)
    assert np.allclose(obs[:, 6:10], q / np.linalg.norm(q, axis=1, keepdims=True), atol=1e-6)
    assert np.array_equal(obs[:, 10:13], x[:, 10:13])
    sp = env.setpoints()
    assert np.allclose(sp, [0.0, 0.0, -10.0])
    assert np.allclose(obs[:, 13:16], (sp - x[:, 0:3].astype(np.float64)), atol=1e-5)
    # Bit for bit: the quaternion normalised in f64 as `q / |q|` is computed (one reciprocal
    # of the square root of ((x x + y y) + z z) + w w, then products), the error in f64, both
    # rounded to float32 once.
    for _ in range(3):
        q = x[:, 6:10].astype(np.float64)
        r = 1.0 / np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2]
                          + q[:, 3] * q[:, 3])
        q = q * r[:, None]
        q[q[:, 3] < 0] *= -1
        assert np.array_equal(obs[:, 6:10], q.astype(np.float32))
        e = (env.setpoints() - x[:, 0:3].astype(np.float64)).astype(np.float32)
        assert np.array_equal(obs[:, 13:16], e)
        obs, *_ = env.step(np.zeros((N, 4), np.float32))
        x = env.sim_state()


def rot(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def test_enu_flu_view():
    ned, enu = make(actions="builtin"), make(actions="builtin", frame="enu")
    a, _ = ned.reset(seed=5)
    b, _ = enu.reset(seed=5)
    for _ in range(3):
        a, *_ = ned.step(np.zeros((N, 4), np.float32))
        b, *_ = enu.step(np.zeros((N, 4), np.float32))
    t = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]])
    s = np.diag([1, -1, -1])
    for i in range(N):
        for k in (0, 3, 13):
            assert np.allclose(b[i, k:k + 3], t @ a[i, k:k + 3], atol=1e-6)
        assert np.allclose(b[i, 10:13], s @ a[i, 10:13], atol=1e-6)
        assert np.allclose(rot(b[i, 6:10]), t @ rot(a[i, 6:10]) @ s, atol=1e-5)
        assert b[i, 9] >= 0


def test_action_scaling_is_the_documented_one():
    sc = short_hover()
    for kind in ("motors", "thrust_rates", "velocity", "position"):
        env = make(actions=kind, scenario=sc)
        info = env.sim_info
        obs, _ = env.reset(seed=9)
        sp = env.setpoints()
        rng = np.random.default_rng(1)
        a = rng.uniform(-1.2, 1.2, (N, 4)).astype(np.float32)
        env.step(a)
        c = np.clip(a.astype(np.float64), -1, 1)
        if kind == "motors":
            u = info["motor_min"] + (c + 1) / 2 * (info["motor_max"] - info["motor_min"])
        elif kind == "thrust_rates":
            u = np.column_stack([(c[:, 0] + 1) * info["hover_thrust"], c[:, 1:] * info["max_rate"]])
        elif kind == "velocity":
            u = np.column_stack([c[:, :3] * info["max_velocity"], c[:, 3] * np.pi])
        else:
            u = np.column_stack([sp + c[:, :3] * info["max_position_error"], c[:, 3] * np.pi])
        sim = quadbatch.Sim(sc, drones=N, backend="cpu", seed=9, actions=kind)
        sim.step(u.astype(np.float32))
        assert np.array_equal(sim.state, env.sim_state()), kind


def test_reset_seed_reproducible(backend):
    n = 8 if backend == "reference" else N
    runs = []
    for seed in (11, 11, 12):
        env = make(backend=backend, n=n)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        rng = np.random.default_rng(0)
        for _ in range(12):
            o, r, te, tr, _ = env.step(rng.uniform(-0.2, 0.2, (n, 4)).astype(np.float32))
            out += [o, r, te, tr]
        runs.append(out)
    assert all(np.array_equal(x, y) for x, y in zip(runs[0], runs[1]))
    assert not np.array_equal(runs[0][0], runs[2][0])
    # The same env, reset with the seed again: the same bits.
    env = make(backend=backend, n=n)
    env.reset(seed=11)
    env.step(np.zeros((n, 4), np.float32))
    obs, _ = env.reset(seed=11)
    assert np.array_equal(obs, runs[0][0])
    # Without a seed: every drone's next episode.
    obs2, _ = env.reset()
    assert not np.array_equal(obs2, obs)


def test_reset_with_one_seed_per_env(backend):
    """A list of seeds gives each env its own: env ``i`` flies drone 0 of the scenario seeded
    ``seed[i]``, so the same seed gives the same bits wherever the env sits, whatever the other
    seeds, through autoresets (10 periods per episode, 14 steps), on a fresh or a used env, and
    in ``quadbatch.Env`` reset with it."""
    n = 8 if backend == "reference" else N
    seeds = [int(s) for s in np.random.default_rng(7).integers(0, 2**63, n)]
    seeds[1] = seeds[0]  # two envs with one seed: two equal drones
    perm = np.random.default_rng(8).permutation(n)
    acts = np.random.default_rng(0).uniform(-0.2, 0.2, (14, n, 4)).astype(np.float32)
    acts[:, 1] = acts[:, 0]

    def fly(env, seeds, acts):
        obs, _ = env.reset(seed=seeds)
        out = [obs]
        for a in acts:
            o, r, te, tr, info = env.step(a)
            out += [o, r, te, tr, info["status"]]
        return out

    a = fly(make(backend=backend, n=n), seeds, acts)
    assert any(x.any() for x in a[4::5]), "no episode ended: the autoreset went untested"
    # Reproducible, and the same bits for the same seed in another place of the batch.
    used = make(backend=backend, n=n)
    used.reset(seed=3)
    used.step(acts[0])
    b = fly(used, [seeds[k] for k in perm], acts[:, perm])
    for x, y in zip(a, b):
        assert np.array_equal(x[perm], y)
    assert np.array_equal(a[0][0], a[0][1]) and not np.array_equal(a[0][0], a[0][2])
    # One env, reset with the seed: env 2's episode.
    one = quadbatch.Env(short_hover(), backend=backend)
    obs, _ = one.reset(seed=seeds[2])
    assert np.array_equal(obs, a[0][2])
    for t in range(10):
        obs, r, te, tr, info = one.step(acts[t, 2])
        assert np.array_equal(obs, a[1 + 5 * t][2]) and r == a[2 + 5 * t][2]
        assert (te, tr, info["status"]) == (a[3 + 5 * t][2], a[4 + 5 * t][2], a[5 + 5 * t][2])
    # Bad lists are refused naming the argument.
    env = make(backend=backend, n=n)
    with pytest.raises(ValueError, match=r"`seed` = a list of %d: expected one seed per env \(%d\)"
                       % (n - 1, n)):
        env.reset(seed=seeds[:-1])
    with pytest.raises(ValueError, match=r"`seed\[3\]` = None"):
        env.reset(seed=seeds[:3] + [None] + seeds[4:])
    with pytest.raises(ValueError, match=r"`seed\[0\]` = -1"):
        env.reset(seed=[-1] + seeds[1:])
    with pytest.raises(ValueError, match=r"`seed` = 1.5"):
        env.reset(seed=1.5)


def run(env, steps, actions):
    out = []
    for _ in range(steps):
        out.append(env.step(actions))
    return out


def test_next_step_and_same_step_autoreset():
    """Ten periods per episode: every drone is truncated at step 10. NEXT_STEP returns the final
    observation at step 10 and the new episode's first at step 11 (reward 0, flags false);
    SAME_STEP returns the new episode's first at step 10 with the final one in info."""
    zeros = np.zeros((N, 4), np.float32)
    nxt = make(actions="builtin")
    same = make(actions="builtin", autoreset_mode=AutoresetMode.SAME_STEP)
    o_n, _ = nxt.reset(seed=1)
    o_s, _ = same.reset(seed=1)
    assert np.array_equal(o_n, o_s)
    a = run(nxt, 12, zeros)
    b = run(same, 12, zeros)
    for t in range(9):
        assert np.array_equal(a[t][0], b[t][0]) and not a[t][3].any()
        assert "final_obs" not in b[t][4]
    obs, rew, term, trunc, info = a[9]
    assert trunc.all() and not term.any()
    assert (info["status"] == "success").all()
    obs_s, rew_s, term_s, trunc_s, info_s = b[9]
    assert trunc_s.all() and np.array_equal(rew, rew_s)
    assert info_s["_final_obs"].all()
    assert all(np.array_equal(info_s["final_obs"][i], obs[i]) for i in range(N))
    assert (info_s["final_info"]["status"] == "success").all()
    # The next episode's first observation: SAME_STEP at step 10, NEXT_STEP at step 11.
    obs11, rew11, term11, trunc11, info11 = a[10]
    assert np.array_equal(obs11, obs_s)
    assert not np.array_equal(obs11, obs)
    assert (rew11 == 0).all() and not term11.any() and not trunc11.any()
    assert (info11["status"] == "active").all()
    # The step after is the new episode's first period in both.
    assert np.array_equal(a[11][0], b[10][0])


def test_terminated_by_the_outcome_checks():
    # No thrust: every drone falls and meets the ground or the position-error check.
    sc = short_hover(duration=5.0)
    env = make(scenario=sc, actions="thrust_rates")
    env.reset(seed=2)
    cut = np.tile(np.float32([-1, 0, 0, 0]), (N, 1))
    ended = np.zeros(N, bool)
    for _ in range(env.sim_info["episode_periods"]):
        obs, rew, term, trunc, info = env.step(cut)
        assert not trunc.any()
        assert (rew[term] == 0).all()
        for i in np.flatnonzero(term):
            assert info["status"][i] in ("ground", "position_error", "tilt", "diverged")
        ended |= term
        if ended.all():
            break
    assert ended.all()


def test_default_and_custom_reward():
    env = make()
    env.reset(seed=4)
    obs, rew, term, trunc, _ = env.step(np.zeros((N, 4), np.float32))
    d = np.linalg.norm(obs[:, 13:16].astype(np.float64), axis=1)
    want = 1 - np.minimum(d / env.sim_info["max_position_error"], 1)
    assert np.allclose(rew[~term], want[~term], atol=1e-6)

    seen = {}

    def reward_fn(o, a, te, tr):
        seen["shapes"] = (o.shape, a.shape, te.shape, tr.shape)
        return -np.linalg.norm(o[:, 13:16], axis=1)

    env = make(reward_fn=reward_fn)
    env.reset(seed=4)
    obs2, rew2, *_ = env.step(np.zeros((N, 4), np.float32))
    assert np.array_equal(obs2, obs)
    assert np.allclose(rew2, -np.linalg.norm(obs[:, 13:16], axis=1))
    assert seen["shapes"] == ((N, 16), (N, 4), (N,), (N,))


def test_waypoint_setpoints_are_the_engines(tmp_path):
    """The setpoint the env observes on a waypoint task is the engine's: the built-in PID flies
    the square of dataset_f450.toml while a study of the same drones records the controller's
    setpoint at every control tick; the two agree at every tick."""
    from conftest import scenario_dict

    sc = scenario_dict("dataset_f450")
    sc["sim"].update(duration=6.0, dt=0.002, control_rate=50.0)
    sc["record"] = {"every": 10, "fields": ["setpoint"]}
    n = 8
    env = make(scenario=sc, actions="builtin", n=n)
    env.reset()
    seen = []
    for _ in range(env.sim_info["episode_periods"]):
        seen.append(env.setpoints())
        env.step(np.zeros((n, 4), np.float32))
    study = quadbatch.run_study(sc, drones=n, backend="cpu", out=tmp_path / "rec")
    rec = study.trajectories.to_table().to_pandas().sort_values(["step", "drone"])
    want = rec[["setpoint_n", "setpoint_e", "setpoint_d"]].to_numpy().reshape(-1, n, 3)
    got = np.array(seen, dtype=np.float32)
    assert want.shape == got.shape
    assert np.array_equal(got, want)
    assert len(np.unique(want.reshape(-1, 3), axis=0)) >= 3, "the drones reached no waypoint"


def test_single_env_on_the_gpu_passes_check_env():
    """``quadbatch.Env`` on the GPU engine (lavapipe in CI): check_env without a warning, and a
    reset with a seed gives the same bits again. Without an adapter this skips, or fails under
    QUADBATCH_REQUIRE_GPU=1."""
    from conftest import gpu_or_skip
    from gymnasium.utils.env_checker import check_env

    gpu_or_skip()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make(
            quadbatch.env.ENV_ID, scenario=short_hover(duration=1.0), backend="gpu"
        ).unwrapped
        check_env(env)
        env = quadbatch.Env(short_hover(duration=1.0), backend="gpu")
        check_env(env, skip_render_check=True)
    assert env.sim_info["engine"] == "gpu"
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=5)
        out = [obs]
        for a in np.random.default_rng(2).uniform(-0.3, 0.3, (20, 4)).astype(np.float32):
            obs, r, te, tr, info = env.step(a)
            out += [obs, r, te, tr]
            if te or tr:
                break
        runs.append(out)
    assert len(runs[0]) == len(runs[1]) and all(
        np.array_equal(x, y) for x, y in zip(*runs)
    )


def test_single_env_passes_check_env():
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # Through the registry, as a user makes it (the spec lets check_env try everything).
        env = gym.make(quadbatch.env.ENV_ID, scenario=short_hover(duration=1.0)).unwrapped
        check_env(env)
        env = quadbatch.Env(short_hover(duration=1.0))
        check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=1)
    assert obs.shape == (16,)
    obs, r, te, tr, info = env.step(env.action_space.sample())
    assert isinstance(r, float) and isinstance(te, bool) and info["status"] in (
        "active", "ground", "tilt", "position_error", "diverged",
    )


def test_vector_env_works_with_gymnasium_wrappers():
    env = gym.wrappers.vector.RecordEpisodeStatistics(make(actions="builtin"))
    env.reset(seed=0)
    infos = [env.step(np.zeros((N, 4), np.float32))[4] for _ in range(11)]
    ep = infos[9]["episode"]
    assert (ep["l"][infos[9]["_episode"]] == 10).all()
