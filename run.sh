#!/usr/bin/env bash
# Sets evalkit up on a fresh Debian machine with Python 3.11 and runs one job:
#   ./run.sh demo [pipeline options]   the whole pipeline on the embedded synthetic rooms (configs/demo.toml)
#   ./run.sh test [pytest options]         the test suite
# It installs what is missing (Debian packages, a virtual environment in .venv, the pip packages)
# and skips what is already there, so running it again is cheap.
set -euo pipefail
cd "$(dirname "$0")"

job="${1:-}"
[ $# -gt 0 ] && shift
case "$job" in
  demo|test) ;;
  *) echo "usage: ./run.sh demo|test [options]" >&2; exit 2 ;;
esac

# Debian packages each job needs: GL through EGL on Mesa's software renderer for offscreen
# rendering; Chromium for the browser tests.
APT_GL=(libgl1 libegl1 libegl-mesa0 libgl1-mesa-dri libxrender1)
APT_DEMO=("${APT_GL[@]}")
APT_TEST=("${APT_GL[@]}" chromium)

ensure_apt() {
  local missing=() p
  for p in "$@"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
  [ ${#missing[@]} -eq 0 ] && return 0
  echo "installing Debian packages: ${missing[*]}"
  local sudo=""; [ "$(id -u)" -ne 0 ] && sudo="sudo"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
}

find_python() {
  local py
  for py in python3.11 python3; do
    if command -v "$py" >/dev/null 2>&1 && "$py" -c 'import sys; sys.exit(sys.version_info[:2] < (3, 11))'; then
      echo "$py"; return 0
    fi
  done
  echo "evalkit needs Python 3.11 or newer (python3.11 not found)" >&2
  exit 2
}

pip_quiet() {  # pip without this machine's index-location warnings; its errors still show
  local out
  if ! out="$(.venv/bin/pip "$@" 2>&1)"; then echo "$out" >&2; return 1; fi
  printf '%s\n' "$out" | grep -v '^WARNING: Location' | grep -v '^$' || true
}

ensure_venv() {
  local extras="$1" stamp=".venv/.evalkit-$1" want
  want="$(cat pyproject.toml run.sh | sha256sum | cut -c1-16)"
  if [ -x .venv/bin/python ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then return 0; fi
  [ -x .venv/bin/python ] || "$(find_python)" -m venv .venv
  echo "installing Python packages into .venv ($extras)"
  local spec="."; [ "$extras" = base ] || spec=".[$extras]"
  # uv fetches and unpacks in parallel (a third of pip's time); pip where uv cannot be had.
  local uv=""
  if .venv/bin/pip install -q --disable-pip-version-check --no-compile uv >/dev/null 2>&1 && [ -x .venv/bin/uv ]; then
    uv=.venv/bin/uv
  fi
  # torch first, pinned: the CPU build; an unpinned resolve could pull a multi-GB CUDA build. Where
  # pip's wheel folder ($PIP_FIND_LINKS) holds that build, uv installs it from there by its exact
  # name (6 s against pip's 15 s); otherwise pip resolves the pin as it always has.
  local wheels="${PIP_FIND_LINKS:-}"
  if [ -n "$uv" ] && [ -n "$wheels" ] && compgen -G "$wheels/torch-2.13.0+cpu-cp311-*.whl" >/dev/null; then
    "$uv" pip install -q --python .venv/bin/python --find-links "$wheels" "torch==2.13.0+cpu"
  else
    pip_quiet install -q --disable-pip-version-check --no-compile torch==2.13.0
  fi
  # torch's own modules compile to bytecode (see below) while the rest installs: 15 s of one core
  .venv/bin/python -c "import torch" >/dev/null 2>&1 &
  local warm=$!
  # The rest; torch, installed and satisfying the pin, is left as it is.
  if [ -n "$uv" ]; then
    "$uv" pip install -q --python .venv/bin/python -e "$spec"
  else
    echo "uv could not be installed: installing the rest with pip"
    pip_quiet install -q --disable-pip-version-check --no-compile -e "$spec"
  fi
  # clean-fid for the tests that compare FID with it (tests/metrics/test_cleanfid.py), without its
  # requirements: torchvision's wheels do not import beside this torch, and the tests need none of it.
  [ "$extras" != dev ] || pip_quiet install -q --disable-pip-version-check --no-compile --no-deps clean-fid==0.1.35
  wait "$warm" || true
  echo "$want" > "$stamp"
}

# Bytecode is written as each module is first imported, so the first start compiles only what it
# uses (about a fifth of site-packages) and every later start reads it back. Where the environment
# says not to write bytecode, every start would compile torch again; compiling all of site-packages
# at set-up instead took 42 s on two cores.
unset PYTHONDONTWRITEBYTECODE

if [ "$job" = demo ]; then
  ensure_apt ${APT_DEMO[@]+"${APT_DEMO[@]}"}
  ensure_venv "render,metrics,serve"  # the demo renders, computes the field's metrics, and its study can be served
  exec .venv/bin/evalkit pipeline configs/demo.toml "$@"
else
  ensure_apt ${APT_TEST[@]+"${APT_TEST[@]}"}
  ensure_venv dev
  exec .venv/bin/python -m pytest "$@"
fi
