#!/usr/bin/env bash
# Evaluate a run of scripts/train_recipe.sh on the validation split of every scene.
#
#   scripts/evaluate_recipe.sh RUN [BASELINES]
#
# RUN:       the run folder (RUN/last.pt, RUN/pairs/*-val.json).
# BASELINES: a folder for the classical pipeline's results (default RUN/../baselines); FPFH +
#            RANSAC + ICP is run there once per validation file and reused by every fold.
# Writes RUN/release.pt (float16, the final step: no model selection), RUN/bundle/ (FP32 export),
# RUN/eval/<scene>.json (the bundle with and without ICP, both bins) and prints the table of
# dinoreg-edge bench scene-table.
set -euo pipefail

if [[ $# -lt 1 ]]; then
    sed -n '2,11p' "$0" >&2
    exit 2
fi
RUN=$1
BASE=${2:-$(dirname "$RUN")/baselines}
HERE=$(cd "$(dirname "$0")/.." && pwd)
DATA=${DINOREG_DATA:-$HERE/../shared/data}
EDGE=${DINOREG_EDGE:-$HERE/.venv/bin/dinoreg-edge}
THREADS=${DINOREG_THREADS:-2}
mkdir -p "$RUN/eval" "$BASE"

[[ -f $RUN/release.pt ]] || "$EDGE" release "$RUN/last.pt" "$RUN/release.pt"
[[ -f $RUN/bundle/manifest.json ]] || "$EDGE" export "$RUN/release.pt" --out "$RUN/bundle" >/dev/null
for scene in redkitchen tum apc; do
    pairs=$RUN/pairs/$scene-val.json
    [[ -f $BASE/$scene.json ]] || "$EDGE" bench registration "$pairs" --root "$DATA" --baseline fpfh_icp \
        --bin 3DMatch --bin 3DLoMatch --threads "$THREADS" --json-out "$BASE/$scene.json" >/dev/null
    "$EDGE" bench registration "$pairs" --root "$DATA" --bundle "$RUN/bundle" --refine icp --refine off \
        --bin 3DMatch --bin 3DLoMatch --threads "$THREADS" --json-out "$RUN/eval/$scene.json" >/dev/null
done
"$EDGE" bench scene-table --run "$RUN" --baselines "$BASE"
