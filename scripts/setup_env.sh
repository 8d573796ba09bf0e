#!/usr/bin/env bash
# Sets up everything `make demo` and `make test` need on a fresh machine:
#   1. the Debian packages Open3D needs (libusb-1.0-0 to import, libvulkan1 + mesa-vulkan-drivers
#      for offscreen rendering on the CPU), and a C compiler and Python's headers when missing (the
#      point BA's inner loops, stvo/geom/_point_ba_c.c, and the stvo matcher's correlation lookup,
#      stvo/net/_corr_c.c, are built at install), installed with
#      apt-get when running as root;
#   2. Debian's chromium for the test that opens report.html in a real headless browser (root only;
#      otherwise that test is skipped outside CI and the command is printed);
#   3. a virtual environment in $VENV (default .venv) with numpy and torch==2.13.0 installed FIRST
#      (the CPU wheel on this machine's disk; any other torch spec would download a multi-GB CUDA
#      build; numpy in the same step, so that torch never starts without it and warns), then this
#      project with its dev, viewer (rerun-sdk) and batch (ray) extras.
# Re-running is cheap: each step is skipped when already done.
set -euo pipefail
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}
APT_PKGS="libusb-1.0-0 libvulkan1 mesa-vulkan-drivers"
TEST_APT_PKGS="chromium"  # tests/stvo_map/test_demo_report.py opens report.html in it

missing=""
for p in $APT_PKGS; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
command -v cc >/dev/null || missing="$missing gcc"
"$PYTHON" -c "import os, sysconfig, sys; sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()['include'], 'Python.h')))" \
  || missing="$missing python3-dev"
if [ -n "$missing" ]; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "[setup] installing Debian packages:$missing"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing) >/dev/null \
      || { echo "[setup] apt-get failed; run: apt-get update && apt-get install -y$missing" >&2; exit 1; }
  else
    echo "[setup] Debian packages that Open3D or the build need are missing. Run as root:" >&2
    echo "        apt-get update && apt-get install -y$missing" >&2
  fi
fi

missing_test=""
for p in $TEST_APT_PKGS; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing_test="$missing_test $p"
done
if [ -n "$missing_test" ]; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "[setup] installing Debian packages for the tests:$missing_test"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing_test) >/dev/null \
      || { echo "[setup] apt-get failed; run: apt-get update && apt-get install -y$missing_test" >&2; exit 1; }
  else
    echo "[setup] the browser test needs Debian packages (it is skipped without them). Run as root:" >&2
    echo "        apt-get update && apt-get install -y$missing_test" >&2
  fi
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating virtual environment $VENV"
  if ! "$PYTHON" -m venv "$VENV"; then
    # Debian's system Python ships venv separately (python3-venv)
    rm -rf "$VENV"
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
      (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv) >/dev/null
      "$PYTHON" -m venv "$VENV"
    else
      echo "[setup] cannot create a virtual environment; run: apt-get install -y python3-venv" >&2
      exit 1
    fi
  fi
fi
PIP="$VENV/bin/python -m pip"
stamp="$VENV/.stvo-setup-stamp"
# (re)install when the project's metadata or its compiled part changed, or the built extension is gone
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ setup.py -nt "$stamp" ] \
    || [ stvo/geom/_point_ba_c.c -nt "$stamp" ] || ! ls stvo/geom/_point_ba_c*.so >/dev/null 2>&1 \
    || [ stvo/net/_corr_c.c -nt "$stamp" ] || ! ls stvo/net/_corr_c*.so >/dev/null 2>&1; then
  echo "[setup] installing numpy and $TORCH_SPEC"
  # (the grep drops pip's noise about optional local index folders; pip's own status decides)
  $PIP install -q numpy "$TORCH_SPEC" 2>&1 | { grep -v "is ignored: it is neither" || true; }
  [ "${PIPESTATUS[0]}" = "0" ] || { echo "[setup] pip install $TORCH_SPEC failed" >&2; exit 1; }
  $VENV/bin/python -c "import torch" || { echo "[setup] torch failed to import" >&2; exit 1; }
  echo "[setup] installing stvo-map (editable, with the dev, viewer and batch extras)"
  $PIP install -q -e '.[dev,viewer,batch]' 2>&1 | { grep -v "is ignored: it is neither" || true; }
  [ "${PIPESTATUS[0]}" = "0" ] || { echo "[setup] pip install -e .[dev,viewer,batch] failed" >&2; exit 1; }
  $VENV/bin/python -c "import stvo, stvo_map, viewers, open3d, pycolmap, evo, trimesh, cv2, pytest, ray, stvo.geom._point_ba_c, stvo.net._corr_c" \
    || { echo "[setup] the project's dependencies failed to import" >&2; exit 1; }
  touch "$stamp"
fi
echo "[setup] environment ready: $VENV"
