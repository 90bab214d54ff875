#!/usr/bin/env bash
# Idempotent set-up: the system library Dr.Jit's LLVM backend needs, a virtual
# environment in .venv, and the package (with the test and cluster extras) installed into it.
set -euo pipefail
cd "$(dirname "$0")/.."

# Dr.Jit's LLVM backend aborts with the stock LLVM 14/15 of Debian bookworm
# ("Cannot select ... fminimum"); LLVM 19 works (see ../shared/DESIGN.md).
if [ -z "${DRJIT_LIBLLVM_PATH:-}" ] && ! ldconfig -p 2>/dev/null | grep -q 'libLLVM.so.19\|libLLVM-19'; then
    if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
        echo "setup: installing libllvm19 (needed by Dr.Jit's LLVM backend)" >&2
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 >/dev/null
    else
        echo "setup: libLLVM 19 is missing. Install it (Debian: 'apt-get install libllvm19')" >&2
        echo "       or point DRJIT_LIBLLVM_PATH at a libLLVM.so of version 15 or newer." >&2
        exit 1
    fi
fi

if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e '.[test,cluster]'  # cluster: Ray, so its tests run too

# The code a first fit or conversion compiles once per machine (Dr.Jit's kernels, the solver's steps),
# compiled now into .venv/share/omats-fit/caches; the program copies it into a new user's caches
# (omats_fit/common/caches.py). Skipped when the package and its libraries have not changed since.
echo "setup: compiling the fit's kernels for first runs (a minute or two, once)" >&2
.venv/bin/python -m omats_fit.common.caches --if-stale --convert examples/omats1_corpus/aluminium.mat >/dev/null
