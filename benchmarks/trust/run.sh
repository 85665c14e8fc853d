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
# object scans: the wave-relief sets (the generator before 2026-12-16, byte-identical with --relief waves) that
# the shipped object head is calibrated on, and the scattered-bump sets (the default now) of its runner-ups
W="--relief waves"
$G --kind object --split val --pairs 40 --seed 0 --bin lo --out datasets/val_object/object_lo $W
$G --kind object --split val --pairs 30 --seed 10000 --bin hi --out datasets/val_object/object_hi $W
$G --kind object --split val --pairs 16 --seed 20000 --bin none --out datasets/val_object/object_none $W
$G --kind object --split val --pairs 60 --seed 30000 --bin hi --out datasets/val_object/object_hi2 $W
$G --kind object --split val --pairs 60 --seed 40000 --bin lo --out datasets/val_object/object_lo2 $W
$G --kind object --split train --pairs 240 --seed 0 --bin lo --out datasets/train_object2/object_lo
$G --kind object --split train --pairs 160 --seed 10000 --bin hi --out datasets/train_object2/object_hi
$G --kind object --split train --pairs 40 --seed 20000 --bin none --out datasets/train_object2/object_none
$G --kind object --split val --pairs 40 --seed 0 --bin lo --out datasets/val_object2/object_lo
$G --kind object --split val --pairs 30 --seed 10000 --bin hi --out datasets/val_object2/object_hi
$G --kind object --split val --pairs 16 --seed 20000 --bin none --out datasets/val_object2/object_none
$G --kind object --split val --pairs 60 --seed 30000 --bin hi --out datasets/val_object2/object_hi2
$G --kind object --split val --pairs 60 --seed 40000 --bin lo --out datasets/val_object2/object_lo2
$G --kind outdoor --split val --pairs 30 --seed 30000 --bin lo --out datasets/val_outdoor/outdoor_lo
# --- outdoor model: the indoor model fine-tuned on generated LiDAR pairs (incl. no-overlap negatives) -------
$D train --data datasets/train_outdoor --val datasets/val_outdoor --out runs/outdoor_ft12.pt --epochs 12 \
    --workers 1 --threads 1 --cache runs/cache_outdoor --seed 0 --init deep_pe_ros/weights/deep_pe_indoor.pt --lr 3e-4
cp runs/outdoor_ft12.pt deep_pe_ros/weights/deep_pe_outdoor.pt
# --- object network candidate: the indoor network fine-tuned on the bump-relief object scans --------------
$D train --data datasets/train_object2 --val datasets/val_object2 --out runs/object_ft2.pt --epochs 10 \
    --workers 1 --threads 1 --cache runs/cache_object2 --seed 0 --init deep_pe_ros/weights/deep_pe_indoor.pt --lr 3e-4
# --- per-candidate evidence of the generated sets (raw network output) -----------------------------------
P=".venv/bin/python benchmarks/trust/collect.py"
$P --out runs/cues datasets/val/indoor_lo datasets/val/indoor_hi datasets/val/indoor_none datasets/train/indoor_lo \
   datasets/train/indoor_hi
$P --out runs/cues datasets/val_outdoor/outdoor datasets/val_outdoor/outdoor_lo datasets/val_outdoor/outdoor_none \
   datasets/train_outdoor/outdoor datasets/train_outdoor/outdoor_none
O2="datasets/val_object2/object_lo datasets/val_object2/object_hi datasets/val_object2/object_none \
    datasets/val_object2/object_hi2 datasets/val_object2/object_lo2"
$P --out runs/cues datasets/val_object/object_lo datasets/val_object/object_hi datasets/val_object/object_none \
   datasets/val_object/object_hi2 datasets/val_object/object_lo2
$P --out runs/cues2 $O2
$P --out runs/cues2 datasets/train_object2/object_lo datasets/train_object2/object_hi datasets/train_object2/object_none
$P --out runs/cues_ft2 --weights runs/object_ft2.pt $O2
# --- the trust heads --------------------------------------------------------------------------------------
F=".venv/bin/python benchmarks/trust/fit.py --logit-jitter 2"
R=runs/cues; R2=runs/cues2; C=runs/cues_ft2
CAL2="object_lo object_hi object_none object_lo2 object_hi2"
$F --weights deep_pe_ros/weights/deep_pe_indoor.pt --select $R/train_indoor_lo $R/train_indoor_hi \
   --calibrate $R/val_indoor_lo $R/val_indoor_hi $R/val_indoor_none                 # deep_pe_indoor.trust.json
$F --weights deep_pe_ros/weights/deep_pe_outdoor.pt --select $R/train_outdoor_outdoor $R/train_outdoor_outdoor_none \
   --calibrate $R/val_outdoor_outdoor $R/val_outdoor_outdoor_lo $R/val_outdoor_outdoor_none  # deep_pe_outdoor.trust.json
# object heads: the shipped one (indoor network, ranking from the indoor train pairs, calibration on the
# wave-relief object val scans) and two runner-ups: the same network calibrated on the bump-relief val scans,
# and the fine-tune (ranking on val lo2 + hi2, calibration on all five bump-relief val sets)
$F --weights deep_pe_ros/weights/deep_pe_indoor.pt --preset object --select $R/train_indoor_lo $R/train_indoor_hi \
   --calibrate $R/val_object_object_lo $R/val_object_object_hi $R/val_object_object_none \
   $R/val_object_object_lo2 $R/val_object_object_hi2                               # deep_pe_indoor.object.trust.json
$F --weights deep_pe_ros/weights/deep_pe_indoor.pt --preset object --select $R/train_indoor_lo $R/train_indoor_hi \
   --calibrate $(for s in $CAL2; do echo $R2/val_object2_$s; done) --out runs/headA.object.trust.json
$F --weights runs/object_ft2.pt --preset object --select $C/val_object2_object_lo2 $C/val_object2_object_hi2 \
   --calibrate $(for s in $CAL2; do echo $C/val_object2_$s; done) --out runs/object_ft2.object.trust.json
# the free-space stage of the indoor and outdoor heads (generated val pairs with sensors, two passes)
V=".venv/bin/python benchmarks/trust/fit_visibility.py"
$V --weights deep_pe_ros/weights/deep_pe_indoor.pt --head deep_pe_ros/weights/deep_pe_indoor.trust.json \
   --cache runs/vis_rows/indoor.jsonl datasets/val/indoor_lo datasets/val/indoor_hi datasets/val/indoor_none
$V --weights deep_pe_ros/weights/deep_pe_outdoor.pt --head deep_pe_ros/weights/deep_pe_outdoor.trust.json \
   --cache runs/vis_rows/outdoor.jsonl datasets/val_outdoor/outdoor datasets/val_outdoor/outdoor_lo datasets/val_outdoor/outdoor_none
# the heads before this stage (the runner-up rows below): as committed in 73f1e64
mkdir -p runs/heads_v1
for h in deep_pe_indoor deep_pe_outdoor deep_pe_indoor.object; do
  git show 73f1e64:deep_pe_ros/weights/$h.trust.json > runs/heads_v1/$h.trust.json
done
# (also measured, not in the report: the indoor network with a ranking fitted on the bump-relief *train* scans;
#  it chose 36 % instead of 41 % of the dev 10-30 % pairs correctly in benchmarks/trust/check.py)
$F --weights deep_pe_ros/weights/deep_pe_indoor.pt --preset object --select $R2/train_object2_object_lo \
   $R2/train_object2_object_hi --calibrate $(for s in $CAL2; do echo $R2/val_object2_$s; done) --out runs/headB.object.trust.json
# --- benchmarks ------------------------------------------------------------------------------------------
NOFS="deep_pe_no_fs_stage=@indoor:runs/heads_v1/deep_pe_indoor.trust.json,outdoor:runs/heads_v1/deep_pe_outdoor.trust.json"
$D bench --data ../shared/data/real/dev --extra-weights deep_pe_raw=@none --extra-weights "$NOFS" \
   --extra-weights "deep_pe_object_head2=@object:runs/headA.object.trust.json" \
   --extra-weights "deep_pe_object_ft2=object:runs/object_ft2.pt@object:runs/object_ft2.object.trust.json" \
   --out benchmarks/real_dev
$D bench --data datasets/test/indoor_hi datasets/test/indoor_lo datasets/test/outdoor --evaluators cc,mae,mse,fs_tcd,fsv,deep_pe \
   --extra-weights deep_pe_raw=@none --extra-weights "$NOFS" --peers "" --out benchmarks/trust_generated
# --- 2026-12-18: object scans with the fine relief, binned by directed overlap (the dev set's rule); an object
#     fine-tune on them (runs/object_ft3.pt) and heads for it. Measured with check.py, not shipped (see
#     benchmarks/real_dev/README.md) ---------------------------------------------------------------------------
G3="$G --kind object --relief fine --overlap directed"
$G3 --split train --pairs 240 --seed 0 --bin lo --out datasets/train_object3/object_lo
$G3 --split train --pairs 160 --seed 10000 --bin hi --out datasets/train_object3/object_hi
$G3 --split train --pairs 40 --seed 20000 --bin none --out datasets/train_object3/object_none
$G3 --split val --pairs 40 --seed 0 --bin lo --out datasets/val_object3/object_lo
$G3 --split val --pairs 30 --seed 10000 --bin hi --out datasets/val_object3/object_hi
$G3 --split val --pairs 16 --seed 20000 --bin none --out datasets/val_object3/object_none
$G3 --split val --pairs 60 --seed 30000 --bin hi --out datasets/val_object3/object_hi2
$G3 --split val --pairs 60 --seed 40000 --bin lo --out datasets/val_object3/object_lo2
# the fine-tune used the first 100 hi / 180 lo / 20 none train pairs and val lo + hi + none (the session's time)
sub() { mkdir -p "$2"; for f in $(ls "$1"/pair_*.npz | head -"$3"); do ln -sf "$(realpath "$f")" "$2"/; done; }
sub datasets/train_object3/object_hi datasets/train_object3s/object_hi 100
sub datasets/train_object3/object_lo datasets/train_object3s/object_lo 180
sub datasets/train_object3/object_none datasets/train_object3s/object_none 20
for s in object_lo object_hi object_none; do sub datasets/val_object3/$s datasets/val_object3s/$s 100; done
$D train --data datasets/train_object3s --val datasets/val_object3s --out runs/object_ft3.pt --epochs 8 \
    --workers 2 --threads 2 --cache runs/cache_object3 --seed 0 --init deep_pe_ros/weights/deep_pe_indoor.pt --lr 3e-4
V3="datasets/val_object3/object_lo datasets/val_object3/object_hi datasets/val_object3/object_none"
$P --out runs/cues3 $V3 datasets/val_object3/object_hi2 datasets/val_object3/object_lo2 ../shared/data/real/dev
$P --out runs/cues_ft3 --weights runs/object_ft3.pt ../shared/data/real/dev $V3
R3=runs/cues3; C3=runs/cues_ft3; OBJ_HEAD=deep_pe_ros/weights/deep_pe_indoor.object.trust.json
$F --weights deep_pe_ros/weights/deep_pe_indoor.pt --select-from $OBJ_HEAD --calibrate $R3/val_object3_object_lo \
   $R3/val_object3_object_hi $R3/val_object3_object_none $R3/val_object3_object_lo2 $R3/val_object3_object_hi2 \
   --out runs/head3.object.trust.json          # the shipped network and ranking, calibrated on the fine scans
$F --weights runs/object_ft3.pt --select $C3/val_object3_object_lo $C3/val_object3_object_hi \
   --calibrate $C3/val_object3_object_lo $C3/val_object3_object_hi $C3/val_object3_object_none --out runs/ft3_own.object.trust.json
$F --weights runs/object_ft3.pt --select-from $OBJ_HEAD \
   --calibrate $C3/val_object3_object_lo $C3/val_object3_object_hi $C3/val_object3_object_none --out runs/ft3_from.object.trust.json
K=".venv/bin/python benchmarks/trust/check.py"
$K --head $OBJ_HEAD $R3/real_dev; $K --head runs/head3.object.trust.json $R3/real_dev; $K $R3/real_dev
$K $C3/real_dev; for h in $OBJ_HEAD runs/ft3_own.object.trust.json runs/ft3_from.object.trust.json; do $K --head $h $C3/real_dev; done
# --- 2026-12-20: the final point-to-plane ICP (icp_iters 20, one voxel). Which variant, chosen on the dev set
#     (the val indoor_lo rows beside it are generated); two ideas built on it, measured and not taken -------
$G --kind indoor --split val --pairs 40 --seed 0 --bin lo --out datasets/val/indoor_lo
.venv/bin/python benchmarks/real_dev/final_icp.py ../shared/data/real/dev ../shared/data/real/3dmatch_demo.npz \
    datasets/val/indoor_lo --variants plane:1,plane:2,point:1,point:2
.venv/bin/python benchmarks/real_dev/icp_rerank.py ../shared/data/real/dev datasets/val/indoor_lo --m 1,2,4,8,16
.venv/bin/python benchmarks/real_dev/refine_rescore.py ../shared/data/real/dev --m 4,8
# the free-space stage refitted on what the pipeline answers with the final ICP (same pairs, same command;
# the heads' first stage unchanged), then the two reports again (the runner-up rows whose files live in
# runs/ only were left out)
$G --kind indoor --split val --pairs 40 --seed 10000 --bin hi --out datasets/val/indoor_hi
$G --kind indoor --split val --pairs 20 --seed 20000 --bin none --out datasets/val/indoor_none
# both heads' free-space stages, rows cached under $1 (the same val pairs every time)
fit_stages() {
  $V --weights deep_pe_ros/weights/deep_pe_indoor.pt --head deep_pe_ros/weights/deep_pe_indoor.trust.json \
     --cache "$1"/indoor.jsonl datasets/val/indoor_lo datasets/val/indoor_hi datasets/val/indoor_none
  $V --weights deep_pe_ros/weights/deep_pe_outdoor.pt --head deep_pe_ros/weights/deep_pe_outdoor.trust.json \
     --cache "$1"/outdoor.jsonl datasets/val_outdoor/outdoor datasets/val_outdoor/outdoor_lo \
     datasets/val_outdoor/outdoor_none
}
fit_stages runs/vis_rows_icp
$D bench --data ../shared/data/real/dev --extra-weights deep_pe_raw=@none --extra-weights "$NOFS" --out benchmarks/real_dev
$D bench --data datasets/test/indoor_hi datasets/test/indoor_lo datasets/test/outdoor --evaluators cc,mae,mse,fs_tcd,fsv,deep_pe \
   --extra-weights deep_pe_raw=@none --extra-weights "$NOFS" --peers "" --out benchmarks/trust_generated
.venv/bin/python benchmarks/real_dev/per_pair.py
# --- 2026-12-20 (evening): a seeded cap on ICP's source keypoints (measured, not taken), and the free-space
#     stage judging the published (ICP-refined) pose: which violation, then the stage refitted and the reports again
.venv/bin/python benchmarks/real_dev/final_icp.py ../shared/data/real/dev ../shared/data/real/3dmatch_demo.npz \
    datasets/val/indoor_lo --variants plane:1,plane:1:2000,plane:1:1000,plane:1:500
.venv/bin/python benchmarks/trust/violation_after_icp.py --cache runs/postvis2/val_indoor.jsonl \
    datasets/val/indoor_lo datasets/val/indoor_hi datasets/val/indoor_none
.venv/bin/python benchmarks/trust/violation_after_icp.py --cache runs/postvis2/val_outdoor.jsonl \
    datasets/val_outdoor/outdoor datasets/val_outdoor/outdoor_lo datasets/val_outdoor/outdoor_none
fit_stages runs/vis_rows_postvis
$D bench --data ../shared/data/real/dev --extra-weights deep_pe_raw=@none --extra-weights "$NOFS" --out benchmarks/real_dev
$D bench --data datasets/test/indoor_hi datasets/test/indoor_lo datasets/test/outdoor --evaluators cc,mae,mse,fs_tcd,fsv,deep_pe \
   --extra-weights deep_pe_raw=@none --extra-weights "$NOFS" --peers "" --out benchmarks/trust_generated
.venv/bin/python benchmarks/real_dev/per_pair.py
# --- 2026-12-21 (night): the parallel-scanner violation as a ranking cue beside the object head, fitted on the
#     wave-relief val sets (above), counted on the bump- and fine-relief val sets (above; val_object3 without
#     object_none) and the dev dragon; concatenated multi-scale FPFH. Measured, not taken -------------------------
.venv/bin/python benchmarks/real_dev/violation_rank.py --cache runs/violation_rank --pattern 'dragon*' \
   --fit datasets/val_object/object_{lo,hi,none,lo2,hi2} \
   --held datasets/val_object2/object_{lo,hi,none,lo2,hi2} datasets/val_object3/object_{lo,hi,lo2,hi2} \
   --data ../shared/data/real/dev
.venv/bin/python benchmarks/features/multiscale_fpfh.py ../shared/data/real/dev --pattern 'dragon*' --radii 5 3,5,8 4,6 5,8 3,5
.venv/bin/python benchmarks/features/multiscale_fpfh.py ../shared/data/real/dev --pattern 'dragon*' --lo 0.3 --hi 1.01 \
   --radii 5 3,5,8 4,6
