#!/usr/bin/env bash
# scripts/sanitize.sh — build the C++ extension with AddressSanitizer + UndefinedBehaviorSanitizer
# and run the C++-facing tests against it.
#
# Usage (from anywhere, with the project's virtual environment active; GCC toolchain):
#   scripts/sanitize.sh                      # default test files (below)
#   scripts/sanitize.sh tests/test_svd.py -k full_matrices    # any pytest arguments instead
# Environment:
#   PYTHON=python       interpreter with torch and pytest installed (default: python on PATH)
#   SANITIZE_DIR=DIR    build in DIR and keep it (re-runs rebuild only what changed);
#                       default: a fresh temporary directory, removed at exit
#   MAX_JOBS=2          parallel compile jobs (torch.utils.cpp_extension honours it)
#
# What it does:
#   1. Copies the working tree (without .git, .venv, build outputs, caches) to a scratch
#      directory, so the extension built in place in the repository is never touched.
#   2. Builds the extension there: SVDJAC_SANITIZE=address,undefined makes setup.py compile with
#      -O1 -g -fno-omit-frame-pointer -fsanitize=address,undefined and link with
#      -fsanitize=address,undefined.
#   3. Self-check: builds a probe library with a planted heap overflow and a planted signed
#      overflow and runs each through the same pytest command and environment, requiring each
#      to be reported and to fail the run — so a clean result below means something.
#   4. Runs pytest from the copy (PYTHONPATH=copy; checks that the sanitized _C is the one
#      imported) with
#        LD_PRELOAD=libasan.so:libubsan.so  python and torch are not built with ASan; the ASan
#                     runtime must be the first library loaded, or it aborts with "ASan runtime
#                     does not come first in initial library list". libubsan is preloaded too,
#                     so that its handlers are resolved from the start.
#        ASAN_OPTIONS=detect_leaks=0  LeakSanitizer would report, at exit, what CPython and
#                     torch never free on purpose (one svd call: 43,840 allocations, 6.7 MB, none
#                     with a frame in the extension). Leaks are checked by tests/test_memory.py
#                     and scripts/valgrind.sh instead.
#        UBSAN_OPTIONS=halt_on_error=1:print_stacktrace=1  the first UB report aborts the run,
#                     with a stack.
#        pytest --capture=sys  Python-level capture only: reports written to file descriptor 2
#                     reach the log even when the process dies inside a test (fd capture would
#                     swallow them).
#      Not needed with torch 2.15 CPU (measured): protect_shadow_gap=0 (only when a CUDA driver
#      initialises), verify_asan_link_order=0 (only without the preload), vptr suppressions.
#   5. Exits 1 if pytest fails or any sanitizer report ("ERROR: AddressSanitizer",
#      ": runtime error: ", "SUMMARY: ...Sanitizer") appears in the output; 0 otherwise.
#
# Expected output (last line):
#   sanitize.sh: OK: 470 passed in 168.00s (0:02:48), no AddressSanitizer/UBSan reports
# (with fd capture off, torch's profiler prints a few "USDT: ... profiler_start" and
# "ERROR: ... gpuGetDeviceCount failed" lines during tests/test_ops.py: kineto noise, harmless.)
# On failure: the reports (with stacks), then "sanitize.sh: FAILED: ..." and exit status 1.
# Time on 2 shared cores: copy < 1 s, build 3-6 min (a kept SANITIZE_DIR: seconds if csrc/ is
# unchanged), self-check ~15 s, default tests ~3 min (~3x the 55 s of the -O3 build).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${PYTHON:-python}"
CXX="${CXX:-c++}"
DEFAULT_TESTS=(tests/test_ops.py tests/test_small_kernels.py tests/test_svd.py tests/test_gradients.py
               tests/test_jacobian.py tests/test_degenerate.py tests/test_forward_mode.py tests/test_func.py)
if [ "$#" -gt 0 ]; then TESTS=("$@"); else TESTS=("${DEFAULT_TESTS[@]}"); fi

if [ -n "${SANITIZE_DIR:-}" ]; then
  WORK="$SANITIZE_DIR"
  mkdir -p "$WORK"
else
  WORK="$(mktemp -d "${TMPDIR:-/tmp}/svdjac-sanitize.XXXXXX")"
  trap 'rm -rf "$WORK"' EXIT
fi
LOG="$WORK/sanitize.log"
PATTERN='ERROR: AddressSanitizer|ERROR: LeakSanitizer|: runtime error: |SUMMARY: (Address|UndefinedBehavior|Leak)Sanitizer|AddressSanitizer:DEADLYSIGNAL'

ASAN_LIB="$("$CXX" -print-file-name=libasan.so)"
UBSAN_LIB="$("$CXX" -print-file-name=libubsan.so)"
for lib in "$ASAN_LIB" "$UBSAN_LIB"; do
  [ -e "$lib" ] || { echo "sanitize.sh: $CXX has no $(basename "$lib") (GCC with libasan/libubsan needed)" >&2; exit 2; }
done
SAN_ENV=(LD_PRELOAD="$ASAN_LIB:$UBSAN_LIB"
         ASAN_OPTIONS=detect_leaks=0
         UBSAN_OPTIONS=halt_on_error=1:print_stacktrace=1
         PYTHONPATH="$WORK/src"
         PYTHONDONTWRITEBYTECODE=1)
PYTEST=("$PY" -m pytest -p no:cacheprovider --capture=sys -q)

echo "sanitize.sh: scratch directory $WORK"

# 1. copy the tree (tar keeps mtimes, so a kept SANITIZE_DIR rebuilds incrementally)
mkdir -p "$WORK/src"
(cd "$ROOT" && tar -cf - --exclude=./.git --exclude=./.venv --exclude=./build --exclude='*.so' \
   --exclude=__pycache__ --exclude=.pytest_cache --exclude=.hypothesis --exclude=svdjac-out .) \
  | tar -xf - -C "$WORK/src"

# 2. build
echo "sanitize.sh: building with -fsanitize=address,undefined (log: $WORK/build.log)"
start=$SECONDS
if ! (cd "$WORK/src" && SVDJAC_SANITIZE=address,undefined MAX_JOBS="${MAX_JOBS:-2}" \
        "$PY" setup.py build_ext --inplace >"$WORK/build.log" 2>&1); then
  tail -30 "$WORK/build.log"; echo "sanitize.sh: FAILED: build" >&2; exit 1
fi
grep -q -- "-fsanitize=address,undefined" "$WORK/build.log" "$WORK/src/build"/temp*/build.ninja 2>/dev/null \
  || { echo "sanitize.sh: FAILED: the build did not use -fsanitize (setup.py hook missing?)" >&2; exit 1; }
echo "sanitize.sh: built in $((SECONDS - start)) s"

# 3. self-check: planted bugs must be reported through this exact pipeline
PROBE="$WORK/probe"
mkdir -p "$PROBE"
cat >"$PROBE/probe.cpp" <<'EOF'
#include <climits>
extern "C" int heap_overflow(int i) {
  volatile char* p = new char[16];
  p[i] = 1;
  const int v = p[i];
  delete[] p;
  return v;
}
extern "C" int signed_overflow(int x) { return x + INT_MAX; }
EOF
"$CXX" -shared -fPIC -O1 -g -fno-omit-frame-pointer -fsanitize=address "$PROBE/probe.cpp" -o "$PROBE/asan_probe.so"
"$CXX" -shared -fPIC -O1 -g -fno-omit-frame-pointer -fsanitize=undefined "$PROBE/probe.cpp" -o "$PROBE/ubsan_probe.so"
cat >"$PROBE/test_probe.py" <<EOF
import ctypes, torch  # torch loaded as in the real run
def test_asan_probe():
    ctypes.CDLL("$PROBE/asan_probe.so").heap_overflow(16)
def test_ubsan_probe():
    ctypes.CDLL("$PROBE/ubsan_probe.so").signed_overflow(1)
EOF
for probe in asan_probe:heap-buffer-overflow "ubsan_probe:signed integer overflow"; do
  name="${probe%%:*}" want="${probe#*:}"
  set +e
  out="$(cd "$PROBE" && env "${SAN_ENV[@]}" "${PYTEST[@]}" --rootdir="$PROBE" "test_probe.py::test_$name" 2>&1)"
  rc=$?
  set -e
  if [ "$rc" -eq 0 ] || ! grep -q "$want" <<<"$out" || ! grep -Eq "$PATTERN" <<<"$out"; then
    echo "$out" | tail -20
    echo "sanitize.sh: FAILED: self-check $name (rc $rc): a planted '$want' was not caught" >&2
    exit 1
  fi
done
echo "sanitize.sh: self-check OK (planted heap overflow and signed overflow both reported)"

# 4. the tests
so="$(cd "$WORK/src" && env "${SAN_ENV[@]}" "$PY" -c 'import torch_svdjac._C as c; print(c.__file__)' 2>&1 | tail -1)"
case "$so" in
  "$WORK/src/"*) ;;
  *) echo "sanitize.sh: FAILED: imported $so, not the sanitized build" >&2; exit 1 ;;
esac
# (grep without -q: under pipefail, grep -q quitting early can make ldd die of SIGPIPE and fail the check)
ldd "$so" | grep libasan >/dev/null || { echo "sanitize.sh: FAILED: $so is not linked with libasan" >&2; exit 1; }
echo "sanitize.sh: running pytest ${TESTS[*]}"
start=$SECONDS
set +e
(cd "$WORK/src" && env "${SAN_ENV[@]}" "${PYTEST[@]}" "${TESTS[@]}") 2>&1 | tee "$LOG"
rc=${PIPESTATUS[0]}
set -e
echo "sanitize.sh: tests took $((SECONDS - start)) s"

# 5. verdict
summary="$(grep -E '^[0-9]+ (passed|failed)|^=+ .*(passed|failed|error)' "$LOG" | tail -1 | tr -d '=' | xargs || true)"
kept_log() {  # the log survives a failed run even when the scratch directory does not
  if [ -n "${SANITIZE_DIR:-}" ]; then echo "$LOG"; else cp "$LOG" "${TMPDIR:-/tmp}/svdjac-sanitize.log"; echo "${TMPDIR:-/tmp}/svdjac-sanitize.log"; fi
}
if grep -Eq "$PATTERN" "$LOG"; then
  echo "----- sanitizer reports -----"
  grep -E -A25 "$PATTERN" "$LOG" | head -120
  echo "sanitize.sh: FAILED: sanitizer report(s), pytest exit status $rc (log: $(kept_log))" >&2
  exit 1
fi
if [ "$rc" -ne 0 ]; then
  echo "sanitize.sh: FAILED: pytest exit status $rc (${summary:-no summary: crashed?}), no sanitizer report (log: $(kept_log))" >&2
  exit 1
fi
echo "sanitize.sh: OK: ${summary}, no AddressSanitizer/UBSan reports"
