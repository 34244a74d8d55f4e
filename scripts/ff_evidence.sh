#!/usr/bin/env bash
# FlickerFusion evidence run (issue 4): qmix_mlp vs ff_mlp on Spread and Tag, 3 training seeds
# each, the same 300k env-step budget and the same short-budget schedule for both methods; then
# every final checkpoint is evaluated greedily on in_domain/OOD1/OOD2 (15 episodes, reset seeds
# 50000.., disjoint from training seeds 0-2 and their evaluation seeds 10000..).
#   bash scripts/ff_evidence.sh [OUT_DIR]      (about 1 h on 2 CPUs; runs one training at a time)
# The short-budget schedule below was chosen, and this run's first results measured, before the
# fix of distinct training episodes (every run then trained on 8 replayed episodes).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/ff_evidence}
STEPS=${STEPS:-300000}
export OMP_NUM_THREADS=1
PY=.venv/bin/python
for env in spread tag; do
  for seed in 0 1 2; do
    for method in qmix_mlp ff_mlp; do
      run="$OUT/$env/$method/seed$seed"
      if [[ ! -d "$run/checkpoint" ]]; then  # checkpoints are saved atomically
        $PY scripts/train.py --env "$env" --method "$method" --steps "$STEPS" --seed "$seed" --out "$run" \
          --test-interval 50000 \
          --set "epsilon=[[0,1.0],[$((STEPS / 2)),0.05]]" --set num_updates_per_iteration=8 \
          --set target_network_update_freq=16 --set lr=0.0005
      fi
      [[ -f "$run/eval.json" ]] || $PY scripts/evaluate.py --checkpoint "$run/checkpoint" --env "$env" \
        --domains in_domain,ood1,ood2 --episodes 15 --seed 50000 --out "$run/eval.json"
    done
  done
done
$PY scripts/ff_evidence_table.py "$OUT"
