#!/usr/bin/env bash
# The accuracy tables of models/MODEL.md (clustergnn-disk, clustergnn-aliked): every row on both
# dev sets with DISK (or ALIKED-N16) features (2048 keypoints at 1024 px), then the mean over 20
# RANSAC seeds.
#
#   [FEATURES=disk|aliked] scripts/eval_clustergnn_lightglue.sh OUT [UNTRAINED_STUDENT]
#
# UNTRAINED_STUDENT: weights of the student before training (pretrained LightGlue with the
# k-means centers of the first batch), made by
#   clustergnn distill --cache CACHE --out RUN0 --steps 1 --lr 0 --val-every 0
# (its RUN0/model.safetensors). The features are extracted once (the first row's feature
# cache is copied to the other rows' folders).
set -euo pipefail
cd "$(dirname "$0")/.."
out="$1"
untrained="${2:-}"
feat="${FEATURES:-disk}"
bin=target/release/clustergnn
sets=(homography pose)
declare -A rows=(
  [nn]="--matcher nn"
  [lightglue-dense]="--matcher lightglue-$feat --dense"
  [lightglue-adaptive]="--matcher lightglue-$feat"
  [cluster-kmeans]="--matcher lightglue-$feat --dense --clusters kmeans"
  [clustergnn]="--matcher clustergnn-$feat --dense"
  [clustergnn-adaptive]="--matcher clustergnn-$feat"
)
if [[ -n "$untrained" ]]; then
  rows[untrained-fitted]="--matcher $untrained --dense"
fi
order=(lightglue-dense lightglue-adaptive nn cluster-kmeans untrained-fitted clustergnn clustergnn-adaptive)
for set in "${sets[@]}"; do
  pairs=../shared/data/dev/$set/pairs.txt
  for row in "${order[@]}"; do
    [[ -n "${rows[$row]:-}" ]] || continue
    dir="$out/$set-$row"
    if [[ "$row" != lightglue-dense && ! -d "$dir/features" ]]; then
      mkdir -p "$dir"
      cp -r "$out/$set-lightglue-dense/features" "$dir/features"
    fi
    # shellcheck disable=SC2086
    "$bin" eval --dataset "$pairs" --features "$feat" ${rows[$row]} --out "$dir" >/dev/null
  done
  folders=()
  for row in "${order[@]}"; do
    [[ -n "${rows[$row]:-}" ]] && folders+=("$out/$set-$row")
  done
  python3 scripts/ransac_seeds.py --dataset "$pairs" --seeds 20 --binary "$bin" "${folders[@]}"
done
