"""`verify`: all 16 positions (SDO 0x6064) → carriage mm → rope lengths l = l0 + K·s → cold FK; prints
the pose, the FK residual and each rope's residual. A slipped rope or a bad home shows as a residual
above fk.residual_alarm_mm (exit 1)."""
from __future__ import annotations

import argparse

import numpy as np

from bridge.allocation import Allocator
from bridge.errors import UserError
from drivers.protocol import node_span
from kinematics.forward import forward_kinematics_cold
from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics
from tools.commission.connect import Link
from tools.commission.objects import probe
from tools.commission.table import current_report, show_table


def run_verify(args: argparse.Namespace, lk: Link, nodes: list[int]) -> int:
    """Print pose, rms residual and per-rope residuals; exit 1 if the residual exceeds the alarm."""
    cfg, m = lk.cfg, lk.master
    silent = probe(lk, nodes)
    if silent:
        raise UserError(f"verify needs all {len(nodes)} positions: no answer from node(s) {node_span(silent)} "
                        f"on {lk.where} (SDO 0x1000 timed out)", 1)
    pos = m.read_all(0x6064, 0, "i")
    counts = np.array([pos[n] for n in cfg.nodes], dtype=np.int64)
    alloc = Allocator.from_config(cfg)
    s = alloc.counts_to_mm(counts)
    l_enc = alloc.lengths_from_carriages(s)
    geom = Geometry.from_dict(cfg.geometry)
    alarm = float(cfg.fk["residual_alarm_mm"])
    fk = forward_kinematics_cold(geom, l_enc, workspace=cfg.workspace, residual_tol_mm=alarm)
    l_fk = inverse_kinematics(geom, fk.pose)
    r = l_fk - l_enc
    worst = int(np.argmax(np.abs(r)))
    rows = []
    for rope in range(1, len(l_enc) + 1):
        a, b = cfg.nodes_of_rope(rope)
        ja, jb = cfg.nodes.index(a), cfg.nodes.index(b)
        k = rope - 1
        flag = "<- largest" if k == worst and fk.residual_mm > alarm else ""
        rows.append([rope, f"{a},{b}", f"{s[ja]:.3f}, {s[jb]:.3f}", f"{l_enc[k]:.3f}", f"{l_fk[k]:.3f}",
                     f"{r[k]:+.4f}", flag])
    show_table("ropes", ["rope", "nodes", "carriages (mm)", "length from encoders (mm)", "length at FK pose (mm)",
                         "residual (mm)", ""], rows)
    x, y, z, al, be, ga = fk.pose
    print(f"pose: x {x:.3f} y {y:.3f} z {z:.3f} mm, alpha {al:.5f} beta {be:.5f} gamma {ga:.5f} rad "
          f"({fk.iterations} FK iterations)")
    outside = [n for j, n in enumerate(cfg.nodes)
               if not cfg.carriage(n).travel_mm[0] <= s[j] <= cfg.carriage(n).travel_mm[1]]
    if outside:
        print(f"carriage(s) outside travel: nodes {node_span(outside)}")
    verdict = "ok" if fk.residual_mm <= alarm else (
        f"ALARM: above fk.residual_alarm_mm; largest on rope {worst + 1} ({r[worst]:+.3f} mm): "
        "a slipped rope or a bad home")
    print(f"FK residual (rms): {fk.residual_mm:.4f} mm (alarm {alarm:g} mm): {verdict}")
    rep = current_report()
    if rep is not None:   # --json: the figures as numbers beside the table's text
        rep.values.update({"pose": [float(v) for v in fk.pose], "fk_residual_mm": float(fk.residual_mm),
                           "residual_alarm_mm": alarm, "rope_residuals_mm": [float(v) for v in r],
                           "carriages_mm": {str(n): float(s[j]) for j, n in enumerate(cfg.nodes)},
                           "outside_travel": outside})
    return 0 if fk.residual_mm <= alarm and not outside else 1
