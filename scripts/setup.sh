#!/usr/bin/env bash
# Set up everything lfsim/lftrain need, idempotently:
#   1. libLLVM 19 (Dr.Jit 1.5 aborts with Debian 12's default LLVM 15; LLVM 14 is refused)
#   2. a virtual environment in .venv with torch 2.13.0 (CPU build on this machine's disk) first,
#      then this project with its dev extras.
# Re-running it is cheap: each step is skipped when already done.
set -euo pipefail
cd "$(dirname "$0")/.."

say() { printf 'setup: %s\n' "$*" >&2; }
die() { printf 'setup: error: %s\n' "$*" >&2; exit 1; }

have_llvm19() {
    ldconfig -p 2>/dev/null | grep -qE 'libLLVM(-19|\.so\.19)' ||
        ls /usr/lib/*/libLLVM-19.so* /usr/lib/*/libLLVM.so.19* >/dev/null 2>&1
}

if ! have_llvm19; then
    command -v apt-get >/dev/null 2>&1 ||
        die "libLLVM 19 is missing and apt-get is not available: install LLVM >= 17 and set DRJIT_LIBLLVM_PATH to its libLLVM.so"
    SUDO=""
    if [ "$(id -u)" != 0 ]; then
        command -v sudo >/dev/null 2>&1 || die "libLLVM 19 is missing: run 'apt-get install libllvm19' as root"
        SUDO=sudo
    fi
    say "installing libllvm19 (Dr.Jit needs LLVM >= 17)"
    $SUDO apt-get update -qq >/dev/null ||
        die "apt-get update failed; install libllvm19 by hand"
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libllvm19 >/dev/null ||
        die "apt-get install libllvm19 failed; install LLVM >= 17 and set DRJIT_LIBLLVM_PATH"
    have_llvm19 || die "libllvm19 installed but libLLVM-19 was not found by ldconfig"
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    say "creating .venv"
    "$PY" -m venv .venv || die "could not create a virtual environment with $PY"
fi

# Re-install only when the project's requirements changed since the last successful set-up.
stamp=.venv/.lfsim-setup-stamp
want=$(cat pyproject.toml setup.py scripts/setup.sh | sha256sum | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    if ! .venv/bin/python -c 'import torch, sys; sys.exit(not torch.__version__.startswith("2.13.0"))' 2>/dev/null; then
        say "installing torch 2.13.0"
        .venv/bin/python -m pip install -q --disable-pip-version-check torch==2.13.0 ||
            die "pip could not install torch==2.13.0"
    fi
    say "installing the project and its dependencies"
    .venv/bin/python -m pip install -q --disable-pip-version-check -e '.[dev]' ||
        die "pip could not install the project"
    echo "$want" >"$stamp"
fi
say "ready (.venv)"
