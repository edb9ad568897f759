"""Speed of quadbatch from Python (a benchmark, not a test): env steps/s and physics
drone-steps/s of ``quadbatch.VecEnv`` against crazyflow's Gymnasium VectorEnv
(``crazyflow.envs.ReachPosEnv``, JAX on the CPU) in the same run, same N and rates (default
N = 4096 envs, 50 Hz actions, 500 Hz physics), and the per-call overhead at N = 1 of
``Sim.step``, ``VecEnv.step`` and ``Env.step``.

    python python/benches/bench_vecenv.py [--envs 4096] [--steps 200] [--repeats 3] [--json F]

Runs alternate (quadbatch, ``Sim.step`` alone, crazyflow, quadbatch, ...) so a loaded machine
slows all alike; medians over ``--repeats`` runs are printed, with each run's process CPU time
per wall second (how many cores it got). ``Sim.step`` alone (the engine with the same actions,
no observations, reward or flags) bounds what ``VecEnv.step`` can reach. Without crazyflow
installed the comparison is skipped and said so.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

import quadbatch

ROOT = Path(__file__).resolve().parents[2]


def scenario(dt: float, rate: float, integrator: str) -> dict:
    with open(ROOT / "scenarios" / "robustness_f450.toml", "rb") as f:
        sc = tomllib.load(f)
    # Long episodes: the timed steps fly without resets, as crazyflow's do (10 s limit).
    sc["sim"].update(dt=dt, control_rate=rate, duration=1000.0, integrator=integrator)
    sc["outcome"]["max_position_error"] = 1000.0
    return sc


def timed(call, steps: int) -> tuple[float, float]:
    """``(calls per wall second, process CPU seconds per wall second)`` over ``steps`` calls
    after 5 warm-up calls."""
    for _ in range(5):
        call()
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        call()
    wall = time.perf_counter() - t0
    return steps / wall, (time.process_time() - c0) / wall


def time_quadbatch(n: int, steps: int, sc: dict, backend: str) -> tuple[float, float]:
    env = quadbatch.VecEnv(sc, num_envs=n, backend=backend, actions="thrust_rates")
    env.reset(seed=0)
    act = np.zeros((n, 4), np.float32)
    return timed(lambda: env.step(act), steps)


def time_sim(n: int, steps: int, sc: dict, backend: str) -> tuple[float, float]:
    """``Sim.step`` alone with the commands ``VecEnv`` sends for zero actions (hover thrust of
    the nominal vehicle, zero rates): the engine's share of an env step."""
    sim = quadbatch.Sim(sc, drones=n, backend=backend, actions="thrust_rates")
    env = quadbatch.VecEnv(sc, num_envs=1, backend="cpu", actions="thrust_rates")
    act = np.zeros((n, 4), np.float32)
    act[:, 0] = env.sim_info["hover_thrust"]
    return timed(lambda: sim.step(act), steps)


def make_crazyflow(n: int, rate: int):
    import jax
    from crazyflow.envs import ReachPosEnv

    env = ReachPosEnv(num_envs=n, freq=rate, device="cpu")
    env.reset(seed=0)
    # Hover-like attitude command inside the action space (collective thrust, roll, pitch, yaw).
    low, high = env.single_action_space.low, env.single_action_space.high
    act = np.tile(((low + high) / 2).astype(np.float32), (n, 1))
    return env, act, jax


def time_crazyflow(env, act, jax, steps: int) -> tuple[float, float]:
    for _ in range(5):
        obs, *_ = env.step(act)
    jax.block_until_ready(obs)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        obs, *_ = env.step(act)
    jax.block_until_ready(obs)
    wall = time.perf_counter() - t0
    return steps / wall, (time.process_time() - c0) / wall


def overhead_us(call, calls: int) -> float:
    """Median wall time of one call [us] over ``calls`` calls (after 200 warm-up calls)."""
    for _ in range(200):
        call()
    ts = []
    for _ in range(calls):
        t0 = time.perf_counter_ns()
        call()
        ts.append(time.perf_counter_ns() - t0)
    return statistics.median(ts) / 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rate", type=int, default=50, help="actions [Hz]")
    ap.add_argument("--physics", type=int, default=500, help="physics steps per second [Hz]")
    ap.add_argument("--integrator", default="rk4")
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--calls", type=int, default=20_000, help="calls per overhead median")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    dt = 1.0 / args.physics
    per = args.physics // args.rate
    sc = scenario(dt, float(args.rate), args.integrator)
    try:
        cf = make_crazyflow(args.envs, args.rate)
        cf_note = "crazyflow.envs.ReachPosEnv (JAX, CPU, so_rpy dynamics)"
    except Exception as e:  # not installed, or fails here: say why and go on
        cf = None
        cf_note = f"skipped: crazyflow not usable here ({type(e).__name__}: {e})"
    qb, sm, cfr = [], [], []
    for _ in range(args.repeats):
        qb.append(time_quadbatch(args.envs, args.steps, sc, args.backend))
        sm.append(time_sim(args.envs, args.steps, sc, args.backend))
        if cf is not None:
            cfr.append(time_crazyflow(*cf, args.steps))
    cores = {
        "quadbatch": [round(c, 2) for _, c in qb],
        "sim_step": [round(c, 2) for _, c in sm],
        "crazyflow": [round(c, 2) for _, c in cfr],
    }
    qb, sm, cfr = ([r for r, _ in v] for v in (qb, sm, cfr))
    res = {
        "envs": args.envs,
        "action_rate_hz": args.rate,
        "physics_rate_hz": args.physics,
        "integrator": args.integrator,
        "backend": args.backend,
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "quadbatch_env_steps_per_s": statistics.median(qb),
        "quadbatch_drone_steps_per_s": statistics.median(qb) * args.envs * per,
        "quadbatch_runs": qb,
        "sim_step_drone_steps_per_s": statistics.median(sm) * args.envs * per,
        "sim_step_runs": sm,
        "vecenv_over_sim_step": statistics.median(qb) / statistics.median(sm),
        "cpu_s_per_wall_s": cores,
        "load_average": os.getloadavg(),
        "crazyflow": cf_note,
    }
    if cfr:
        res["crazyflow_env_steps_per_s"] = statistics.median(cfr)
        res["crazyflow_drone_steps_per_s"] = statistics.median(cfr) * args.envs * per
        res["crazyflow_runs"] = cfr
        res["ratio_drone_steps"] = res["quadbatch_drone_steps_per_s"] / res["crazyflow_drone_steps_per_s"]

    # Per-call overhead at N = 1 (50 Hz actions, 500 Hz physics: 10 physics steps per call).
    one = scenario(dt, float(args.rate), args.integrator)
    sim = quadbatch.Sim(one, drones=1, backend="cpu", actions="thrust_rates")
    a = np.zeros((1, 4), np.float32)
    sim_b = quadbatch.Sim(one, drones=1, backend="cpu", actions="builtin")
    venv = quadbatch.VecEnv(one, num_envs=1, backend="cpu")
    venv.reset(seed=0)
    env = quadbatch.Env(one)
    env.reset(seed=0)
    a1 = np.zeros(4, np.float32)
    res["overhead_us_n1"] = {
        "Sim.step(actions)": overhead_us(lambda: sim.step(a), args.calls),
        "Sim.step() builtin": overhead_us(sim_b.step, args.calls),
        "Sim.state (view)": overhead_us(lambda: sim.state, args.calls),
        "VecEnv.step": overhead_us(lambda: venv.step(a), args.calls),
        "Env.step": overhead_us(lambda: env.step(a1), args.calls),
    }
    print(json.dumps(res, indent=2))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    sys.exit(main())
