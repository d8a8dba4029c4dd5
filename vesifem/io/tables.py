"""Small helpers shared by demos and benchmarks: CSV tables and median timings."""

from __future__ import annotations

import csv
import time
from pathlib import Path

import numpy as np


def write_csv(path, rows: list[dict]) -> Path:
    """Write a list of equal-keyed dicts as a CSV table (header from the first row)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return path


def read_csv(path) -> list[dict]:
    """A CSV table as a list of dicts of strings (the inverse of write_csv)."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def median_time(fn, repeat: int):
    """(median wall time of ``repeat`` calls of fn(), the last return value)."""
    ts, out = [], None
    for _ in range(max(1, repeat)):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), out
