#!/usr/bin/env bash
# First-use setup for LucidZero. Idempotent: every step checks first and skips what is done.
#
#   1. system GL libraries for headless MuJoCo rendering (MUJOCO_GL=egl on Mesa llvmpipe)
#   2. a virtual environment at <repo>/.venv
#   3. torch==2.13.0 when the venv has no torch, before anything else pulls one: the CUDA build
#      where nvidia-smi finds an NVIDIA GPU, the CPU build otherwise
#   4. `pip install -e ".[dev]"` when the project is not installed or pyproject.toml changed
#      (stamp: .venv/.lucidzero-stamp holds the sha256 of pyproject.toml at the last install)
#   +  test dependency: headless `chromium` (tests/test_explain.py loads the HTML report in it),
#      installed with apt-get only when missing and running as root; otherwise that one test skips
#
# Works from any directory. Environment knobs:
#   PYTHON=...                 interpreter that creates the venv (default: python3, needs >= 3.11)
#   LUCIDZERO_TORCH=...        pip requirement for torch (default: torch==2.13.0; setting it
#                              also turns off the CUDA index below)
#   LUCIDZERO_TORCH_CUDA_INDEX=...  index of CUDA builds (default .../whl/cu128)
#   LUCIDZERO_SKIP_APT=1       never try to install system libraries (only warn)
set -Eeuo pipefail

say() { echo "[setup] $*"; }
die() { echo "[setup] ERROR: $*" >&2; exit 1; }
trap 'rc=$?; echo "[setup] ERROR: command failed (exit $rc) at line $LINENO: $BASH_COMMAND" >&2; exit $rc' ERR

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
cd "$ROOT"
VENV="$ROOT/.venv"
VPY="$VENV/bin/python"
STAMP="$VENV/.lucidzero-stamp"
PYTHON="${PYTHON:-python3}"
TORCH_REQ="${LUCIDZERO_TORCH:-torch==2.13.0}"
TORCH_CUDA_INDEX="${LUCIDZERO_TORCH_CUDA_INDEX:-https://download.pytorch.org/whl/cu128}"
GL_PACKAGES=(libegl1 libegl-mesa0 libopengl0 libgl1-mesa-dri)
t0=$SECONDS

# Two setups at once (say train.sh and test.sh in a fresh clone) would race on the venv:
# serialise them with a lock on this script file itself (no extra file in the work tree).
if command -v flock >/dev/null 2>&1; then
  exec 9<"${BASH_SOURCE[0]}"
  if ! flock -n 9; then
    say "another setup is running; waiting for it"
    flock 9
  fi
fi

# ---------------------------------------------------------------------------------------------
# 1. System GL libraries
# ---------------------------------------------------------------------------------------------
# What is looked for, and the package that ships it:
#   libEGL.so.1 (libegl1), libEGL_mesa.so.0 (libegl-mesa0), libOpenGL.so.0 (libopengl0),
#   dri/swrast_dri.so (libgl1-mesa-dri: llvmpipe).
# LUCIDZERO_LDCONFIG / LUCIDZERO_DRI_DIRS override the probes (used to test this logic only).
ldconfig_list() {
  local lc="${LUCIDZERO_LDCONFIG:-}"
  if [[ -z "$lc" ]]; then
    lc="$(command -v ldconfig 2>/dev/null || true)"
    [[ -z "$lc" && -x /sbin/ldconfig ]] && lc=/sbin/ldconfig
  fi
  if [[ -n "$lc" ]]; then
    "$lc" -p 2>/dev/null || true
  fi
}

missing_gl_libs() {
  # Prints the packages whose files are missing, one per line; prints nothing when all present.
  local cache lib pkg found d
  cache="$(ldconfig_list)"
  local -A want=([libEGL.so.1]=libegl1 [libEGL_mesa.so.0]=libegl-mesa0 [libOpenGL.so.0]=libopengl0)
  for lib in "${!want[@]}"; do
    if ! grep -qF "$lib " <<<"$cache"; then
      echo "${want[$lib]}"
    fi
  done
  found=0
  local dirs="${LUCIDZERO_DRI_DIRS:-/usr/lib/x86_64-linux-gnu/dri /usr/lib/aarch64-linux-gnu/dri /usr/lib/*-linux-gnu*/dri /usr/lib64/dri /usr/lib/dri}"
  for d in $dirs; do
    if [[ -e "$d/swrast_dri.so" ]]; then found=1; break; fi
  done
  [[ $found == 1 ]] || echo libgl1-mesa-dri
}

setup_gl() {
  local missing
  missing="$(missing_gl_libs | sort -u | tr '\n' ' ')"
  missing="${missing% }"
  if [[ -z "$missing" ]]; then
    say "1/4 system GL libraries (EGL, Mesa llvmpipe): present, skipping"
    return 0
  fi
  say "1/4 system GL libraries: missing (packages: $missing)"
  if [[ "${LUCIDZERO_SKIP_APT:-0}" == 1 ]]; then
    say "WARNING: LUCIDZERO_SKIP_APT=1, not installing. Headless rendering (MUJOCO_GL=egl) will fail."
    say "         install them with: apt-get install ${GL_PACKAGES[*]}"
    return 0
  fi
  local SUDO=()
  if [[ "$(id -u)" != 0 ]]; then
    if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
      SUDO=(sudo -n)
    elif command -v sudo >/dev/null 2>&1 && [[ -t 0 ]]; then
      SUDO=(sudo)   # interactive: sudo may ask for a password
    else
      die "system GL libraries missing and not root (no usable sudo). Ask an admin to run:
         apt-get update && apt-get install -y ${GL_PACKAGES[*]}
       then rerun: bash launch/setup.sh"
    fi
  fi
  command -v apt-get >/dev/null 2>&1 \
    || die "apt-get not found: install EGL + Mesa llvmpipe (${GL_PACKAGES[*]} on Debian/Ubuntu) by hand"
  say "    installing ${GL_PACKAGES[*]}: apt-get update"
  "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get -qq update \
    || die "apt-get update failed"
  say "    apt-get install ${GL_PACKAGES[*]}"
  "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get -qq install -y --no-install-recommends \
    "${GL_PACKAGES[@]}" >/dev/null \
    || die "apt-get install ${GL_PACKAGES[*]} failed"
  missing="$(missing_gl_libs | sort -u | tr '\n' ' ')"
  [[ -z "${missing% }" ]] || die "still missing after apt-get install: $missing"
  say "    GL libraries installed"
}

# ---------------------------------------------------------------------------------------------
# 2. Virtual environment
# ---------------------------------------------------------------------------------------------
setup_venv() {
  if [[ -x "$VPY" ]] && "$VPY" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' 2>/dev/null; then
    say "2/4 venv $VENV: present ($("$VPY" -V 2>&1)), skipping"
    return 0
  fi
  if [[ -e "$VENV" ]]; then
    say "2/4 venv $VENV exists but its python is missing, broken or older than 3.11: recreating"
    rm -rf "$VENV"
  else
    say "2/4 venv: creating $VENV"
  fi
  command -v "$PYTHON" >/dev/null 2>&1 || die "$PYTHON not found (need Python >= 3.11; set PYTHON=...)"
  "$PYTHON" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' \
    || die "$PYTHON is $("$PYTHON" -V 2>&1); LucidZero needs Python >= 3.11 (set PYTHON=...)"
  "$PYTHON" -m venv "$VENV" \
    || die "'$PYTHON -m venv' failed (on Debian/Ubuntu system Python: apt-get install python3-venv)"
  say "    created with $("$VPY" -V 2>&1)"
}

# pip, quiet (-q in the callers), errors shown; drops the "Location 'file:...' is ignored" warnings
# that a pip config pointing at absent local indexes prints for every package.
pip_q() {
  local rc=0
  "$VPY" -m pip "$@" 2> >(grep -v "^WARNING: Location 'file:" >&2 || true) || rc=$?
  wait 2>/dev/null || true
  return $rc
}

# ---------------------------------------------------------------------------------------------
# 3. torch
# ---------------------------------------------------------------------------------------------
# A host with an NVIDIA GPU (nvidia-smi present and answering) gets a CUDA build of torch from
# the PyTorch index ($TORCH_CUDA_INDEX); any other host the CPU build.
has_nvidia_gpu() { command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; }
setup_torch() {
  local v args=()
  if v="$("$VPY" -W ignore -c 'import torch; print(torch.__version__, torch.version.cuda or "cpu")' 2>/dev/null)"; then
    say "3/4 torch: present ($v), skipping"
    if has_nvidia_gpu && [[ "$v" == *" cpu" ]]; then
      say "    WARNING: this host has an NVIDIA GPU but torch is a CPU build; for the GPU:"
      say "    $VPY -m pip install --force-reinstall $TORCH_REQ --index-url $TORCH_CUDA_INDEX"
    fi
    return 0
  fi
  if has_nvidia_gpu && [[ -z "${LUCIDZERO_TORCH:-}" ]]; then
    args=(--index-url "$TORCH_CUDA_INDEX")
    say "3/4 torch: not importable; NVIDIA GPU found: pip install $TORCH_REQ (CUDA build, $TORCH_CUDA_INDEX)"
  else
    say "3/4 torch: not importable; pip install $TORCH_REQ"
  fi
  pip_q install -q "$TORCH_REQ" "${args[@]}" || die "pip install $TORCH_REQ failed"
  v="$("$VPY" -W ignore -c 'import torch; print(torch.__version__)')" || die "torch installed but 'import torch' fails"
  say "    torch $v installed"
}

# ---------------------------------------------------------------------------------------------
# 4. The project (editable, with dev extras)
# ---------------------------------------------------------------------------------------------
project_installed_here() {
  # The distribution is installed and its packages resolve to this checkout (-I: the current
  # directory is not on sys.path, so only the editable install can make this true).
  "$VPY" -I - "$ROOT" <<'EOF' 2>/dev/null
import importlib.metadata as md, importlib.util, os, sys
md.version("lucidzero")
spec = importlib.util.find_spec("shared")
root = os.path.realpath(sys.argv[1])
sys.exit(0 if spec and spec.origin and os.path.realpath(spec.origin).startswith(root + os.sep) else 1)
EOF
}

setup_project() {
  local want have=""
  want="$(sha256sum "$ROOT/pyproject.toml" | cut -d' ' -f1)"
  [[ -f "$STAMP" ]] && have="$(cat "$STAMP")"
  if [[ "$want" == "$have" ]] && project_installed_here; then
    say "4/4 project: installed and pyproject.toml unchanged, skipping"
    return 0
  fi
  if ! project_installed_here; then
    say "4/4 project: not installed in this venv; pip install -e \".[dev]\""
  else
    say "4/4 project: pyproject.toml changed since last install; pip install -e \".[dev]\""
  fi
  pip_q install -q -e "$ROOT[dev]" || die "pip install -e \".[dev]\" failed (see pip's error above)"
  project_installed_here || die "pip install -e succeeded but the project does not import from $ROOT"
  echo "$want" >"$STAMP"
  say "    installed (stamp $STAMP)"
}

# ---------------------------------------------------------------------------------------------
# Test dependency: headless Chromium (optional: without it the report-loading test skips)
# ---------------------------------------------------------------------------------------------
setup_test_browser() {
  if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then
    say "test browser (chromium, for the explain report test): present, skipping"
    return 0
  fi
  if [[ "${LUCIDZERO_SKIP_APT:-0}" == 1 || "$(id -u)" != 0 ]] || ! command -v apt-get >/dev/null 2>&1; then
    say "test browser: chromium missing (not root, no apt-get or LUCIDZERO_SKIP_APT=1);"
    say "         tests/test_explain.py skips its HTML check (install: apt-get install chromium)"
    return 0
  fi
  say "test browser: apt-get install chromium"
  if ! env DEBIAN_FRONTEND=noninteractive apt-get -qq install -y --no-install-recommends chromium \
      >/dev/null 2>&1; then
    env DEBIAN_FRONTEND=noninteractive apt-get -qq update >/dev/null 2>&1 || true
    env DEBIAN_FRONTEND=noninteractive apt-get -qq install -y --no-install-recommends chromium \
      >/dev/null 2>&1 || { say "WARNING: apt-get install chromium failed; the HTML test will skip"; return 0; }
  fi
  say "    chromium installed"
}

setup_gl
setup_test_browser
setup_venv
setup_torch
setup_project
say "done in $((SECONDS - t0))s: venv $VENV"
