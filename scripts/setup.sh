#!/usr/bin/env bash
# Create .venv with cap_torch and its dependencies, and make sure MuJoCo can render headless.
# Idempotent: a second run only checks, unless pyproject.toml changed since the last install.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3
if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' 2>/dev/null; then
    echo "error: cap_torch needs Python 3.11 (lerobot 0.4.4 is its last release for it); found $("$PYTHON" --version 2>&1). Install python3.11 or set PYTHON=/path/to/python3.11" >&2
    exit 1
fi

# Headless OpenGL for MuJoCo: EGL (Mesa) preferred, OSMesa as the fallback.
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
if ! { have_lib 'libEGL.so.1' && have_lib 'libOpenGL.so.0' && [ -n "$(ls /usr/lib/*/dri/*swrast* /usr/lib/*/dri/*llvmpipe* 2>/dev/null)" ]; } && ! have_lib 'libOSMesa.so'; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
        echo "installing headless OpenGL for MuJoCo (libegl1 libopengl0 libgl1-mesa-dri)"
        apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libopengl0 libgl1-mesa-dri >/dev/null
    else
        echo "error: MuJoCo needs a headless OpenGL library; run: sudo apt-get install -y libegl1 libopengl0 libgl1-mesa-dri   (or libosmesa6)" >&2
        exit 1
    fi
fi

stamp=.venv/.cap_torch-installed
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    log=.venv/install.log
    echo "installing cap_torch and its dependencies into .venv (first time: about 4 minutes and 8 GB, most of it torch);"
    echo "  each package is named below as pip reaches it; the whole log is in $log"
    : >"$log"
    # pip's own lines go to the log; the user sees one line per package collected and the result
    if ! { .venv/bin/python -m pip install --upgrade pip && .venv/bin/python -m pip install --progress-bar off -e '.[dev]'; } 2>&1 \
            | tee -a "$log" | { grep --line-buffered -E '^(Collecting|Successfully installed)' || true; } \
            | sed -u -e 's/^Collecting /  collecting /' -e 's/^Successfully installed .*/  installed/'; then
        tail -n 30 "$log" >&2
        echo "error: installing cap_torch failed; the whole pip log is in $log" >&2
        exit 1
    fi
    touch "$stamp"
    echo "cap_torch is installed in .venv"
fi
