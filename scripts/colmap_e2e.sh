#!/usr/bin/env bash
# End-to-end check with COLMAP itself: our features + matches exported to a COLMAP database and
# reconstructed by `colmap mapper`, next to COLMAP's own SIFT pipeline on the same photos.
#
#   scripts/colmap_e2e.sh [IMAGES_DIR] [WORK_DIR] [MATCHER]
#
# Defaults: the 11 openmvg-sceaux photos of ../shared/data/train-images, /tmp/colmap-e2e, nn
# (or clustergnn-sift, the shipped model, trained on synthetic warps of these same photos).
# Installs colmap (Debian package, 3.8) when missing. Prints registered images, 3-D points and
# mean reprojection error of both reconstructions (from `colmap model_analyzer`).
# Environment: ESTIMATOR=ransac|lo-ransac (our two-view geometries' estimator, default
# lo-ransac), SKIP_COLMAP=1 (ours only).
set -euo pipefail
cd "$(dirname "$0")/.."
SRC=${1:-../shared/data/train-images}
WORK=${2:-/tmp/colmap-e2e}
MATCHER=${3:-nn}
command -v colmap >/dev/null || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq colmap; }
rm -rf "$WORK" && mkdir -p "$WORK/images"
cp "$SRC"/openmvg-sceaux__* "$WORK/images/" 2>/dev/null || cp "$SRC"/* "$WORK/images/"
cargo build --release -q
BIN=target/release/clustergnn
export QT_QPA_PLATFORM=offscreen

# Ours: features + matches, exported with our two-view geometries, then the mapper.
RATIO=(); [ "$MATCHER" = nn ] && RATIO=(--ratio 0.8)
$BIN match-pairs --images "$WORK/images" --exhaustive --matcher "$MATCHER" "${RATIO[@]}" --out "$WORK/ours"
$BIN export-colmap --images "$WORK/images" --matches "$WORK/ours" --database "$WORK/ours.db" --two-view-geometries --estimator "${ESTIMATOR:-lo-ransac}" --overwrite
mkdir -p "$WORK/ours-sparse"
colmap mapper --database_path "$WORK/ours.db" --image_path "$WORK/images" --output_path "$WORK/ours-sparse" > "$WORK/ours-mapper.log" 2>&1

# COLMAP's own pipeline on the same photos.
runs=(ours)
if [ -z "${SKIP_COLMAP:-}" ]; then
runs+=(colmap)
colmap feature_extractor --database_path "$WORK/colmap.db" --image_path "$WORK/images" --SiftExtraction.use_gpu 0 > "$WORK/colmap-fe.log" 2>&1
colmap exhaustive_matcher --database_path "$WORK/colmap.db" --SiftMatching.use_gpu 0 > "$WORK/colmap-em.log" 2>&1
mkdir -p "$WORK/colmap-sparse"
colmap mapper --database_path "$WORK/colmap.db" --image_path "$WORK/images" --output_path "$WORK/colmap-sparse" > "$WORK/colmap-mapper.log" 2>&1
fi

for run in "${runs[@]}"; do
  best=""; bestn=-1
  for m in "$WORK/$run-sparse"/*/; do
    [ -d "$m" ] || continue
    n=$(colmap model_analyzer --path "$m" 2>&1 | sed -n 's/.*Registered images: *\([0-9]*\).*/\1/p')
    if [ "${n:-0}" -gt "$bestn" ]; then bestn=$n; best=$m; fi
  done
  echo "== $run (largest model: ${best:-none})"
  [ -n "$best" ] && colmap model_analyzer --path "$best" 2>&1 | grep -E "Registered images|Points|Mean reprojection error" || echo "no model"
done
