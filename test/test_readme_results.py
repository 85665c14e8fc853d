"""The README's "Results at a glance" table says what the committed reports' records say.

Every figure of the table (each method's RR, the oracle, Deep-PE's flagged shares) is recomputed from the
``records.jsonl`` of the report the row links, so a report that is regenerated without the README (or
the other way round) fails here instead of shipping a stale number.
"""

from __future__ import annotations

import functools
import json
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
COLUMNS = ("deep_pe", "cc", "fs_tcd", "ransac", "kiss_matcher")   # the table's method columns, in order

# README row label (start) -> (report folder, which records)
ROWS = {
    "real object scans, 10–30 %": ("real_dev", lambda r: r["kind"] == "object" and r["overlap"] < 0.3),
    "real object scans, > 30 %": ("real_dev", lambda r: r["kind"] == "object" and r["overlap"] >= 0.3),
    "real LiDAR pairs": ("real_dev", lambda r: r["kind"] == "outdoor"),
    "generated rooms, > 30 %": ("main", lambda r: r["set"] == "indoor_hi"),
    "generated rooms, 10–30 %": ("main", lambda r: r["set"] == "indoor_lo"),
    "generated streets": ("main", lambda r: r["set"] == "outdoor"),
    "generated LiDAR revisits": ("outdoor_revisit", lambda r: r["set"] == "outdoor_revisit"),
}


def _table() -> list[list[str]]:
    text = (REPO / "README.md").read_text()
    block = text.split("## Results at a glance", 1)[1].split("\n## ", 1)[0]
    return [[c.strip() for c in line.strip().strip("|").split("|")] for line in block.splitlines()
            if line.startswith("| ") and not line.startswith("| data set") and "---" not in line]


@functools.cache
def _records(folder: str) -> list[dict]:
    path = REPO / "benchmarks" / folder / "records.jsonl"
    return [r for r in map(json.loads, path.read_text().splitlines()) if "methods" in r]


def _pct(k: int, n: int) -> str:
    return f"{100.0 * k / n:.1f}"


def test_every_row_is_known():
    labels = [row[0] for row in _table()]
    assert len(labels) == len(ROWS)
    for label in labels:
        assert any(label.startswith(k) for k in ROWS), f"README row {label!r} has no report mapping here"


@pytest.mark.parametrize("row", _table(), ids=lambda row: row[0][:40])
def test_each_figure_matches_its_report(row):
    key = next(k for k in ROWS if row[0].startswith(k))
    folder, keep = ROWS[key]
    recs = [r for r in _records(folder) if keep(r)]
    n = int(re.search(r"\((\d+)\)$", row[0]).group(1))
    assert len(recs) == n, f"{row[0]}: {len(recs)} records"
    assert f"benchmarks/{folder}/report.md" in row[-1]
    for col, method in zip(row[1:1 + len(COLUMNS)], COLUMNS):
        ok = sum(bool(r["methods"][method]["success"]) for r in recs)
        assert col.strip("*") == _pct(ok, n), f"{row[0]} {method}: README {col}, records {_pct(ok, n)}"
    assert row[6] == _pct(sum(bool(r["oracle"]) for r in recs), n), f"{row[0]} oracle"
    dp = [r["methods"]["deep_pe"] for r in recs]
    wrong = [m for m in dp if not m["success"]]
    right = [m for m in dp if m["success"]]
    wrong_part, right_part = (p.strip() for p in row[7].split(" / "))

    def share(ms):
        k = sum(bool(m["failed"]) for m in ms)
        return f"{_pct(k, len(ms))} % ({k}/{len(ms)})" if ms else "–"
    assert wrong_part == share(wrong), f"{row[0]} wrong answers flagged"
    assert right_part == share(right), f"{row[0]} correct answers flagged"
