#!/usr/bin/env bash
# The multi-scene training recipe (models/README.md, "Recipe"; the splits and folds: docs/experiments.md), as one command.
#
#   scripts/train_recipe.sh FOLD OUT [extra train options...]
#
# FOLD: release       train on the training splits of all three scenes of ../shared/data
#       no-redkitchen leave-one-scene-out: train on the other two scenes' training splits; the
#       no-tum        left-out scene is the unseen one (its validation split is what the
#       no-apc        model card reports, beside the classical pipeline on the same pairs)
# OUT:  the run folder; the pairs files are built into OUT/pairs/ (kept with the run).
# Extra options go to `dinoreg-edge train` (e.g. --steps 600, --init CHECKPOINT, --resume).
#
# Splits (fixed before any run; time-contiguous, never tuned):
#   redkitchen   train frames 0-399 (every 4th, groups of 100); validation 400-499 (every 5th)
#   tum-fr1-xyz  train associated frames 0-209 (every 2nd); validation 210-262 (every 2nd)
#   apc-shelf    train all sequences but the last two; validation seq-L and seq-tote
set -euo pipefail

if [[ $# -lt 2 ]]; then
    sed -n '2,18p' "$0" >&2
    exit 2
fi
FOLD=$1
OUT=$2
shift 2
HERE=$(cd "$(dirname "$0")/.." && pwd)
DATA=${DINOREG_DATA:-$HERE/../shared/data}
EDGE=${DINOREG_EDGE:-$HERE/.venv/bin/dinoreg-edge}
PAIRS=$OUT/pairs
mkdir -p "$PAIRS"

build() {  # name, then `dinoreg-edge pairs` arguments; skipped when the file exists (resume)
    local name=$1
    shift
    [[ -f $PAIRS/$name.json ]] || "$EDGE" pairs "$@" --out "$PAIRS/$name.json" --root "$DATA" >/dev/null
}
# shellcheck source=scripts/splits.sh
source "$HERE/scripts/splits.sh"
for name in redkitchen-train redkitchen-val tum-train tum-val apc-train apc-val; do
    split "$name"
    build "$name" "${SPLIT[@]}"
done

case $FOLD in
    release) TRAIN=(redkitchen tum apc) ;;
    no-redkitchen) TRAIN=(tum apc) ;;
    no-tum) TRAIN=(redkitchen apc) ;;
    no-apc) TRAIN=(redkitchen tum) ;;
    *) echo "unknown fold '$FOLD' (release, no-redkitchen, no-tum, no-apc)" >&2; exit 2 ;;
esac
echo "${TRAIN[*]}" > "$OUT/fold.txt"  # the scenes this run trains on (bench/scene_table.py reads it)
ARGS=()
for scene in "${TRAIN[@]}"; do ARGS+=(--pairs "$PAIRS/$scene-train.json"); done
for scene in redkitchen tum apc; do ARGS+=(--val-pairs "$PAIRS/$scene-val.json"); done

# OpenMP threads that sleep instead of spinning while they wait: a step no longer takes 10x as long
# when anything else (a benchmark, the tests) runs beside the training on a 2-core box.
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
exec "$EDGE" train --out "$OUT" --preset tiny "${ARGS[@]}" --root "$DATA" \
    --synthetic 100 --synthetic-fraction 0.2 --balance-files --views 3 \
    --rotation 60 --point-noise 0.005 --colour 0.3 \
    --val-count 6 --validate-every 300 --checkpoint-every 50 \
    --steps 3000 --lr 3e-4 --lr-decay 0.95 --decay-steps 200 --seed 0 --threads 2 "$@"
