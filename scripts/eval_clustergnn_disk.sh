#!/usr/bin/env bash
# The accuracy table of models/MODEL.md (clustergnn-disk): every row on both dev sets with DISK
# features (2048 keypoints at 1024 px), then the mean over 20 RANSAC seeds.
#
#   scripts/eval_clustergnn_disk.sh OUT [UNTRAINED_STUDENT]
#
# UNTRAINED_STUDENT: weights of the student before training (pretrained LightGlue with the
# k-means centers of the first batch), made by
#   clustergnn distill --cache CACHE --out RUN0 --steps 1 --lr 0 --val-every 0
# (its RUN0/model.safetensors). The DISK features are extracted once (the first row's feature
# cache is copied to the other rows' folders).
set -euo pipefail
cd "$(dirname "$0")/.."
out="$1"
untrained="${2:-}"
bin=target/release/clustergnn
sets=(homography pose)
declare -A rows=(
  [nn]="--matcher nn"
  [lightglue-dense]="--matcher lightglue-disk --dense"
  [cluster-kmeans]="--matcher lightglue-disk --dense --clusters kmeans"
  [clustergnn-disk]="--matcher clustergnn-disk --dense"
  [clustergnn-disk-adaptive]="--matcher clustergnn-disk"
)
if [[ -n "$untrained" ]]; then
  rows[untrained-fitted]="--matcher $untrained --dense"
fi
order=(lightglue-dense nn cluster-kmeans untrained-fitted clustergnn-disk clustergnn-disk-adaptive)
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
    "$bin" eval --dataset "$pairs" --features disk ${rows[$row]} --out "$dir" >/dev/null
  done
  folders=()
  for row in "${order[@]}"; do
    [[ -n "${rows[$row]:-}" ]] && folders+=("$out/$set-$row")
  done
  python3 scripts/ransac_seeds.py --dataset "$pairs" --seeds 20 --binary "$bin" "${folders[@]}"
done
