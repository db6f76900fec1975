"""``report.png``: the map with 95 % ellipses, the DBH error against truth, the uncertainty
budget bars. Uses matplotlib (the ``report`` extra), imported only here."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edge.outputs.evaluate import TruthRow, common_plane
from edge.outputs.geojson import CHI2_95_2DOF
from edge.outputs.inventory import InventoryRow
from edge.outputs.matching import match_points


def ellipse_xy(cov: np.ndarray, k2: float = CHI2_95_2DOF, n: int = 48) -> np.ndarray:
    """(n, 2) points of the ellipse x^T cov^-1 x = k2 around the origin."""
    w, v = np.linalg.eigh(cov)
    a = np.linspace(0, 2 * np.pi, n)
    circle = np.stack([np.cos(a), np.sin(a)], axis=1)
    return (circle * np.sqrt(np.maximum(w, 0) * k2)) @ v.T


def draw_report(
    path: str | Path,
    rows: Sequence[InventoryRow],
    report: Mapping[str, Any],
    truth: Sequence[TruthRow] | None = None,
    *,
    gate_m: float = 0.5,
    ellipse_scale: float = 10.0,
) -> None:
    """Write the PNG. Ellipses are drawn ``ellipse_scale`` times enlarged so cm-sized ellipses
    show on a plot-sized map (said in the legend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p_inv, p_truth = common_plane(rows, truth or [])
    fig, (ax_map, ax_err, ax_budget) = plt.subplots(1, 3, figsize=(18, 6))
    if truth:
        ax_map.scatter(*p_truth.T, s=12, c="0.6", marker="x", label="truth")
    for p, r in zip(p_inv, rows, strict=True):
        e = p + ellipse_scale * ellipse_xy(r.cov_en)
        ax_map.plot(*e.T, color="tab:green", lw=0.8)
        ax_map.add_patch(plt.Circle(tuple(p), r.dbh_cm / 200, color="tab:brown", alpha=0.7))
    ax_map.plot([], [], color="tab:green", label=f"95 % ellipse x{ellipse_scale:g}")
    ax_map.set(aspect="equal", xlabel="east (m)", ylabel="north (m)", title="tree map")
    ax_map.legend(loc="best", fontsize=8)

    if truth:
        pairs = match_points(p_inv, p_truth, gate_m)
        est = np.array([rows[i].dbh_cm for i, _ in pairs])
        true = np.array([truth[j].dbh_cm for _, j in pairs])
        sig = np.array([rows[i].sigma_dbh_cm for i, _ in pairs])
        ax_err.errorbar(true, est - true, yerr=1.96 * sig, fmt="o", ms=3, capsize=2)
        ax_err.axhline(0, color="0.5", lw=0.8)
        ax_err.set(
            xlabel="true DBH (cm)",
            ylabel="estimate - truth (cm), 95 % bars",
            title=f"DBH error ({len(pairs)} matched trees)",
        )
    else:
        ax_err.text(0.5, 0.5, "no truth given", ha="center", va="center")
        ax_err.set_axis_off()

    budget = report.get("uncertainty_budget", {}).get("observation_dbh_sigma_cm_rms", {})
    stages = [k for k, v in budget.items() if v is not None]
    ax_budget.barh(stages, [budget[k] for k in stages], color="tab:blue")
    ax_budget.set(xlabel="RMS DBH sigma per observation (cm)", title="uncertainty budget")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
