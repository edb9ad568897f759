"""Parameter search over studies: ``quadbatch.run_study`` over a grid of PID gains on the
randomised f450s of ``scenarios/robustness_f450.toml``, printing the success probability with its
Wilson 95 % interval (from each study's summary.json) for each pair of gains.

    python python/examples/pid_grid.py [--drones 2000] [--seconds 10] [--backend auto]
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import quadbatch  # noqa: E402
from _common import scenario  # noqa: E402


def main(argv: list[str] | None = None) -> list[tuple[float, float, float, float, float]]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drones", type=int, default=2000)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--position-p", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    ap.add_argument("--velocity-p", type=float, nargs="+", default=[1.5, 3.0, 6.0])
    args = ap.parse_args(argv)

    base = scenario("robustness_f450")
    base["sim"]["duration"] = args.seconds
    rows = []
    print(f"{'position_p':>10} {'velocity_p':>10}  success  (95 % CI)")
    for kp, kv in itertools.product(args.position_p, args.velocity_p):
        sc = {**base, "controller": {**base["controller"], "gains": {"position_p": kp, "velocity_p": kv}}}
        study = quadbatch.run_study(sc, drones=args.drones, backend=args.backend)
        p = study.success_probability
        lo, hi = study.success_interval
        print(f"{kp:10.2f} {kv:10.2f}  {p:.4f}  ({lo:.4f} - {hi:.4f})")
        rows.append((kp, kv, p, lo, hi))
    best = max(rows, key=lambda r: r[2])
    print(f"best: position_p = {best[0]}, velocity_p = {best[1]}: success {best[2]:.4f}")
    return rows


if __name__ == "__main__":
    main()
