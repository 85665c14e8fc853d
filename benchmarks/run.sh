#!/usr/bin/env bash
# The commands that regenerate the committed reports under benchmarks/ (index: benchmarks/README.md).
# Run from the repo root after `make setup`:
#   bash benchmarks/run.sh [data] [main] [outdoor_revisit] [trust_generated] [real_dev] [ablation] [visibility] [ray]
#                          [loop_closure] [sources] [features] [shortlist] [lidar_beams]
# (no argument: all of them, in this order). The generated test sets (`data`) are made when missing.
# `ablation` and `visibility` read comparison models from runs/: `bash training/run.sh comparisons` trains them.
# `real_dev` reads the real pairs of ../shared/data/real/dev (outside the repo).
# A bench folder resumes from its records.jsonl when the options and models are unchanged (then only the
# report is rendered again); FRESH=1 removes the records first, so that every pair runs again.
set -euo pipefail
cd "$(dirname "$0")/.."
D=.venv/bin/deep-pe
STEPS=${*:-data main outdoor_revisit trust_generated real_dev ablation visibility ray loop_closure sources features shortlist lidar_beams}
want() { [[ " $STEPS " == *" $1 "* ]]; }
fresh() { if [ -n "${FRESH:-}" ]; then rm -f "$1/records.jsonl"; fi; }
TEST="datasets/test/indoor_hi datasets/test/indoor_lo datasets/test/outdoor"

# --- data: the generated test sets (seeds [2e6, 3e6), disjoint from train and val) ----------------------------
gen() {  # OUT ARGS...: generate unless OUT already holds a set
  local out=$1; shift
  [ -e "$out/manifest.json" ] || $D data generate --quiet "$@" --out "$out"
}
if want data || want main || want trust_generated || want ablation || want visibility || want ray || want sources \
    || want features; then
  gen datasets/test/indoor_hi --kind indoor --split test --pairs 100 --seed 0 --bin hi
  gen datasets/test/indoor_lo --kind indoor --split test --pairs 100 --seed 10000 --bin lo
  gen datasets/test/outdoor --kind outdoor --split test --pairs 50 --seed 0
fi
if want data || want outdoor_revisit || want sources || want features; then  # LiDAR revisits 5-30 m apart, any relative heading (scenes 2 050 000 +)
  gen datasets/test/outdoor_revisit --kind outdoor --split test --pairs 60 --seed 50000 --bin revisit
fi

# --- main: every evaluator and peer on the three test sets --------------------------------------------------------
if want main; then
  fresh benchmarks/main
  $D bench --data $TEST --out benchmarks/main
fi

# --- outdoor_revisit: LiDAR loop-closure-like pairs (5-30 m apart, any relative heading, opposite passes
#     included): every evaluator beside RANSAC and KISS-Matcher, binned by distance and direction ----------------
if want outdoor_revisit; then
  fresh benchmarks/outdoor_revisit
  $D bench --data datasets/test/outdoor_revisit --peers ransac,kiss_matcher --out benchmarks/outdoor_revisit
fi

# --- trust_generated: the trust heads on the same test sets, beside the raw network and the heads before their
#     free-space stage (the heads of commit 73f1e64, written to runs/heads_v1/) ---------------------------------
heads_v1() {
  mkdir -p runs/heads_v1
  for h in deep_pe_indoor deep_pe_outdoor deep_pe_indoor.object; do
    git show 73f1e64:deep_pe_ros/weights/$h.trust.json > runs/heads_v1/$h.trust.json
  done
}
NOFS="deep_pe_no_fs_stage=@indoor:runs/heads_v1/deep_pe_indoor.trust.json,outdoor:runs/heads_v1/deep_pe_outdoor.trust.json"
if want trust_generated; then
  heads_v1
  fresh benchmarks/trust_generated
  $D bench --data $TEST --evaluators cc,mae,mse,fs_tcd,fsv,deep_pe --extra-weights deep_pe_raw=@none \
      --extra-weights "$NOFS" --peers "" --out benchmarks/trust_generated
fi

# --- real_dev: the 74 real pairs (choosing between variants fitted on generated data), then the per-pair table
#     of its README from the report's records ------------------------------------------------------------------
if want real_dev; then
  heads_v1
  fresh benchmarks/real_dev
  $D bench --data ../shared/data/real/dev --extra-weights deep_pe_raw=@none --extra-weights "$NOFS" \
      --out benchmarks/real_dev
  .venv/bin/python benchmarks/real_dev/per_pair.py
fi

# --- ablation (paper Tables E/F): three models of the same 3-epoch budget (runs/abl_*.pt) side by side ---------
if want ablation; then
  fresh benchmarks/ablation
  $D bench --data datasets/test/indoor_hi datasets/test/indoor_lo --evaluators cc,deep_pe --peers "" \
      --deltas 0.4 --lambdas 0.3,0.5,0.7 --extra-weights weighted_paa_3ep=runs/abl_weighted_paa_3ep.pt \
      --extra-weights bce_paa_3ep=runs/abl_bce_paa_3ep.pt --extra-weights weighted_nn_residual_3ep=runs/abl_weighted_nn_3ep.pt \
      --out benchmarks/ablation
fi

# --- visibility: CC, fsv and the Deep-PE models with and without the visibility channel on the same candidates
#     (runs/ft_vis_4ep.pt is the shipped deep_pe_indoor_visibility.pt); replication/ holds the report of each
#     second-seed model and of the visibility model run without sensor models --------------------------------------
vis_bench() {  # OUT ARGS...
  local out=$1; shift
  fresh "$out"
  $D bench --data $TEST --evaluators cc --peers "" --deltas 0.4 --lambdas 0.3,0.5,0.7 --features fpfh \
      --max-correspondences 2500 "$@" --out "$out"
}
# --features fpfh --max-correspondences 2500: the visibility models were compared on FPFH candidates at
# N = 2500 on every set (before the outdoor preset's learned descriptor, 2026-12-22, and its N = 5000,
# 2026-12-24). The committed report's outdoor deep_pe row used the outdoor trust head of its day (git).
if want visibility; then
  fresh benchmarks/visibility
  $D bench --data $TEST --evaluators cc,fsv,deep_pe --peers "" --deltas 0.4 --lambdas 0.3,0.5,0.7 --features fpfh \
      --max-correspondences 2500 --extra-weights deep_pe_plain_ft4=runs/ft_plain_4ep.pt --extra-weights deep_pe_visibility_ft4=runs/ft_vis_4ep.pt \
      --out benchmarks/visibility
  R=benchmarks/visibility/replication
  vis_bench runs/bench_vis_s1 --extra-weights deep_pe_visibility_ft4_s1=runs/ft_vis_4ep_s1.pt
  grep -v '^!\[' runs/bench_vis_s1/report.md > $R/seed1_visibility.md      # the plots stay in runs/
  vis_bench runs/bench_plain_s1 --extra-weights deep_pe_plain_ft4_s1=runs/ft_plain_4ep_s1.pt
  grep -v '^!\[' runs/bench_plain_s1/report.md > $R/seed1_plain.md
  vis_bench runs/bench_vis_nosensor --extra-weights deep_pe_visibility_ft4_no_sensor=runs/ft_vis_4ep.pt --no-sensor
  grep -v '^!\[' runs/bench_vis_nosensor/report.md > $R/visibility_model_without_sensor.md
fi

# --- ray: the main benchmark on 48 pairs, --workers 2 against serial (benchmarks/ray/README.md) -----------------
if want ray; then
  OUT=runs/ray_bench COPY_TO=benchmarks/ray/run1 bash benchmarks/ray/run.sh
fi

# --- loop_closure: generated loop bags, gates fitted on two calibration bags, every policy on four sequences -----
if want loop_closure; then
  bash benchmarks/loop_closure/run.sh
fi

# --- sources: candidates from SC2-PCR, KISS-Matcher, Open3D RANSAC and SC2-PCR on a second FPFH radius, per source
#     and their union, Deep-PE choosing (generated outdoor, the 8 dev LiDAR pairs, outdoor_revisit, and the loop-closure
#     bags' street candidates when the bags exist) --
if want sources; then
  LOOP_BAGS=${LOOP_BAGS:-/tmp/loop_bags}     # the loop-closure report's bags (benchmarks/loop_closure/run.sh)
  if [ ! -e datasets/loop_streets/loop_true/manifest.json ] && [ -e "$LOOP_BAGS/street_far_s2" ]; then
    .venv/bin/python benchmarks/sources/loop_pairs.py "$LOOP_BAGS/street_s0" "$LOOP_BAGS/street_s1" \
        "$LOOP_BAGS/street_far_s2" --out datasets/loop_streets
  fi
  .venv/bin/python benchmarks/sources/measure.py --data datasets/test/outdoor ../shared/data/real/dev \
      datasets/test/outdoor_revisit datasets/loop_streets/loop_true datasets/loop_streets/loop_aliased \
      --kinds outdoor --out benchmarks/sources
fi

# --- features: FPFH against the learned descriptor (deep_pe_ros/weights/descriptor.pt) on the
#     74 dev pairs and on the generated LiDAR test sets; CC, FS-TCD and Deep-PE choosing (the reports without plots) --
feat_bench() {  # NAME FEATURES DATA...: one bench run, its report copied to benchmarks/features/NAME.md
  local name=$1 f=$2; shift 2
  fresh runs/features/$name
  $D bench --data "$@" --evaluators cc,fs_tcd,deep_pe --peers "" --deltas 0.4 --features "$f" --quiet \
      --out runs/features/$name
  grep -v '^!\[' runs/features/$name/report.md > benchmarks/features/$name.md
}
if want features; then
  for f in fpfh learned; do
    feat_bench "dev_$f" "$f" ../shared/data/real/dev
    feat_bench "lidar_$f" "$f" datasets/test/outdoor datasets/test/outdoor_revisit     # dev LiDAR: in the dev_* runs
  done
fi

# --- shortlist: how often a correct candidate survives each pre-score (CC, MSAC, pose NMS, flat-count δ), and its
#     size, with FPFH and the learned descriptor, on generated val sets and the dev set (cues of training/collect.py);
#     N = 2500 on every set, as the committed reports were made (the outdoor preset keeps 5000 since 2026-12-24)
if want shortlist; then
  gen datasets/val/indoor_lo --kind indoor --split val --pairs 40 --seed 0 --bin lo
  gen datasets/val/outdoor --kind outdoor --split val --pairs 20 --seed 0
  gen datasets/val_desc/object_lo --kind object --split val --pairs 30 --bin lo --seed 20000
  gen datasets/val_revisit/outdoor_revisit --kind outdoor --split val --pairs 60 --seed 50000 --bin revisit
  SETS="datasets/val/indoor_lo datasets/val_desc/object_lo datasets/val/outdoor datasets/val_revisit/outdoor_revisit"
  for f in fpfh learned; do
    .venv/bin/python training/collect.py --features $f --max-correspondences 2500 --out runs/cues_$f $SETS \
        ../shared/data/real/dev
    C=runs/cues_$f
    .venv/bin/python benchmarks/shortlist/analyze.py $C/val_indoor_lo $C/val_desc_object_lo $C/val_outdoor \
        $C/val_revisit_outdoor_revisit $C/real_dev --out benchmarks/shortlist/$f.md
  done
fi

# --- lidar_beams: the outdoor preset (tuned on 64-beam scans) on 16-, 32- and 128-beam LiDARs: the test sets'
#     seeds (generated `outdoor` and `outdoor_revisit`) scanned with a VLP-16, an HDL-32E and an OS1-128 layout --
if want lidar_beams; then
  for L in vlp16 hdl32 os128; do
    gen datasets/test_$L/outdoor --kind outdoor --split test --pairs 50 --seed 0 --lidar $L
    gen datasets/test_$L/outdoor_revisit --kind outdoor --split test --pairs 60 --seed 50000 --bin revisit --lidar $L
    fresh benchmarks/lidar_beams/$L
    $D bench --data datasets/test_$L/outdoor datasets/test_$L/outdoor_revisit --evaluators cc,fs_tcd,deep_pe \
        --peers ransac,kiss_matcher --deltas 0.4 --quiet --out benchmarks/lidar_beams/$L
  done
fi
