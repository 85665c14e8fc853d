#!/usr/bin/env bash
# The commands that made every shipped file of deep_pe_ros/weights/ (networks *.pt, trust heads *.trust.json),
# and the comparison models that benchmarks/ablation and benchmarks/visibility benchmark beside them (runs/,
# not shipped). Which command makes which file: training/README.md. Run from the repo root after `make setup`:
#   bash training/run.sh [indoor] [comparisons] [outdoor] [heads]      (no argument: all four, in this order)
# Everything is fitted on generated data; ../shared/data/real/dev is only benchmarked (benchmarks/real_dev).
# The sections run in this order because the heads reuse folder names of the network sets (see `heads`).
set -euo pipefail
cd "$(dirname "$0")/.."
D=.venv/bin/deep-pe
G="$D data generate --quiet"
STEPS=${*:-indoor comparisons outdoor heads}
want() { [[ " $STEPS " == *" $1 "* ]]; }

# --- indoor: deep_pe_indoor.pt, then deep_pe_indoor_visibility.pt (deep_pe_ros/weights/MODEL.md) ------------
# Seeds are disjoint by split: train [0,1e6), val [1e6,2e6), test [2e6,3e6). The shipped indoor network was
# trained on pairs of an earlier generator revision (MODEL.md, Data), stopped after 7 of the 12 epochs, and is
# its best validation epoch (3); a rerun makes a comparable file, not the same bytes.
indoor_sets() {
  $G --kind indoor --split train --pairs 360 --seed 0 --bin lo --out datasets/train/indoor_lo
  $G --kind indoor --split train --pairs 300 --seed 10000 --bin hi --out datasets/train/indoor_hi
  $G --kind indoor --split val --pairs 40 --seed 0 --bin lo --out datasets/val/indoor_lo
  $G --kind indoor --split val --pairs 40 --seed 10000 --bin hi --out datasets/val/indoor_hi
}
# the visibility fine-tunes: 4 more epochs of the shipped indoor network, with and without the visibility channel
finetune() {
  $D train --data datasets/train --val datasets/val --epochs 4 --workers 1 --threads 1 --cache runs/cache --seed 0 \
      --init deep_pe_ros/weights/deep_pe_indoor.pt --lr 3e-4 "$@"
}
if want indoor; then
  indoor_sets
  $D train --data datasets/train --val datasets/val --out deep_pe_ros/weights/deep_pe_indoor.pt \
      --epochs 12 --workers 2 --threads 1 --cache runs/cache --seed 0
  finetune --visibility --out runs/ft_vis_4ep.pt
  cp runs/ft_vis_4ep.pt deep_pe_ros/weights/deep_pe_indoor_visibility.pt
fi

# --- comparisons (not shipped): the models benchmarks/ablation and benchmarks/visibility compare ----------------
if want comparisons; then
  want indoor || indoor_sets            # the networks' sets (a `heads` run since replaced part of them)
  # ablations (paper Tables E/F): three models trained from scratch with the same 3-epoch budget
  ablation() {
    $D train --data datasets/train --val datasets/val --epochs 3 --workers 1 --threads 1 --cache runs/cache --seed 0 "$@"
  }
  ablation --out runs/abl_weighted_paa_3ep.pt
  ablation --out runs/abl_bce_paa_3ep.pt --loss bce
  ablation --out runs/abl_weighted_nn_3ep.pt --ablation nn_residual
  # the visibility fine-tune's equal-budget baseline, and both again with another seed (replication)
  [ -e runs/ft_vis_4ep.pt ] || finetune --visibility --out runs/ft_vis_4ep.pt
  finetune --out runs/ft_plain_4ep.pt
  finetune --visibility --out runs/ft_vis_4ep_s1.pt --seed 1
  finetune --out runs/ft_plain_4ep_s1.pt --seed 1
fi

# --- outdoor: deep_pe_outdoor.pt, the indoor network fine-tuned on generated LiDAR pairs (incl. no-overlap) -------
# The street sets and the LiDAR revisits (5-30 m apart, any heading) that the outdoor network and its head share:
# train_revisit for the network's last epochs and the head's ranking, val_revisit2 for the network's epoch choice,
# the head's calibration and its free-space stage. Made once per run, whichever section asks first.
outdoor_sets() {
  [ -n "${OUTDOOR_SETS_MADE:-}" ] && return
  $G --kind outdoor --split train --pairs 100 --seed 0 --out datasets/train_outdoor/outdoor
  $G --kind outdoor --split train --pairs 20 --seed 20000 --bin none --out datasets/train_outdoor/outdoor_none
  $G --kind outdoor --split val --pairs 30 --seed 0 --out datasets/val_outdoor/outdoor
  $G --kind outdoor --split val --pairs 10 --seed 20000 --bin none --out datasets/val_outdoor/outdoor_none
  $G --kind outdoor --split train --pairs 120 --seed 50000 --bin revisit --out datasets/train_revisit/outdoor_revisit
  $G --kind outdoor --split val --pairs 60 --seed 60000 --bin revisit --out datasets/val_revisit2/outdoor_revisit
  OUTDOOR_SETS_MADE=1
}
if want outdoor; then
  outdoor_sets
  # deep-pe train builds candidates with the pair kind's preset: a rerun's 12 epochs here see the learned
  # descriptor at N = 5000, where the shipped network's saw FPFH at N = 2500 (comparable, not the same bytes)
  $D train --data datasets/train_outdoor --val datasets/val_outdoor --out runs/outdoor_ft12.pt --epochs 12 \
      --workers 1 --threads 1 --cache runs/cache_outdoor --seed 0 --init deep_pe_ros/weights/deep_pe_indoor.pt --lr 3e-4
  # then 8 epochs more on streets and LiDAR revisits (5-30 m apart, any heading), with the preset's candidates
  # (learned descriptor, N = 5000); val_revisit2 joins the street val set, val_revisit stays out (the `heads` check).
  # The shipped file's meta.init reads deep_pe_ros/weights/deep_pe_outdoor.pt: the outdoor_ft12 network, shipped then.
  rm -rf runs/ft_rev && mkdir -p runs/ft_rev/train runs/ft_rev/val
  cp -al datasets/train_outdoor/outdoor datasets/train_outdoor/outdoor_none datasets/train_revisit/outdoor_revisit runs/ft_rev/train/
  cp -al datasets/val_outdoor/outdoor datasets/val_outdoor/outdoor_none datasets/val_revisit2/outdoor_revisit runs/ft_rev/val/
  $D train --data runs/ft_rev/train --val runs/ft_rev/val --out runs/outdoor_rev_ft.pt --epochs 8 --workers 2 \
      --threads 2 --cache runs/cache_outdoor_rev --seed 0 --init runs/outdoor_ft12.pt --lr 3e-4
  cp runs/outdoor_rev_ft.pt deep_pe_ros/weights/deep_pe_outdoor.pt
fi

# --- heads: deep_pe_indoor.trust.json, deep_pe_indoor.object.trust.json, deep_pe_outdoor.trust.json ------------
# The heads were fitted after the networks, on sets that replace or join the networks' folders: the indoor
# train sets are regenerated smaller (150 lo / 100 hi; the generator removes the pairs of a larger earlier run),
# and val/indoor_none and val_outdoor/outdoor_lo join folders no network was validated on. Rerunning `indoor` or
# `comparisons` afterwards regenerates the networks' sets. The cue-set names (runs/cues/SPLIT_SET,
# runs/cues5k/SPLIT_SET) are the ones each head's `meta` records.
if want heads; then
  $G --kind indoor --split train --pairs 150 --seed 0 --bin lo --out datasets/train/indoor_lo
  $G --kind indoor --split train --pairs 100 --seed 10000 --bin hi --out datasets/train/indoor_hi
  $G --kind indoor --split val --pairs 40 --seed 0 --bin lo --out datasets/val/indoor_lo
  $G --kind indoor --split val --pairs 40 --seed 10000 --bin hi --out datasets/val/indoor_hi
  $G --kind indoor --split val --pairs 20 --seed 20000 --bin none --out datasets/val/indoor_none
  outdoor_sets
  $G --kind outdoor --split val --pairs 30 --seed 30000 --bin lo --out datasets/val_outdoor/outdoor_lo
  # the revisit val set (seed 50000) stays out of every fit, for check.py
  $G --kind outdoor --split val --pairs 60 --seed 50000 --bin revisit --out datasets/val_revisit/outdoor_revisit
  # object scans with the wave relief (the generator before 2026-12-16, byte-identical with --relief waves),
  # which the shipped object head is calibrated on
  W="--relief waves"
  $G --kind object --split val --pairs 40 --seed 0 --bin lo --out datasets/val_object/object_lo $W
  $G --kind object --split val --pairs 30 --seed 10000 --bin hi --out datasets/val_object/object_hi $W
  $G --kind object --split val --pairs 16 --seed 20000 --bin none --out datasets/val_object/object_none $W
  $G --kind object --split val --pairs 60 --seed 30000 --bin hi --out datasets/val_object/object_hi2 $W
  $G --kind object --split val --pairs 60 --seed 40000 --bin lo --out datasets/val_object/object_lo2 $W
  # per-candidate evidence (raw network output) of every set
  P=".venv/bin/python training/collect.py"
  $P --out runs/cues datasets/val/indoor_lo datasets/val/indoor_hi datasets/val/indoor_none datasets/train/indoor_lo \
     datasets/train/indoor_hi
  # (outdoor: the preset's learned descriptor and N = 5000 correspondences, hence runs/cues5k)
  $P --out runs/cues5k datasets/val_revisit/outdoor_revisit datasets/val_revisit2/outdoor_revisit \
     datasets/train_revisit/outdoor_revisit datasets/val_outdoor/outdoor datasets/val_outdoor/outdoor_lo \
     datasets/val_outdoor/outdoor_none datasets/train_outdoor/outdoor datasets/train_outdoor/outdoor_none
  $P --out runs/cues datasets/val_object/object_lo datasets/val_object/object_hi datasets/val_object/object_none \
     datasets/val_object/object_hi2 datasets/val_object/object_lo2
  # first stage (ranking and calibration); each writes WEIGHTS_STEM[.PRESET].trust.json beside the weights
  F=".venv/bin/python training/fit.py --logit-jitter 2"
  R=runs/cues
  $F --weights deep_pe_ros/weights/deep_pe_indoor.pt --select $R/train_indoor_lo $R/train_indoor_hi \
     --calibrate $R/val_indoor_lo $R/val_indoor_hi $R/val_indoor_none                 # deep_pe_indoor.trust.json
  R5=runs/cues5k
  $F --weights deep_pe_ros/weights/deep_pe_outdoor.pt --select $R5/train_outdoor_outdoor $R5/train_outdoor_outdoor_none \
     $R5/train_revisit_outdoor_revisit --calibrate $R5/val_outdoor_outdoor $R5/val_outdoor_outdoor_lo \
     $R5/val_outdoor_outdoor_none $R5/val_revisit2_outdoor_revisit                      # deep_pe_outdoor.trust.json
  $F --weights deep_pe_ros/weights/deep_pe_indoor.pt --preset object --select $R/train_indoor_lo $R/train_indoor_hi \
     --calibrate $R/val_object_object_lo $R/val_object_object_hi $R/val_object_object_none \
     $R/val_object_object_lo2 $R/val_object_object_hi2                               # deep_pe_indoor.object.trust.json
  # the free-space stage of the indoor and outdoor heads (generated val pairs with sensors, two passes; it is
  # written into the head file). The object head has none: object scans carry no sensor model.
  V=".venv/bin/python training/fit_visibility.py"
  $V --weights deep_pe_ros/weights/deep_pe_indoor.pt --head deep_pe_ros/weights/deep_pe_indoor.trust.json \
     --cache runs/vis_rows/indoor.jsonl datasets/val/indoor_lo datasets/val/indoor_hi datasets/val/indoor_none
  $V --weights deep_pe_ros/weights/deep_pe_outdoor.pt --head deep_pe_ros/weights/deep_pe_outdoor.trust.json \
     --cache runs/vis_rows/outdoor5k.jsonl datasets/val_outdoor/outdoor datasets/val_outdoor/outdoor_lo \
     datasets/val_outdoor/outdoor_none datasets/val_revisit2/outdoor_revisit
  # the fitted heads on their calibration cues (chosen candidate before refinement, λ = 0.5): a quick check
  # before the full reports, every one that runs Deep-PE with the shipped heads
  # (bash benchmarks/run.sh main outdoor_revisit trust_generated real_dev loop_closure sources features)
  K=".venv/bin/python training/check.py"
  $K --head deep_pe_ros/weights/deep_pe_indoor.trust.json $R/val_indoor_lo $R/val_indoor_hi $R/val_indoor_none
  $K --head deep_pe_ros/weights/deep_pe_indoor.object.trust.json $R/val_object_object_lo $R/val_object_object_hi
  $K --head deep_pe_ros/weights/deep_pe_outdoor.trust.json $R5/val_outdoor_outdoor $R5/val_outdoor_outdoor_lo \
     $R5/val_revisit_outdoor_revisit                       # the held-out revisits: in no fit of this head
fi

# --- descriptor: deep_pe_ros/weights/descriptor.pt, the learned matching descriptor (features: learned; the
#     outdoor preset's: benchmarks/features). Its own generated sets (train seeds 20000 +, val seeds 20000 + of
#     the val split), every world kind; the epoch kept is the one that matches the most val counterparts.
if want descriptor; then
  $G --kind object --split train --pairs 120 --bin any --seed 20000 --out datasets/train_desc/object
  $G --kind indoor --split train --pairs 120 --bin any --seed 20000 --out datasets/train_desc/indoor
  $G --kind outdoor --split train --pairs 60 --bin any --seed 20000 --out datasets/train_desc/outdoor
  $G --kind object --split val --pairs 30 --bin lo --seed 20000 --out datasets/val_desc/object_lo
  $G --kind indoor --split val --pairs 30 --bin lo --seed 20000 --out datasets/val_desc/indoor_lo
  .venv/bin/python training/train_descriptor.py --train datasets/train_desc/object datasets/train_desc/indoor \
      datasets/train_desc/outdoor --val datasets/val_desc/object_lo datasets/val_desc/indoor_lo \
      --epochs 12 --out deep_pe_ros/weights/descriptor.pt
fi

