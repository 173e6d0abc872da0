#!/usr/bin/env bash
# Installs what the peer benchmarks need, idempotently: Debian's OSMesa (VTK
# renders offscreen through it), VolPack and a C compiler, and a Python venv
# at bench/peers/.venv with VTK and NumPy from PyPI (plus zstandard, which
# bench/peers/pvs_to_raw.py uses to read paravol's store).
# Run as root. Not part of CI: the peers are only run by bench/peers/run.sh.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"

debs=(libosmesa6 libvolpack1-dev gcc libc6-dev)
missing=()
for p in "${debs[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
    echo "setup: installing Debian packages: ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${missing[@]}"
else
    echo "setup: Debian packages present: ${debs[*]}"
fi

python=${PYTHON:-python3}
venv="$here/.venv"
if [[ ! -x "$venv/bin/python" ]]; then
    echo "setup: creating $venv"
    "$python" -m venv "$venv"
fi
if ! "$venv/bin/python" -c 'import vtk, numpy, zstandard' 2>/dev/null; then
    echo "setup: installing vtk, numpy, zstandard into $venv"
    "$venv/bin/pip" install -q --upgrade pip
    "$venv/bin/pip" install -q vtk numpy zstandard
fi
"$venv/bin/python" -c 'import vtk, numpy, zstandard; print("setup: vtk", vtk.vtkVersion.GetVTKVersion(), "numpy", numpy.__version__, "zstandard", zstandard.__version__)'
echo "setup: done"
