"""Learning without a deep-learning framework: the cross-entropy method searches a linear policy
``a = clip(W f + b)`` on ``quadbatch.VecEnv``, ``f`` the observation less the absolute position
(velocity, attitude quaternion, body rates, setpoint error: 13 values), 4 x 13 + 4 parameters.

Every iteration draws ``--population`` candidate policies from a Gaussian, flies each on the
same ``--episodes`` randomised f450s (one VecEnv of ``population x episodes`` drones, reset with
the same seed every iteration: one fixed objective), keeps the best ``--elite`` fraction by mean
episode return and refits the Gaussian to them. Candidate 0 is the current mean policy; its
return is printed each iteration and improves from the zero policy (hover thrust, no rates:
the drones drift away with their initial velocity) over 20 iterations.

    python python/examples/cem_policy.py [--iterations 20] [--population 64] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import quadbatch  # noqa: E402
from _common import scenario  # noqa: E402


def episode_returns(env: quadbatch.VecEnv, params: np.ndarray, seed: int) -> np.ndarray:
    """Return of one episode of each drone, drone ``i`` flying policy ``params[i]``
    ``(N, 4 * 14)``."""
    n = env.num_envs
    w = params[:, :52].reshape(n, 4, 13)
    b = params[:, 52:]
    obs, _ = env.reset(seed=seed)
    ret = np.zeros(n)
    alive = np.ones(n, dtype=bool)
    for _ in range(env.sim_info["episode_periods"]):
        act = np.clip(np.einsum("nij,nj->ni", w, obs[:, 3:]) + b, -1.0, 1.0).astype(np.float32)
        obs, reward, terminated, truncated, _ = env.step(act)
        ret += np.where(alive, reward, 0.0)
        alive &= ~(terminated | truncated)
        if not alive.any():
            break
    return ret


def main(argv: list[str] | None = None) -> list[float]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--population", type=int, default=64)
    ap.add_argument("--episodes", type=int, default=16, help="drones per candidate")
    ap.add_argument("--elite", type=float, default=0.2)
    ap.add_argument("--seconds", type=float, default=3.0, help="episode length [s]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backend", default="cpu")
    args = ap.parse_args(argv)

    sc = scenario("robustness_f450")
    sc["sim"]["duration"] = args.seconds
    sc["sim"]["dt"] = 0.002
    sc["sim"]["control_rate"] = 50.0
    sc["outcome"]["max_position_error"] = 2.0
    # Calm air: the search learns to stop the initial drift and hold the point.
    sc.pop("disturbances", None)
    pop, eps = args.population, args.episodes
    env = quadbatch.VecEnv(sc, num_envs=pop * eps, backend=args.backend, actions="thrust_rates")
    rng = np.random.default_rng(args.seed)
    dim = 4 * 13 + 4
    mean = np.zeros(dim)
    std = np.full(dim, 0.5)
    n_elite = max(2, int(round(args.elite * pop)))
    history: list[float] = []
    for it in range(args.iterations):
        cand = mean + std * rng.standard_normal((pop, dim))
        cand[0] = mean  # the current mean policy, evaluated on the same drones
        returns = episode_returns(env, np.repeat(cand, eps, axis=0), seed=args.seed)
        score = returns.reshape(pop, eps).mean(axis=1)
        history.append(float(score[0]))
        elite = cand[np.argsort(score)[-n_elite:]]
        mean = elite.mean(axis=0)
        std = elite.std(axis=0) + 0.02
        print(
            f"iteration {it:2d}: mean policy return {score[0]:8.2f}, best {score.max():8.2f}, "
            f"elite mean {np.sort(score)[-n_elite:].mean():8.2f}"
        )
    return history


if __name__ == "__main__":
    main()
