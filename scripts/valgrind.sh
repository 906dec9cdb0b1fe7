#!/usr/bin/env bash
# scripts/valgrind.sh — run a small case of every operator under valgrind's memcheck and fail
# on any error that involves the C++ extension.
#
# Usage (with the project's virtual environment active and the extension built, e.g. by
# `pip install --no-build-isolation -e .`; the normal -O3 -g build is what is checked):
#   scripts/valgrind.sh
# Environment:
#   PYTHON=python          interpreter with torch (default: python on PATH)
#   VALGRIND_XML=FILE      keep valgrind's XML report there (default: a temporary file, copied
#                          to ${TMPDIR:-/tmp}/svdjac-valgrind.xml on failure)
#   VALGRIND_EXTRA="..."   extra valgrind options
#
# The case (below): torch_svdjac.svd (thin, and full_matrices for the rectangular shapes),
# backward through torch.autograd.grad, torch.func.jvp, and svd_jacobian (batched and single
# matrix) on 3x3, 5x3, 3x5 and 9x9 float32/float64 batches, on both kernel paths
# (set_path("auto"): fused kernels up to 8x8, LAPACK above; set_path("lapack")), plus an
# essential matrix (singular values 1, 1, 0: the degenerate branches). Every output is
# branched on (isfinite(...).all(), a reconstruction check), so an output element the kernels
# leave unwritten is reported as a use of uninitialised memory.
#
# Valgrind runs with
#   --error-exitcode=1 --track-origins=yes   an uninitialised use names the allocation the
#                                            value came from
#   --leak-check=full --show-leak-kinds=definite --errors-for-leak-kinds=definite
#   --xml=yes                                every frame with its object file, for the filter
#   PYTHONMALLOC=malloc                      no pymalloc arenas: every Python object is a
#                                            malloc block that valgrind tracks
# Suppression strategy: CPython and torch are not valgrind-clean (measured, CPython 3.11.7 /
# torch 2.15: ~36 uses of uninitialised values in CPython's refcounting, 4 invalid reads in
# ld.so's strncmp, a few uninitialised branches inside torch — one in the meta function of
# at::linalg_svd, reached from svdjac::svd — and ~15 definitely-lost blocks from import-time
# allocations). Rather than a suppression file that would have to track every CPython/torch
# release, the script classifies valgrind's XML report and counts an error as the extension's
# when a frame in torch_svdjac/_C*.so is
#   - for an uninitialised value: the frame that uses it, or in the stack that allocated it
#     (e.g. an output tensor allocated by at::empty from svdjac::svd and left partly unwritten);
#   - for anything else (invalid read/write/free, overlap, definite leak): in any of its stacks.
# Everything else is listed as noise, by kind and innermost function. valgrind's own exit
# status (1 when there is any error at all, noise included) is reported; only the extension's
# errors, or a failure of the case itself, fail the run.
#
# Expected output (last lines):
#   valgrind.sh: case OK (N operator calls, ...)
#   valgrind.sh: 0 error(s) of the extension; N elsewhere (CPython/torch noise): ...
#   valgrind.sh: OK: no valgrind error involves the extension (valgrind exit status 1 from the noise), ... s
# Exit status: 0 clean; 1 an error of the extension, or the case failed; 2 setup problem.
# Time: ~4 min of CPU (importing torch under valgrind is over half of it: the case itself runs
# 98 operator calls in ~80 s); 4-6 min wall on a loaded 2-core machine.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${PYTHON:-python}"
command -v valgrind >/dev/null || { echo "valgrind.sh: valgrind not found" >&2; exit 2; }

TMP="$(mktemp -d "${TMPDIR:-/tmp}/vg-case.XXXXXX")"
trap 'rm -rf "$TMP"' EXIT
XML="${VALGRIND_XML:-$TMP/valgrind.xml}"
CASE="$TMP/case.py"

cat >"$CASE" <<'PYCASE'
import time

import torch
from torch.func import jvp

import torch_svdjac

t0 = time.perf_counter()
print("valgrind.sh: extension", torch_svdjac._C.__file__, flush=True)
g = torch.Generator().manual_seed(0)
calls = 0


def check(*ts):
    for t in ts:
        if not bool(torch.isfinite(t).all()):  # depends on the definedness of every element
            raise SystemExit(f"valgrind.sh: non-finite output of shape {tuple(t.shape)}")


def case(A):
    global calls
    m, n = A.shape[-2:]
    k = min(m, n)
    for full in (False, True) if m != n else (False,):
        Ar = A.clone().requires_grad_()
        U, S, Vh = torch_svdjac.svd(Ar, full_matrices=full)
        check(U, S, Vh)
        rec = (U[..., :k] * S.unsqueeze(-2)) @ Vh[..., :k, :]
        torch.testing.assert_close(rec.detach(), A, rtol=1e-4, atol=1e-4)
        (gA,) = torch.autograd.grad(U.sum() + S.sum() + Vh.sum(), Ar)
        check(gA)
        _, tangents = jvp(lambda x: tuple(torch_svdjac.svd(x, full_matrices=full)), (A,), (torch.ones_like(A),))
        check(*tangents)
        calls += 3
    check(*torch_svdjac.svd_jacobian(A))  # batched driver
    check(*torch_svdjac.svd_jacobian(A[0]))  # single-matrix driver
    calls += 2


c, s = 0.6, 0.8
R = torch.tensor([[1.0, 0, 0], [0, c, -s], [0, s, c]], dtype=torch.float64)
tx = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 0]], dtype=torch.float64)
E = (tx @ R).unsqueeze(0)  # essential matrix: singular values (1, 1, 0)
for path in ("auto", "lapack"):
    torch_svdjac.set_path(path)
    for (m, n), dtype in [((3, 3), torch.float32), ((3, 3), torch.float64), ((5, 3), torch.float32),
                          ((5, 3), torch.float64), ((3, 5), torch.float64), ((9, 9), torch.float32),
                          ((9, 9), torch.float64)]:
        case(torch.randn(2, m, n, dtype=dtype, generator=g))
    case(E)
print(f"valgrind.sh: case OK ({calls} operator calls, {time.perf_counter() - t0:.0f} s after import)", flush=True)
PYCASE

SO="$(cd "$ROOT" && PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}" "$PY" -c 'import torch_svdjac._C as c; print(c.__file__)' 2>/dev/null | tail -1)"
[ -f "$SO" ] || { echo "valgrind.sh: cannot import torch_svdjac._C (build the extension first)" >&2; exit 2; }

VG_OPTS=(--tool=memcheck --error-exitcode=1 --track-origins=yes --num-callers=40
         --leak-check=full --show-leak-kinds=definite --errors-for-leak-kinds=definite
         --xml=yes --xml-file="$XML" --log-file="$TMP/valgrind.txt")
# shellcheck disable=SC2206
[ -n "${VALGRIND_EXTRA:-}" ] && VG_OPTS+=(${VALGRIND_EXTRA})

echo "valgrind.sh: $(valgrind --version), Python $("$PY" -c 'import sys; print(sys.version.split()[0])'), checking $SO"
start=$SECONDS
set +e
(cd "$ROOT" && PYTHONMALLOC=malloc PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}" \
   valgrind "${VG_OPTS[@]}" "$PY" "$CASE") >"$TMP/case.out" 2>&1
vg_rc=$?
set -e
grep -v -e "FutureWarning" -e "warnings.warn" "$TMP/case.out" || true
echo "valgrind.sh: valgrind exit status $vg_rc after $((SECONDS - start)) s"

# Classify the errors of the XML report (see the header for the rule).
set +e
"$PY" - "$XML" "$SO" <<'PYFILTER'
import collections
import os
import sys
import xml.etree.ElementTree as ET

so = os.path.realpath(sys.argv[2])
root = ET.parse(sys.argv[1]).getroot()


def frames(stack):
    return [{k: f.findtext(k) or "" for k in ("obj", "fn", "file", "line")} for f in stack.findall("frame")]


def is_ext(frame):
    return bool(frame["obj"]) and os.path.realpath(frame["obj"]) == so


def show(frame):
    where = f"{frame['file']}:{frame['line']}" if frame["file"] else os.path.basename(frame["obj"])
    return f"{frame['fn'] or '???'} ({where})"


ours, noise = [], collections.Counter()
for error in root.iter("error"):
    kind = error.findtext("kind") or "?"
    what = error.findtext("what") or error.findtext("xwhat/text") or ""
    stacks = [frames(s) for s in error.findall("stack")]
    if not stacks or not stacks[0]:
        continue
    if kind.startswith("Uninit"):
        # used in the extension, or allocated by it (directly or through ATen)
        mine = is_ext(stacks[0][0]) or any(is_ext(f) for s in stacks[1:] for f in s)
    else:
        mine = any(is_ext(f) for s in stacks for f in s)
    if mine:
        ours.append((kind, what, [a.text or "" for a in error.findall("auxwhat")], stacks))
    else:
        top = stacks[0][0]
        noise[(kind, (top["fn"] or "???")[:60], os.path.basename(top["obj"]))] += 1

for kind, what, aux, stacks in ours:
    print(f"----- {kind}: {what}")
    for i, stack in enumerate(stacks):
        if i:
            print(f"  {aux[i - 1] if i - 1 < len(aux) else ''}")
        for f in stack[:25]:
            print(f"    {'*' if is_ext(f) else ' '} {show(f)}")
print(f"valgrind.sh: {len(ours)} error(s) of the extension; {sum(noise.values())} elsewhere (CPython/torch noise):")
for (kind, fn, obj), n in noise.most_common():
    print(f"    {n:4d}  {kind:20s} {fn} ({obj})")
sys.exit(1 if ours else 0)
PYFILTER
ours_rc=$?
set -e

keep() {  # the reports survive a failed run
  cp "$TMP/valgrind.txt" "${TMPDIR:-/tmp}/svdjac-valgrind.txt"
  if [ -n "${VALGRIND_XML:-}" ]; then echo "$XML"; else
    cp "$XML" "${TMPDIR:-/tmp}/svdjac-valgrind.xml"; echo "${TMPDIR:-/tmp}/svdjac-valgrind.xml"; fi
}
if [ "$ours_rc" -ne 0 ]; then
  echo "valgrind.sh: FAILED: valgrind errors of the extension, its frames marked * (XML report: $(keep))" >&2
  exit 1
fi
if ! grep -q "valgrind.sh: case OK" "$TMP/case.out"; then
  echo "valgrind.sh: FAILED: the case did not finish, valgrind exit status $vg_rc (XML report: $(keep))" >&2
  exit 1
fi
echo "valgrind.sh: OK: no valgrind error involves the extension (valgrind exit status $vg_rc from the noise), $((SECONDS - start)) s"
