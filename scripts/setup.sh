#!/usr/bin/env bash
# Idempotent set-up for vesifem on Debian (12 "bookworm" or 13 "trixie").
#
# 1. Debian packages (apt, as root or through sudo): DOLFINx and the tools its form JIT needs
#    (a C compiler and the Python headers), gmsh, numba and h5py built against Debian's numpy,
#    and OpenBLAS (Debian's default libblas is the slow reference BLAS; dense boundary-element
#    solves are 50x faster with OpenBLAS, selected automatically by Debian's alternatives).
# 2. A virtual environment .venv made from /usr/bin/python3 with --system-site-packages, so that
#    it sees dolfinx/petsc4py/basix/ffcx, and a pip constraint file inside the venv (referenced from
#    .venv/pip.conf) that pins numpy, scipy, numba and h5py to the Debian versions: an unpinned
#    pip install would upgrade numpy and break the compiled DOLFINx/petsc4py extensions.
# 3. vesifem itself, editable, with its PyPI-only dependencies (meshio, tqdm, matplotlib,
#    dask and distributed pinned for the sweeps, pytest, ruff, mypy), and fmm3dpy==2.1.0 (the FMM single-layer backend) without its declared
#    dependencies: its wheel asks for numpy>=1.26.4 but runs on Debian 12's numpy 1.24.2
#    (tests/test_bem_backends.py checks it against the direct sums), and letting pip resolve
#    it would replace the numpy DOLFINx is built against.
#
# Re-running it does nothing once everything is in place.
set -euo pipefail
cd "$(dirname "$0")/.."

APT_PACKAGES="python3-dolfinx python3-dev python3-venv build-essential python3-gmsh python3-numba python3-h5py libopenblas0-pthread"

missing=""
for p in $APT_PACKAGES; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
if [ -n "$missing" ]; then
  echo "[setup] installing Debian packages:$missing"
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq --no-install-recommends $missing >/dev/null
fi

PY=/usr/bin/python3
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv from $PY (system site packages visible)"
  $PY -m venv --system-site-packages .venv
fi

# Pin the compiled scientific stack to what Debian built DOLFINx against (read from the system).
$PY - > .venv/constraints.txt <<'PYEOF'
import importlib.metadata as md
for name in ("numpy", "scipy", "numba", "h5py"):
    try:
        print(f"{name}=={md.version(name)}")
    except md.PackageNotFoundError:
        pass
PYEOF
cat > .venv/pip.conf <<PIPEOF
[global]
constraint = $(pwd)/.venv/constraints.txt
PIPEOF

FMM3DPY=2.1.0
stamp=.venv/.vesifem-installed
want=$( (cat pyproject.toml .venv/constraints.txt; echo "fmm3dpy $FMM3DPY") | sha1sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[setup] installing vesifem and its PyPI dependencies into .venv"
  .venv/bin/python -m pip install -q --disable-pip-version-check -e ".[dev]"
  .venv/bin/python -m pip install -q --disable-pip-version-check --no-deps "fmm3dpy==$FMM3DPY"
  echo "$want" > "$stamp"
fi
# Fail early, with a clear message, if the pinned stack does not import together.
.venv/bin/python -c "import dolfinx, numpy, scipy, numba, meshio, gmsh, fmm3dpy, distributed; print('[setup] ok: dolfinx', dolfinx.__version__, 'numpy', numpy.__version__)"
