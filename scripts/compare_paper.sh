#!/usr/bin/env bash
# The paper's comparison on Single-Lane Car Following and Crossroad Merge in one command:
# expert demonstrations (built on first use), LBM and E2E GAIL trained with the same budget
# (two trainings at a time, one per core), then `moddec report` over held-out seeds.
# Usage: scripts/compare_paper.sh [STEPS] [EPISODES]
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${1:-256000}     # the paper's 500 iterations x 512 steps
EPISODES=${2:-50}
BIN=.venv/bin
OUT=outputs/compare
mkdir -p "$OUT"
[ -f outputs/demos/expert/index.json ] || $BIN/moddec demos collect --all -j 2
for scenario in single_lane_following crossroad_merge; do
  for algo in lbm e2e; do
    $BIN/moddec train -s "$scenario" --algo "$algo" --steps "$STEPS" --dataset outputs/demos/expert \
      --out "$OUT/${algo}_${scenario}" > "$OUT.${algo}_${scenario}.log" 2>&1 &
  done
  wait
done
report() {  # report OUT_FOLDER [--greedy]: every agent on the same held-out seeds
  $BIN/moddec report -s single_lane_following -s crossroad_merge -n "$EPISODES" "${@:2}" \
    --lbm "single_lane_following=$OUT/lbm_single_lane_following/checkpoint.pt" \
    --lbm "crossroad_merge=$OUT/lbm_crossroad_merge/checkpoint.pt" \
    --e2e "single_lane_following=$OUT/e2e_single_lane_following/checkpoint.pt" \
    --e2e "crossroad_merge=$OUT/e2e_crossroad_merge/checkpoint.pt" \
    --out "$OUT/$1"
}
report report            # learned policies sample their actions, as in training
report report_greedy --greedy
