"""``edge demo``: simulate a short forest drive, replay it through the whole pipeline, print the
tree inventory with its uncertainties and its evaluation against the simulated truth."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from edge.outputs.evaluate import evaluate, read_truth

DEFAULT_OUT = Path("edge-demo")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("demo", help="simulate a forest drive, replay it, show the result")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"folder (default {DEFAULT_OUT})")
    p.add_argument("--seconds", type=float, default=60.0, help="length of the drive (s)")
    p.add_argument("--seed", type=int, default=0, help="forest and noise seed")
    p.add_argument("--range", type=float, default=6.0, help="evaluate trees this close (m)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from edge.pipeline.run import run_replay
    from edge.sim.run import SimConfig, simulate

    console = Console()
    start = time.perf_counter()
    with console.status(f"simulating {args.seconds:.0f} s of driving through a forest ..."):
        sim = simulate(
            args.out / "sim", SimConfig(seed=args.seed, seconds=args.seconds, camera=False)
        )
    sim_s = time.perf_counter() - start
    with console.status("replaying the recording through the pipeline (LiDAR-only) ..."):
        outcome = run_replay(sim.recording, args.out / "replay", progress=False)
    total_s = time.perf_counter() - start
    truth = read_truth(sim.truth_csv)
    figures = evaluate(outcome.rows, truth, range_m=args.range)

    table = Table(title=f"Tree inventory ({len(outcome.rows)} trees)", show_lines=False)
    for col in ("id", "latitude", "longitude", "± pos (cm)", "DBH (cm)", "n_obs", "based on"):
        table.add_column(col, justify="right" if col not in ("based on",) else "left")
    for r in outcome.rows:
        pos_sigma = 100 * float(np.sqrt((r.sigma_east_m**2 + r.sigma_north_m**2) / 2))
        table.add_row(
            str(r.tree_id),
            f"{r.latitude:.7f}",
            f"{r.longitude:.7f}",
            f"{pos_sigma:.1f}",
            f"{r.dbh_cm:.1f} ± {r.sigma_dbh_cm:.1f}",
            str(r.n_obs),
            r.based_on,
        )
    console.print(table)
    ev = figures.to_dict()
    console.print(f"[bold]Evaluation against the simulated truth (trees within {args.range:g} m):")
    console.print(json.dumps({k: v for k, v in ev.items() if v is not None}, indent=1))
    console.print(
        f"simulated {args.seconds:.0f} s in {sim_s:.1f} s, replayed in "
        f"{outcome.report['wall_s']:.1f} s, total {total_s:.1f} s; files in {args.out}/"
    )
    return 0
