#!/usr/bin/env bash
# How `dinoreg-edge adapt` is measured (docs/adapt.md): a scene the base bundle never saw, adapted on
# all but its validation tail without reading its poses, beside the same bundle before adaptation,
# FPFH + RANSAC + ICP and the upper bound (the same adaptation on the scene's true poses).
#
#   scripts/adapt_recipe.sh SCENE BASE OUT [extra adapt options...]
#
# SCENE: icl     icl-livingroom-kt2 frames 0-199 (validation 200 on, every 4th); BASE: the release default
#        tum     tum-fr1-xyz frames 0-209 (validation 210 on);   BASE: the no-tum fold's bundle
#        kitchen redkitchen frames 0-399 (validation 400-499);   BASE: the no-redkitchen fold's bundle
# BASE:  the bundle to adapt (its checkpoint must be findable: its folder or its provenance).
# OUT:   OUT/adapted (pseudo poses), OUT/true-poses (--use-poses), OUT/eval/*.json, OUT/val.json;
#        the table (bench adapt-table): OUT/eval/adapt-table.{json,png}.
# The base's original training data is replayed from the recipe's training pairs (OUT/replay/).
set -euo pipefail

if [[ $# -lt 3 ]]; then
    sed -n '2,14p' "$0" >&2
    exit 2
fi
SCENE=$1
BASE=$2
OUT=$3
shift 3
HERE=$(cd "$(dirname "$0")/.." && pwd)
DATA=${DINOREG_DATA:-$HERE/../shared/data}
EDGE=${DINOREG_EDGE:-$HERE/.venv/bin/dinoreg-edge}
THREADS=${DINOREG_THREADS:-2}
mkdir -p "$OUT/replay" "$OUT/eval"

case $SCENE in
    icl) FOLDER=icl-livingroom-kt2 TRAIN=0:200 VAL=icl-val REPLAY=(redkitchen tum apc) ;;
    tum) FOLDER=tum-fr1-xyz TRAIN=0:210 VAL=tum-val REPLAY=(redkitchen apc) ;;
    kitchen) FOLDER=redkitchen TRAIN=0:400 VAL=redkitchen-val REPLAY=(tum apc) ;;
    *) echo "unknown scene '$SCENE' (icl, tum, kitchen)" >&2; exit 2 ;;
esac

# shellcheck source=scripts/splits.sh
source "$HERE/scripts/splits.sh"
ARGS=()
for scene in "${REPLAY[@]}"; do  # the recipe's training pairs of the base's scenes
    file=$OUT/replay/$scene-train.json
    split "$scene-train"
    [[ -f $file ]] || "$EDGE" pairs "${SPLIT[@]}" --out "$file" --root "$DATA" >/dev/null
    ARGS+=(--replay "$file")
done
split "$VAL"
[[ -f $OUT/val.json ]] || "$EDGE" pairs "${SPLIT[@]}" --out "$OUT/val.json" --root "$DATA" >/dev/null

export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
for variant in adapted true-poses; do
    extra=()
    [[ $variant == true-poses ]] && extra=(--use-poses)
    resume=()
    [[ -f $OUT/$variant/adapt.json ]] && resume=(--resume)
    # exit 1 (not better on the held-back tail) still leaves a bundle to measure
    "$EDGE" adapt "$DATA/$FOLDER" --frames "$TRAIN" --bundle "$BASE" --out "$OUT/$variant" "${ARGS[@]}" \
        --root "$DATA" --threads "$THREADS" "${extra[@]}" "${resume[@]}" "$@" || [[ $? == 1 ]]
done

BINS=(--bin 3DMatch --bin 3DLoMatch)
# the classical baseline does not depend on any bundle: measured once per validation file
[[ $OUT/eval/fpfh_icp.json -nt $OUT/val.json ]] || "$EDGE" bench registration "$OUT/val.json" --root "$DATA" \
    --baseline fpfh_icp "${BINS[@]}" --threads "$THREADS" --json-out "$OUT/eval/fpfh_icp.json"
"$EDGE" bench registration "$OUT/val.json" --root "$DATA" --bundle "$BASE" --bundle "$OUT/adapted/bundle" \
    --bundle "$OUT/true-poses/bundle" --acceptance bundle --fallback off --fallback classical "${BINS[@]}" \
    --threads "$THREADS" --json-out "$OUT/eval/bundles.json"
"$EDGE" bench adapt-table "$OUT" --json-out "$OUT/eval/adapt-table.json" --plot "$OUT/eval/adapt-table.png"
