#!/usr/bin/env bash
# The commands that made the shipped trust heads, deep_pe_outdoor.pt and the reports of benchmarks/real_dev
# and benchmarks/trust_generated (issue: trust on real scans). Run from the repo root after `make setup`.
# Everything fitted here is fitted on generated data; ../shared/data/real/dev is only benchmarked.
set -euo pipefail
D=.venv/bin/deep-pe
G="$D data generate --quiet"
# --- generated data (seeds disjoint by split: train [0,1e6), val [1e6,2e6), test [2e6,3e6)) ---------------
$G --kind indoor --split train --pairs 150 --seed 0 --bin lo --out datasets/train/indoor_lo
$G --kind indoor --split train --pairs 100 --seed 10000 --bin hi --out datasets/train/indoor_hi
$G --kind indoor --split val --pairs 40 --seed 0 --bin lo --out datasets/val/indoor_lo
$G --kind indoor --split val --pairs 40 --seed 10000 --bin hi --out datasets/val/indoor_hi
$G --kind indoor --split val --pairs 20 --seed 20000 --bin none --out datasets/val/indoor_none
$G --kind outdoor --split train --pairs 100 --seed 0 --out datasets/train_outdoor/outdoor
$G --kind outdoor --split train --pairs 20 --seed 20000 --bin none --out datasets/train_outdoor/outdoor_none
$G --kind outdoor --split val --pairs 30 --seed 0 --out datasets/val_outdoor/outdoor
$G --kind outdoor --split val --pairs 10 --seed 20000 --bin none --out datasets/val_outdoor/outdoor_none
$G --kind object --split train --pairs 240 --seed 0 --bin lo --out datasets/train_object/object_lo
$G --kind object --split train --pairs 160 --seed 10000 --bin hi --out datasets/train_object/object_hi
$G --kind object --split train --pairs 40 --seed 20000 --bin none --out datasets/train_object/object_none
$G --kind object --split val --pairs 40 --seed 0 --bin lo --out datasets/val_object/object_lo
$G --kind object --split val --pairs 30 --seed 10000 --bin hi --out datasets/val_object/object_hi
$G --kind object --split val --pairs 16 --seed 20000 --bin none --out datasets/val_object/object_none
$G --kind object --split val --pairs 60 --seed 30000 --bin hi --out datasets/val_object/object_hi2
$G --kind object --split val --pairs 60 --seed 40000 --bin lo --out datasets/val_object/object_lo2
$G --kind outdoor --split val --pairs 30 --seed 30000 --bin lo --out datasets/val_outdoor/outdoor_lo
# --- outdoor model: the indoor model fine-tuned on generated LiDAR pairs (incl. no-overlap negatives) -------
$D train --data datasets/train_outdoor --val datasets/val_outdoor --out runs/outdoor_ft12.pt --epochs 12 \
    --workers 1 --threads 1 --cache runs/cache_outdoor --seed 0 --init deep_pe_ros/weights/deep_pe_indoor.pt --lr 3e-4
cp runs/outdoor_ft12.pt deep_pe_ros/weights/deep_pe_outdoor.pt
# --- object model candidate (runner-up, not shipped: see benchmarks/real_dev/README.md) -------------------
$D train --data datasets/train_object --val datasets/val_object --out runs/object_ft.pt --epochs 10 \
    --workers 1 --threads 1 --cache runs/cache_object --seed 0 --init deep_pe_ros/weights/deep_pe_indoor.pt --lr 3e-4
# --- per-candidate evidence of the generated sets (raw network output) -----------------------------------
P=".venv/bin/python benchmarks/trust/collect.py --out runs/cues"
$P datasets/val/indoor_lo datasets/val/indoor_hi datasets/val/indoor_none datasets/train/indoor_lo datasets/train/indoor_hi \
   datasets/val_object/object_lo datasets/val_object/object_hi datasets/val_object/object_none \
   datasets/val_object/object_hi2 datasets/val_object/object_lo2
$P datasets/val_outdoor/outdoor datasets/val_outdoor/outdoor_lo datasets/val_outdoor/outdoor_none datasets/train_outdoor/outdoor datasets/train_outdoor/outdoor_none
# --- the shipped trust heads ------------------------------------------------------------------------------
F=".venv/bin/python benchmarks/trust/fit.py --logit-jitter 2"
R=runs/cues
$F --weights deep_pe_ros/weights/deep_pe_indoor.pt --select $R/train_indoor_lo $R/train_indoor_hi \
   --calibrate $R/val_indoor_lo $R/val_indoor_hi $R/val_indoor_none                 # deep_pe_indoor.trust.json
$F --weights deep_pe_ros/weights/deep_pe_indoor.pt --preset object --select $R/train_indoor_lo $R/train_indoor_hi \
   --calibrate $R/val_object_object_lo $R/val_object_object_hi $R/val_object_object_none \
   $R/val_object_object_lo2 $R/val_object_object_hi2                               # deep_pe_indoor.object.trust.json
$F --weights deep_pe_ros/weights/deep_pe_outdoor.pt --select $R/train_outdoor_outdoor $R/train_outdoor_outdoor_none \
   --calibrate $R/val_outdoor_outdoor $R/val_outdoor_outdoor_lo $R/val_outdoor_outdoor_none  # deep_pe_outdoor.trust.json
# --- runner-up network (object fine-tune, best-validation file after 4 of its 10 epochs) and its head -----
cp runs/object_ft.pt runs/object_ft_e4.pt     # (the file as it stood after epoch 4 of the run above)
.venv/bin/python benchmarks/trust/collect.py --weights runs/object_ft_e4.pt --out runs/cues_objft ../shared/data/real/dev \
   datasets/val_object/object_lo datasets/val_object/object_hi datasets/val_object/object_none
.venv/bin/python benchmarks/trust/fit.py --weights runs/object_ft_e4.pt --preset object --select $R/train_indoor_lo \
   $R/train_indoor_hi --calibrate runs/cues_objft/val_object_object_lo runs/cues_objft/val_object_object_hi \
   runs/cues_objft/val_object_object_none
# --- benchmarks ------------------------------------------------------------------------------------------
$D bench --data ../shared/data/real/dev --extra-weights deep_pe_raw=@none \
   --extra-weights deep_pe_indoor_head=deep_pe_ros/weights/deep_pe_indoor.pt@deep_pe_ros/weights/deep_pe_indoor.trust.json \
   --extra-weights deep_pe_object_ft=runs/object_ft_e4.pt@runs/object_ft_e4.object.trust.json --out benchmarks/real_dev
$D bench --data datasets/test/indoor_hi datasets/test/indoor_lo datasets/test/outdoor --evaluators cc,mae,mse,fs_tcd,fsv,deep_pe \
   --extra-weights deep_pe_raw=@none --peers "" --out benchmarks/trust_generated
