# The recipes' fixed, time-contiguous splits (docs/experiments.md, "Splits"), in one place: sourced by
# scripts/train_recipe.sh (training and validation pairs) and scripts/adapt_recipe.sh (the replay of the
# base's training pairs, the validation pairs an adaptation is measured on).
#
#   split NAME    sets SPLIT to NAME's `dinoreg-edge pairs` arguments (DATA: the shared data folder)
# shellcheck shell=bash
split() {
    case $1 in
        redkitchen-train) SPLIT=("$DATA/redkitchen" --frames 0:400 --every 4 --group-size 100 --min-overlap 0.1) ;;
        redkitchen-val) SPLIT=("$DATA/redkitchen" --frames 400:500 --every 5) ;;
        tum-train) SPLIT=("$DATA/tum-fr1-xyz" --frames 0:210 --every 2 --group-size 100 --min-overlap 0.1) ;;
        tum-val) SPLIT=("$DATA/tum-fr1-xyz" --frames 210: --every 2 --group-size 100 --min-overlap 0.1) ;;
        apc-train) SPLIT=("$DATA/apc-shelf" --exclude-scenes seq-L,seq-tote --every 1 --group-size 100 --min-overlap 0.1) ;;
        apc-val) SPLIT=("$DATA/apc-shelf" --scenes seq-L,seq-tote --every 1 --group-size 100 --min-overlap 0.1) ;;
        # never trained on (docs/adapt.md): frames 240 on give no 10-30 % pair
        icl-val) SPLIT=("$DATA/icl-livingroom-kt2" --frames 200: --every 4) ;;
        *) echo "unknown split '$1'" >&2; return 2 ;;
    esac
}
