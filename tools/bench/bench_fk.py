"""FK benchmark (run by hand: `python -m tools.bench.bench_fk`): accuracy, cold-start rate, speed vs scipy.

On N random workspace poses of config/skatebot.yaml: IK→FK round-trip max error (warm), cold-start
success, µs per warm-start solve, µs per pose batched, and the baseline scipy.optimize.least_squares
(method="lm", same analytic Jacobian, same warm starts, xtol 1e-12) with the speed ratio.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[2]


def main(argv: list[str] | None = None) -> int:
    """Print the FK numbers; returns 0."""
    from scipy.optimize import least_squares

    from kinematics.forward import forward_kinematics, forward_kinematics_batch, forward_kinematics_cold
    from kinematics.geometry import Geometry
    from kinematics.inverse import inverse_kinematics
    from kinematics.jacobian import length_jacobian
    from kinematics.workspace import sample_poses

    ap = argparse.ArgumentParser(prog="python -m tools.bench.bench_fk", description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "skatebot.yaml"))
    ap.add_argument("--samples", type=int, default=10_000)
    ap.add_argument("--baseline-samples", type=int, default=10_000, help="poses solved by the (slow) scipy baseline")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    cfg = yaml.safe_load(Path(args.config).read_text())
    geom = Geometry.from_dict(cfg["geometry"])
    q = sample_poses(cfg["workspace"], args.samples, args.seed)
    lengths = inverse_kinematics(geom, q)
    rng = np.random.default_rng(args.seed + 1)
    q0 = q + rng.uniform(-1, 1, q.shape) * [5, 5, 5, 0.005, 0.005, 0.005]   # last cycle's pose
    n = len(q)
    forward_kinematics(geom, lengths[0], q0[0])     # load the compiled kernels (cached on disk)

    t = time.perf_counter()
    warm = [forward_kinematics(geom, lengths[k], q0[k]) for k in range(n)]
    warm_us = (time.perf_counter() - t) / n * 1e6
    pos = np.array([r.pose for r in warm])
    ok = np.array([r.converged for r in warm])
    iters = np.array([r.iterations for r in warm])

    forward_kinematics_batch(geom, lengths[:10], q[0])
    t = time.perf_counter()
    batch = forward_kinematics_batch(geom, lengths, q[0])
    batch_us = (time.perf_counter() - t) / n * 1e6

    t = time.perf_counter()
    cold = forward_kinematics_cold(geom, lengths, workspace=cfg["workspace"])
    cold_us = (time.perf_counter() - t) / n * 1e6
    cold_err = np.maximum(np.abs(cold.pose[:, :3] - q[:, :3]).max(1), 1000 * np.abs(cold.pose[:, 3:] - q[:, 3:]).max(1))
    found = cold_err < 1e-6

    nb = min(args.baseline_samples, n)
    t = time.perf_counter()
    base = []
    for k in range(nb):
        lk = lengths[k]
        r = least_squares(lambda x, lk=lk: inverse_kinematics(geom, x) - lk, q0[k],
                          jac=lambda x: length_jacobian(geom, x), method="lm", xtol=1e-12)
        base.append(r.x)
    base_us = (time.perf_counter() - t) / nb * 1e6
    base_err = np.abs(np.array(base) - q[:nb])

    print(f"FK benchmark: {n} random poses of {args.config} (seed {args.seed}); warm starts within 5 mm / 5 mrad")
    print(f"  warm round trip: converged {100 * ok.mean():.2f} %, max error {np.abs(pos - q)[:, :3].max():.2e} mm, "
          f"{np.abs(pos - q)[:, 3:].max():.2e} rad, iterations mean {iters.mean():.2f} max {iters.max()}")
    print(f"  batched (warm chain over random poses): converged {100 * batch.converged.mean():.2f} %, max error "
          f"{np.abs(batch.pose - q)[:, :3].max():.2e} mm, {np.abs(batch.pose - q)[:, 3:].max():.2e} rad")
    print(f"  cold start: true pose found {100 * found.mean():.3f} %, "
          f"converged at a wrong pose {int((cold.converged & ~found).sum())}, "
          f"{cold_us:.2f} us/pose")
    print(f"  us per warm-start solve (Python call, validated): {warm_us:.2f}")
    print(f"  us per pose batched (N = {n}):                    {batch_us:.2f}   (target <= 10)")
    print(f"  baseline scipy least_squares(lm, analytic J, xtol 1e-12) on {nb} poses: {base_us:.1f} us/solve, "
          f"max error {base_err[:, :3].max():.2e} mm")
    print(f"  ratio baseline / warm solve: {base_us / warm_us:.0f}x   (target >= 100x);  "
          f"baseline / batched: {base_us / batch_us:.0f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
