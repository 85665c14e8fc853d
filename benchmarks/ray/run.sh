#!/usr/bin/env bash
# The commands behind benchmarks/ray/README.md: the main benchmark (every evaluator and peer) on the
# first 16 pairs of each test set (48 pairs), on a local Ray with 2 workers and serially, one after the
# other, then the pair-by-pair comparison and the per-pair costs; serially again with one thread per
# library (as each Ray worker runs); KISS-Matcher alone, serially twice (is the peer repeatable?).
# Run from the repo root after `make setup` and `bash benchmarks/run.sh data` (the test sets).
# COPY_TO=benchmarks/ray/run1 (or run2) copies the three benchmark folders' report.md and records.jsonl there,
# as committed; `bash benchmarks/run.sh ray` does that for run1.
set -euo pipefail
cd "$(dirname "$0")/../.."
D=.venv/bin/deep-pe
DATA="datasets/test/indoor_hi datasets/test/indoor_lo datasets/test/outdoor"
# FPFH on every set: run 2 predates the outdoor preset's learned descriptor (2026-12-22), run 1 keeps FPFH so
# that the two runs compare, and what they compare (workers 2 against serial) does not depend on the descriptor
F="--features fpfh"
OUT=${OUT:-runs/ray_bench}     # run 1: runs/ray_bench, run 2: OUT=runs/ray_bench_quiet
mkdir -p "$OUT"
rm -rf "$OUT/serial" "$OUT/ray2" "$OUT/serial_1thread" "$OUT/kiss_a" "$OUT/kiss_b"
uptime
/usr/bin/time -f "ray2 wall %e s" $D bench --data $DATA $F --limit 16 --quiet --workers 2 --out "$OUT/ray2" > "$OUT/ray2.md"
uptime
/usr/bin/time -f "serial wall %e s" $D bench --data $DATA $F --limit 16 --quiet --out "$OUT/serial" > "$OUT/serial.md"
uptime
.venv/bin/python benchmarks/ray/compare.py "$OUT/serial" "$OUT/ray2"
/usr/bin/time -f "serial 1-thread wall %e s" env OMP_NUM_THREADS=1 $D bench --data $DATA $F --limit 16 --quiet \
    --out "$OUT/serial_1thread" > "$OUT/serial_1thread.md"
uptime
.venv/bin/python benchmarks/ray/compare.py "$OUT/serial" "$OUT/serial_1thread"
for run in a b; do
  $D bench --data $DATA $F --limit 16 --quiet --evaluators cc --peers kiss_matcher --out "$OUT/kiss_$run" > /dev/null
done
.venv/bin/python benchmarks/ray/compare.py "$OUT/kiss_a" "$OUT/kiss_b"
if [ -n "${COPY_TO:-}" ]; then
  for d in serial ray2 serial_1thread; do
    mkdir -p "$COPY_TO/$d"
    grep -v '^!\[' "$OUT/$d/report.md" > "$COPY_TO/$d/report.md"    # the plots stay in $OUT
    cp "$OUT/$d/records.jsonl" "$COPY_TO/$d/"
  done
fi
