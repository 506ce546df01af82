#!/usr/bin/env bash
# The main job end to end on the embedded default scene:
#   simulate an underwater reef -> real COLMAP SfM -> train SeaThru-NeRF on the
#   COLMAP model -> render novel views with/without water -> evaluate against
#   the simulator's ground truth.
# Usage: scripts/demo.sh [OUT_DIR] (default out/demo).  TRAIN_S sets the
# training budget in seconds (default 300).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-out/demo}
TRAIN_S=${TRAIN_S:-300}
export QT_QPA_PLATFORM=offscreen
gen=()
command -v ninja >/dev/null 2>&1 && gen=(-G Ninja)
cmake -S . -B build "${gen[@]}" -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build build -j"$(nproc)"
ST=build/seathru
W="$OUT/workspace"
M="$OUT/model"
R="$OUT/render"
rm -rf "$OUT"
mkdir -p "$OUT"
echo "== 1/4 simulate an underwater scene and run COLMAP SfM on it"
"$ST" simulate --output_path "$W" --run_colmap 1
echo "== 2/4 train on COLMAP's model (linear images, ${TRAIN_S}s)"
"$ST" train --workspace_path "$W" --linear_image_path "$W/linear" \
  --test_image_list_path "$W/test_images.txt" --output_path "$M" --max_time_s "$TRAIN_S"
echo "== 3/4 render the held-out views with and without water"
"$ST" render --model_path "$M" --output_path "$R" --image_list_path "$W/test_images.txt"
echo "== 4/4 evaluate against the simulator's ground truth"
"$ST" eval --model_path "$M" --workspace_path "$W" --linear_image_path "$W/linear" \
  --test_image_list_path "$W/test_images.txt"
echo "medium (fitted, COLMAP units):"; cat "$M/medium.json"
echo "medium (truth, metres):"; cat "$W/gt/medium.json"
echo "renders in $R"
