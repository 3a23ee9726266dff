#!/usr/bin/env bash
# Install mupif-lite into the current Python (pip, editable) and, with --full, what the whole test
# suite and the benchmarks need: Pyro5 (the bench extra), Debian's libsuitesparse-dev + scikit-sparse 0.4.16 (CHOLMOD) and YADE 2023.02a with
# its venv (YADE imports only in Debian's /usr/bin/python3). Idempotent; run as root or with sudo.
set -euo pipefail
cd "$(dirname "$0")"
FULL=0
[[ "${1:-}" == "--full" ]] && FULL=1
PY=${PYTHON:-python3}
SUDO=""; [[ $(id -u) -ne 0 ]] && SUDO="sudo"
if [[ $FULL -eq 1 ]]; then
    export DEBIAN_FRONTEND=noninteractive
    if ! dpkg -s yade python3-yade python3-venv libsuitesparse-dev >/dev/null 2>&1; then
        $SUDO apt-get update -qq
        $SUDO apt-get install -y -qq libsuitesparse-dev yade python3-yade python3-venv >/dev/null
    fi
fi
EXTRAS="test,plot"
[[ $FULL -eq 1 ]] && EXTRAS="test,plot,bench,cluster"   # cluster: dask[distributed] (AppSet("dask"), dask-worker)
$PY -m pip install -q --disable-pip-version-check -e ".[$EXTRAS]"
# pyenv only puts new console scripts (mupif-lite) on PATH after a rehash
if command -v pyenv >/dev/null 2>&1; then pyenv rehash; fi
command -v mupif-lite >/dev/null 2>&1 || echo "install.sh: mupif-lite was installed into $($PY -c 'import sysconfig; print(sysconfig.get_path("scripts"))'), which is not on PATH" >&2
if [[ $FULL -eq 1 ]]; then
    $PY -m pip install -q --disable-pip-version-check "scikit-sparse==0.4.16" \
        || echo "install.sh: scikit-sparse did not build; the FEM app falls back to SuperLU" >&2
    if $PY -c "import apps.dem_app.yade_backend.env" 2>/dev/null; then
        $PY -m apps.dem_app.yade_backend.env setup
    fi
fi
