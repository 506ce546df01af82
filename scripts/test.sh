#!/usr/bin/env bash
# Builds seathru twice and runs the whole test suite in each:
#   build/        Release (gcc), warnings as errors
#   build-asan/   clang with AddressSanitizer + UndefinedBehaviorSanitizer,
#                 plus the libFuzzer targets, each run for a bounded time.
# Usage: scripts/test.sh [--release-only|--asan-only]
set -euo pipefail
cd "$(dirname "$0")/.."
JOBS=${JOBS:-$(nproc)}
mode=${1:-all}
export QT_QPA_PLATFORM=offscreen
export ASAN_OPTIONS=${ASAN_OPTIONS:-detect_leaks=1:abort_on_error=0}
export UBSAN_OPTIONS=${UBSAN_OPTIONS:-print_stacktrace=1:halt_on_error=1}

gen=()
command -v ninja >/dev/null 2>&1 && gen=(-G Ninja)

if [ "$mode" != "--asan-only" ]; then
  echo "== Release build (gcc, -Wall -Wextra -Werror)"
  cmake -S . -B build "${gen[@]}" -DCMAKE_BUILD_TYPE=Release -DSEATHRU_WERROR=ON >/dev/null
  cmake --build build -j"$JOBS"
  (cd build && ctest --output-on-failure -j"$JOBS" --timeout 900)
fi
if [ "$mode" != "--release-only" ]; then
  echo "== ASan+UBSan build (clang) with fuzz targets"
  cmake -S . -B build-asan "${gen[@]}" -DCMAKE_BUILD_TYPE=RelWithDebInfo \
    -DCMAKE_C_COMPILER=clang -DCMAKE_CXX_COMPILER=clang++ \
    -DSEATHRU_SANITIZE=ON -DSEATHRU_FUZZ=ON -DSEATHRU_WERROR=ON >/dev/null
  cmake --build build-asan -j"$JOBS"
  (cd build-asan && SEATHRU_TEST_SCALE=small ctest --output-on-failure -j"$JOBS" --timeout 1200)
fi
