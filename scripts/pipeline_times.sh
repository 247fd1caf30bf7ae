#!/usr/bin/env bash
# Wall time and peak memory of `clustergnn match` on two 8 Mpx photos (3264 x 2448) for each
# pipeline, alternating pipelines over ROUNDS rounds in one run (the machine is noisy: compare
# within a round). Prints one line per run: pipeline, round, wall seconds, peak MB.
#
#   scripts/pipeline_times.sh [ROUNDS] [IMG0 IMG1]
#
# Needs the fetched weights for the lightglue-* rows (scripts/fetch-weights.sh).
set -euo pipefail
ROUNDS=${1:-2}
IMG0=${2:-../shared/data/dev/pose/opensfm_berlin/01.jpg}
IMG1=${3:-../shared/data/dev/pose/opensfm_berlin/02.jpg}
BIN=${BIN:-target/release/clustergnn}
OUT=$(mktemp -d)
trap 'rm -rf "$OUT"' EXIT
PIPELINES=${PIPELINES:-"sift:clustergnn-sift sift:nn aliked:clustergnn-aliked aliked:lightglue-aliked disk:clustergnn-disk disk:lightglue-disk"}
for r in $(seq 1 "$ROUNDS"); do
  for p in $PIPELINES; do
    f=${p%%:*}; m=${p##*:}
    /usr/bin/time -f "%e %M" -o "$OUT/t" "$BIN" match "$IMG0" "$IMG1" --features "$f" --matcher "$m" \
      --out "$OUT/m.json" --overwrite > "$OUT/log" 2>&1
    read -r wall kb < "$OUT/t"
    n=$(python3 -c "import json;print(len(json.load(open('$OUT/m.json'))['matches']))")
    echo "$f+$m round $r: wall ${wall} s, peak $((kb / 1024)) MB, $n matches"
  done
done
