"""A NumPy LQR hover controller flying randomised f450s through ``quadbatch.VecEnv``.

10 000 f450s of ``scenarios/robustness_f450.toml`` (mass, inertia, arm, rotor coefficients and
drag spread, a spread of initial states, a 2 m/s wind with 1 m/s gusts) plus a rotor fault: one
random rotor loses 20 to 50 % of its thrust between 2 and 5 s. The LQR (position and velocity
to acceleration, from the discrete Riccati equation of a double integrator at the control
period) commands collective thrust and body rates; the success probability of one episode per
drone is printed with its Wilson 95 % interval.

    python python/examples/lqr_hover.py [--envs N] [--seconds S] [--backend cpu]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import quadbatch  # noqa: E402
from _common import scenario, wilson_95  # noqa: E402


def dlqr(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Gain of the discrete LQR ``u = -K x`` by iterating the Riccati equation to a fixed point."""
    p = q.copy()
    for _ in range(10_000):
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p_next = q + a.T @ p @ (a - b @ k)
        if np.max(np.abs(p_next - p)) < 1e-12 * max(1.0, np.max(np.abs(p))):
            return k
        p = p_next
    raise RuntimeError("Riccati iteration did not converge")


def rotation_z(q: np.ndarray) -> np.ndarray:
    """Body z axis in the inertial frame, ``R e3``, of quaternions ``(x, y, z, w)`` (N, 4)."""
    x, y, z, w = q.T
    return np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)


def main(argv: list[str] | None = None) -> float:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=10_000)
    ap.add_argument("--seconds", type=float, default=10.0, help="episode length [s]")
    ap.add_argument("--backend", default="auto")
    args = ap.parse_args(argv)

    sc = scenario("robustness_f450")
    sc["sim"]["duration"] = args.seconds
    sc["faults"] = {
        "loss_of_effectiveness": {
            "rotor": "random",
            "time": {"dist": "uniform", "min": 2.0, "max": 5.0},
            "fraction": {"dist": "uniform", "min": 0.5, "max": 0.8},
        }
    }
    env = quadbatch.VecEnv(sc, num_envs=args.envs, backend=args.backend, actions="thrust_rates")
    info = env.sim_info
    h = 1.0 / env.control_rate
    # Double integrator per axis, state (error, velocity), input acceleration [m/s^2].
    a = np.array([[1.0, h], [0.0, 1.0]])
    b = np.array([[0.5 * h * h], [h]])
    k = dlqr(a, b, np.diag([1.0, 0.5]), np.array([[1.0]]))[0]
    g = 9.81
    k_tilt, k_yaw = 8.0, 1.0
    max_rate = info["max_rate"]
    print(f"{env}: LQR gains k_p = {k[0]:.3f} 1/s^2, k_v = {k[1]:.3f} 1/s")

    obs, _ = env.reset(seed=7)
    n = env.num_envs
    outcome = np.zeros(n, dtype=np.int8)  # 0 flying, 1 success, -1 failed (first episode)
    t0 = time.perf_counter()
    for _ in range(info["episode_periods"]):
        e, vel, quat, rates = obs[:, 13:16], obs[:, 3:6], obs[:, 6:10], obs[:, 10:13]
        acc = k[0] * e - k[1] * vel  # wanted acceleration, NED
        f = np.array([0.0, 0.0, g]) - acc  # specific force the rotors must give (along -b3)
        f[:, 2] = np.maximum(f[:, 2], 0.1 * g)
        horiz = np.linalg.norm(f[:, :2], axis=1)
        cap = np.minimum(1.0, 0.7 * f[:, 2] / np.maximum(horiz, 1e-9))
        f[:, :2] *= cap[:, None]
        # Thrust acts along -z_B: body z must point along f (the Rust example's law).
        b3 = rotation_z(quat)
        want = f / np.linalg.norm(f, axis=1, keepdims=True)
        # Rotate b3 onto the wanted direction: inertial rate K (b3 x want), into body axes.
        w_i = np.cross(b3, want) * k_tilt
        x, y, z, w = quat.T
        # R^T v for unit quaternions (x, y, z, w): v - 2 w (u x v) + 2 u x (u x v), u = -q_vec.
        u = -np.stack([x, y, z], axis=1)
        t = 2 * np.cross(u, w_i)
        w_b = w_i + w[:, None] * t + np.cross(u, t)
        yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        thrust_over_mg = np.einsum("ij,ij->i", f, b3) / g
        act = np.empty((n, 4), dtype=np.float32)
        act[:, 0] = thrust_over_mg - 1.0
        act[:, 1:3] = w_b[:, :2] / max_rate
        act[:, 3] = (w_b[:, 2] - k_yaw * yaw) / max_rate
        obs, _, terminated, truncated, _ = env.step(act)
        outcome[(outcome == 0) & truncated] = 1
        outcome[(outcome == 0) & terminated] = -1
    secs = time.perf_counter() - t0
    wins = int(np.sum(outcome == 1))
    lo, hi = wilson_95(wins, n)
    p = wins / n
    print(
        f"LQR hover, {n} randomised f450s, gusts and a rotor losing 20-50 % of its thrust: "
        f"success {p:.4f} (95 % CI {lo:.4f} - {hi:.4f}), {wins} of {n}"
    )
    print(f"{info['episode_periods']} control periods of {h * 1e3:.0f} ms in {secs:.1f} s")
    return p


if __name__ == "__main__":
    main()
