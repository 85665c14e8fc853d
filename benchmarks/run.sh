#!/usr/bin/env bash
# The commands that made benchmarks/main (data generation + benchmark). Run from the repo root after `make setup`.
set -euo pipefail
D=.venv/bin/deep-pe
$D data generate --kind indoor --split test --pairs 100 --seed 0 --bin hi --out datasets/test/indoor_hi
$D data generate --kind indoor --split test --pairs 100 --seed 10000 --bin lo --out datasets/test/indoor_lo
$D data generate --kind outdoor --split test --pairs 50 --seed 0 --out datasets/test/outdoor
$D bench --data datasets/test/indoor_hi datasets/test/indoor_lo datasets/test/outdoor --out benchmarks/main   # cc..fsv, deep_pe, peers (rerun 2026-12-20 with the final ICP, and again with the free-space stage on the published pose)
# Ablations (paper Tables E/F): three models trained with the same 3-epoch budget, then benchmarked side by side.
T="$D train --data datasets/train --val datasets/val --epochs 3 --workers 1 --threads 1 --cache runs/cache --seed 0"
$T --out runs/abl_weighted_paa_3ep.pt
$T --out runs/abl_bce_paa_3ep.pt --loss bce
$T --out runs/abl_weighted_nn_3ep.pt --ablation nn_residual
$D bench --data datasets/test/indoor_hi datasets/test/indoor_lo --evaluators cc,deep_pe --peers "" \
    --deltas 0.4 --lambdas 0.3,0.5,0.7 --extra-weights weighted_paa_3ep=runs/abl_weighted_paa_3ep.pt \
    --extra-weights bce_paa_3ep=runs/abl_bce_paa_3ep.pt --extra-weights weighted_nn_residual_3ep=runs/abl_weighted_nn_3ep.pt \
    --out benchmarks/ablation
# Visibility (issue 7): fsv's rule/margin/window/weight chosen on train/val only (benchmarks/fsv/tuning.md);
# the shipped model fine-tuned 4 more epochs with and without the visibility channel (same budget), then
# every test set benchmarked with CC, fsv and the three Deep-PE models on the same candidates.
$D data generate --kind outdoor --split val --pairs 30 --seed 0 --out datasets/val_outdoor/outdoor
.venv/bin/python benchmarks/tune_fsv.py datasets/val/indoor_hi datasets/val/indoor_lo datasets/val_outdoor/outdoor \
    datasets/train/indoor_lo:250 > runs/tune_fsv2.md    # table of benchmarks/fsv/tuning.md
F="$D train --data datasets/train --val datasets/val --epochs 4 --workers 1 --threads 1 --cache runs/cache --seed 0 \
    --init deep_pe_ros/weights/deep_pe_indoor.pt --lr 3e-4"
$F --visibility --out runs/ft_vis_4ep.pt          # shipped as deep_pe_ros/weights/deep_pe_indoor_visibility.pt
$F --out runs/ft_plain_4ep.pt
$F --visibility --out runs/ft_vis_4ep_s1.pt --seed 1    # replication with another seed
$F --out runs/ft_plain_4ep_s1.pt --seed 1
$D bench --data datasets/test/indoor_hi datasets/test/indoor_lo datasets/test/outdoor --evaluators cc,fsv,deep_pe \
    --peers "" --deltas 0.4 --lambdas 0.3,0.5,0.7 --extra-weights deep_pe_plain_ft4=runs/ft_plain_4ep.pt \
    --extra-weights deep_pe_visibility_ft4=runs/ft_vis_4ep.pt --out benchmarks/visibility
V="$D bench --data datasets/test/indoor_hi datasets/test/indoor_lo datasets/test/outdoor --evaluators cc --peers \"\" \
    --deltas 0.4 --lambdas 0.3,0.5,0.7"
$V --extra-weights deep_pe_visibility_ft4_s1=runs/ft_vis_4ep_s1.pt --out runs/bench_vis_s1     # -> replication/seed1_visibility.md
$V --extra-weights deep_pe_plain_ft4_s1=runs/ft_plain_4ep_s1.pt --out runs/bench_plain_s1    # -> replication/seed1_plain.md
$V --extra-weights deep_pe_visibility_ft4_no_sensor=runs/ft_vis_4ep.pt --no-sensor --out runs/bench_vis_nosensor
# Choosing max_violation on the validation splits (benchmarks/fsv/gate.md):
$D bench --data datasets/val/indoor_hi datasets/val/indoor_lo datasets/val_outdoor/outdoor --evaluators cc,fsv,deep_pe \
    --peers "" --deltas 0.4 --lambdas 0.5 --extra-weights deep_pe_visibility_ft4=runs/ft_vis_4ep.pt --out runs/bench_val
# Ray (issue 14): --workers 2 against serial on 48 pairs of the main benchmark (benchmarks/ray/README.md):
bash benchmarks/ray/run.sh                                   # run 1; run 2: OUT=runs/ray_bench_quiet bash benchmarks/ray/run.sh
