#!/usr/bin/env bash
# The commands that made benchmarks/main (data generation + benchmark). Run from the repo root after `make setup`.
set -euo pipefail
D=.venv/bin/deep-pe
$D data generate --kind indoor --split test --pairs 100 --seed 0 --bin hi --out datasets/test/indoor_hi
$D data generate --kind indoor --split test --pairs 100 --seed 10000 --bin lo --out datasets/test/indoor_lo
$D data generate --kind outdoor --split test --pairs 50 --seed 0 --out datasets/test/outdoor
$D bench --data datasets/test/indoor_hi datasets/test/indoor_lo datasets/test/outdoor --out benchmarks/main
