"""`cdpr ik`, `cdpr fk`, `cdpr workspace`: the kinematics from the command line, single or batch (CSV).

Single results print as text or `--json`; batch files are written atomically (temp file + rename).
Lengths no pose fits are an error (exit 1), never a wrong pose; bad input is one line, exit 1 or 2.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

DEFAULT_CONFIG = "config/skatebot.yaml"
POSE_COLUMNS = ("x", "y", "z", "alpha", "beta", "gamma")
LENGTH_COLUMNS = tuple(f"l{i}" for i in range(1, 9))
FK_EXTRA = ("residual_mm", "iterations", "converged")


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ik, fk and workspace sub-commands."""
    p = sub.add_parser("ik", help="rope lengths (mm) of a pose, or of every pose in a CSV file")
    _common(p)
    p.add_argument("--pose", nargs=6, type=float, metavar=("X", "Y", "Z", "A", "B", "G"),
                   help="x y z (mm) alpha beta gamma (rad)")
    p.set_defaults(func=cmd_ik)

    p = sub.add_parser("fk", help="pose of 8 rope lengths (mm), or of every row in a CSV file")
    _common(p)
    p.add_argument("--lengths", nargs=8, type=float, metavar="L", help="l1 ... l8 (mm)")
    p.add_argument("--seed", nargs=6, type=float, metavar=("X", "Y", "Z", "A", "B", "G"),
                   help="warm-start pose (default: cold start from the workspace centre and fixed seeds)")
    p.set_defaults(func=cmd_fk)

    p = sub.add_parser("workspace", help="wrench feasibility, tension margins, rope clearances over the workspace box")
    p.add_argument("--config", default=DEFAULT_CONFIG, help=f"robot YAML (default {DEFAULT_CONFIG})")
    p.add_argument("--samples", type=int, default=10_000, help="random poses (default 10000), plus the 64 box corners")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.set_defaults(func=cmd_workspace)


def _common(p: argparse.ArgumentParser) -> None:
    """--config, --json, --input, --output shared by ik and fk."""
    p.add_argument("--config", default=DEFAULT_CONFIG, help=f"robot YAML (default {DEFAULT_CONFIG})")
    p.add_argument("--json", action="store_true", help="print the single result as JSON")
    p.add_argument("--input", metavar="FILE.csv", help="batch: read rows from this CSV file")
    p.add_argument("--output", metavar="FILE.csv", help="batch: write results to this CSV file")


# --- configuration ---------------------------------------------------------------------------

def resolve_config(path: str) -> Path:
    """The config file: as given (relative to the CWD), else the repository copy (bridge.config)."""
    from bridge.config import resolve_config_path

    return resolve_config_path(path)


def load_robot(path: str) -> tuple[Any, Any]:
    """(config, Geometry) for the --config path; config errors are ConfigError (exit 2)."""
    from bridge.config import load_config
    from bridge.errors import ConfigError
    from kinematics.geometry import Geometry

    file = resolve_config(path)
    cfg = load_config(file)
    try:
        geom = Geometry.from_dict(cfg.geometry)
    except ValueError as exc:
        raise ConfigError(f"{file}: {exc}") from None
    return cfg, geom


def _fk_settings(cfg: Any) -> float:
    """The converged gate on the FK residual (mm) from the config's fk section."""
    fk = getattr(cfg, "fk", None) or {}
    return float(fk.get("residual_converged_mm", 0.01))


# --- helpers ---------------------------------------------------------------------------------

def _finite(values: Sequence[float], option: str) -> list[float]:
    """Command-line numbers must be finite: NaN/inf is a usage error naming the option."""
    from bridge.errors import UserError

    for j, v in enumerate(values):
        if not math.isfinite(v):
            raise UserError(f"{option}: value {j + 1} is {v}, expected a finite number", 2)
    return list(values)


def _batch_or_single(args: argparse.Namespace, single_option: str) -> bool:
    """True for batch mode; checks that exactly one of --input/--output pair and the single option is used."""
    from bridge.errors import UserError

    single = getattr(args, single_option.lstrip("-").replace("-", "_"))
    if args.input or args.output:
        if not (args.input and args.output):
            raise UserError("batch mode needs both --input FILE.csv and --output FILE.csv", 2)
        if single is not None:
            raise UserError(f"give either {single_option} or --input/--output, not both", 2)
        if args.json:
            raise UserError("--json is for single results; batch output is CSV", 2)
        return True
    if single is None:
        raise UserError(f"give {single_option} or --input FILE.csv --output FILE.csv", 2)
    return False


def read_csv(path: str, columns: Sequence[str]) -> Any:
    """Rows of the named columns as an (N, k) float array; errors name file, row (line) and column."""
    import numpy as np

    from bridge.errors import UserError, text as echo

    try:
        fh = open(path, newline="", encoding="utf-8-sig")   # a byte-order mark before the header is fine
    except OSError as exc:
        raise UserError(f"{path}: cannot read: {exc.strerror}", 1) from None
    with fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise UserError(f"{path}: empty file, expected a header {','.join(columns)}", 1)
        header = [h.strip() for h in header]
        missing = [c for c in columns if c not in header]
        if missing:
            raise UserError(f"{path}: line 1: missing column {missing[0]!r} (header needs {','.join(columns)})", 1)
        idx = [header.index(c) for c in columns]
        rows: list[list[float]] = []
        for lineno, row in enumerate(reader, start=2):
            if not row or all(not cell.strip() for cell in row):
                continue
            if len(row) != len(header):
                raise UserError(f"{path}: row {len(rows) + 1} (line {lineno}): expected {len(header)} fields, "
                                f"got {len(row)}", 1)
            values = []
            for c, i in zip(columns, idx):
                cell = row[i].strip()
                try:
                    v = float(cell)
                except ValueError:
                    raise UserError(f"{path}: row {len(rows) + 1} (line {lineno}), column {c}: expected a number, "
                                    f"got {echo(cell)}", 1) from None
                if not math.isfinite(v):
                    raise UserError(f"{path}: row {len(rows) + 1} (line {lineno}), column {c}: "
                                    f"expected a finite number, got {echo(cell)}", 1)
                values.append(v)
            rows.append(values)
    if not rows:
        raise UserError(f"{path}: no data rows after the header", 1)
    return np.array(rows, dtype=float)


def write_csv_atomic(path: str, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """Write a CSV file via a temp file in the same folder and rename: never a half-written output."""
    from bridge.errors import UserError

    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise UserError(f"{path}: cannot write: {exc.strerror}", 1) from None
    try:
        with os.fdopen(fd, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(header)
            w.writerows(rows)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _fmt(v: float) -> str:
    """Full-precision, shortest round-trip text of a float."""
    return repr(float(v))


# --- commands --------------------------------------------------------------------------------

def cmd_ik(args: argparse.Namespace) -> int:
    """Inverse kinematics of one pose or a CSV of poses."""
    import numpy as np

    from bridge.errors import UserError, num
    from kinematics.inverse import inverse_kinematics

    batch = _batch_or_single(args, "--pose")
    _, geom = load_robot(args.config)
    if batch:
        poses = read_csv(args.input, POSE_COLUMNS)
        with np.errstate(over="ignore", invalid="ignore"):
            lengths = inverse_kinematics(geom, poses)
        bad = np.flatnonzero(~np.isfinite(lengths).all(axis=1))
        if len(bad):
            raise UserError(f"{args.input}: row {bad[0] + 1}: rope lengths overflow (not finite) at pose "
                            f"{' '.join(num(v) for v in poses[bad[0]])}", 1)
        write_csv_atomic(args.output, LENGTH_COLUMNS, [[_fmt(v) for v in row] for row in lengths])
        print(f"cdpr ik: {len(poses)} rows -> {args.output}", file=sys.stderr)
        return 0
    pose = _finite(args.pose, "--pose")
    with np.errstate(over="ignore", invalid="ignore"):
        lengths = inverse_kinematics(geom, pose)
    if not np.isfinite(lengths).all():
        raise UserError(f"--pose {' '.join(num(v) for v in pose)}: rope lengths overflow (not finite)", 2)
    if args.json:
        print(json.dumps({"lengths_mm": [float(v) for v in lengths]}))
    else:
        print("lengths_mm: " + " ".join(num(v, 6) for v in lengths))
    return 0


def cmd_fk(args: argparse.Namespace) -> int:
    """Forward kinematics of one length vector or a CSV of them (warm chain, cold retry per failed row)."""
    import numpy as np

    from bridge.errors import UserError
    from kinematics.forward import forward_kinematics, forward_kinematics_batch, forward_kinematics_cold

    batch = _batch_or_single(args, "--lengths")
    cfg, geom = load_robot(args.config)
    gate = _fk_settings(cfg)
    seed = None if args.seed is None else np.array(_finite(args.seed, "--seed"))
    if not batch:
        lengths = _finite(args.lengths, "--lengths")
        if min(lengths) <= 0:
            raise UserError(f"--lengths: value {lengths.index(min(lengths)) + 1} is {min(lengths)}, "
                            f"expected a positive length in mm", 2)
        with np.errstate(over="ignore", invalid="ignore"):   # absurd lengths: the refusal below, not a warning
            if seed is None:
                res = forward_kinematics_cold(geom, np.array(lengths), workspace=cfg.workspace, residual_tol_mm=gate)
            else:
                res = forward_kinematics(geom, np.array(lengths), seed, residual_tol_mm=gate)
                if not res.converged:   # a poor warm start must not make a valid input fail
                    res = forward_kinematics_cold(geom, np.array(lengths), workspace=cfg.workspace,
                                                  residual_tol_mm=gate)
        if not res.converged:
            raise UserError(f"no pose fits these lengths: rms residual {res.residual_mm:.4g} mm "
                            f"after {res.iterations} iterations "
                            f"(converged needs <= {gate:g} mm)", 1)
        if args.json:
            print(json.dumps({"pose": [float(v) for v in res.pose], "residual_mm": float(res.residual_mm),
                              "iterations": int(res.iterations), "converged": True}))
        else:
            p = res.pose
            print(f"pose: x {p[0]:.6f} y {p[1]:.6f} z {p[2]:.6f} mm  "
                  f"alpha {p[3]:.9f} beta {p[4]:.9f} gamma {p[5]:.9f} rad")
            print(f"residual_mm: {res.residual_mm:.3g}  iterations: {res.iterations}  converged: true")
        return 0

    rows = read_csv(args.input, LENGTH_COLUMNS)
    if (rows <= 0).any():
        r, c = np.argwhere(rows <= 0)[0]
        raise UserError(f"{args.input}: row {r + 1}, column {LENGTH_COLUMNS[c]}: expected a positive length in mm, "
                        f"got {rows[r, c]}", 1)
    from kinematics.forward import cold_start_seeds

    q0 = cold_start_seeds(geom, cfg.workspace)[0] if seed is None else seed
    res = forward_kinematics_batch(geom, rows, q0, residual_tol_mm=gate)
    pose, resid, iters, conv = res.pose.copy(), res.residual_mm.copy(), res.iterations.copy(), res.converged.copy()
    retry = np.flatnonzero(~conv)
    if len(retry):
        cold = forward_kinematics_cold(geom, rows[retry], workspace=cfg.workspace, residual_tol_mm=gate)
        pose[retry], resid[retry], conv[retry] = cold.pose, cold.residual_mm, cold.converged
        iters[retry] += cold.iterations
    out = []
    for n in range(len(rows)):
        cells = [_fmt(v) for v in pose[n]] if conv[n] else [""] * 6   # never a wrong pose
        out.append(cells + [_fmt(resid[n]), str(int(iters[n])), "true" if conv[n] else "false"])
    write_csv_atomic(args.output, POSE_COLUMNS + FK_EXTRA, out)
    bad = np.flatnonzero(~conv)
    for k in bad:
        print(f"cdpr fk: {args.input}: row {k + 1}: no pose fits (rms residual {resid[k]:.4g} mm)", file=sys.stderr)
    print(f"cdpr fk: {len(rows) - len(bad)} of {len(rows)} rows solved -> {args.output}", file=sys.stderr)
    return 1 if len(bad) else 0


def cmd_workspace(args: argparse.Namespace) -> int:
    """Print the workspace analysis of the configured robot."""
    from bridge.errors import ConfigError, UserError, num
    from kinematics.workspace import analyse_workspace, format_report

    if args.samples < 1:
        raise UserError(f"--samples: expected >= 1, got {num(args.samples)}", 2)
    cfg, geom = load_robot(args.config)
    try:
        rep = analyse_workspace(geom, cfg.workspace, cfg.loads, cfg.tension, samples=args.samples, seed=args.seed,
                                clearance_mm=cfg.clearance_mm)
    except ValueError as exc:
        raise ConfigError(f"{resolve_config(args.config)}: {exc}") from None
    print(format_report(rep, str(resolve_config(args.config))))
    return 0
