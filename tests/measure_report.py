"""Prints the measurement figures on the synthetic set: coverage, DBH errors, per-stage budget.

Run: python tests/measure_report.py [N] [SEED]   (default 1500 candidates, seed 2026)
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from measure_synth import print_summary, run_synthetic_set, summarise

if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 1500
    seed = int(sys.argv[2]) if len(sys.argv) > 2 else 2026
    t0 = time.perf_counter()
    results = run_synthetic_set(n, seed)
    dt = time.perf_counter() - t0
    print_summary(summarise(results))
    print(f"{n} candidates generated and measured in {dt:.1f} s ({1e3 * dt / n:.1f} ms each)")
