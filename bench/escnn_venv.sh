#!/usr/bin/env bash
# Build the separate benchmark venv that has escnn 1.0.11 next to this project, for
# bench/escnn_blocks.py (and bench/bench_linear.py's escnn column).  Never run pip for
# escnn in the main environment: escnn needs numpy < 2 and, to build py3nj, gfortran.
#
#   bash bench/escnn_venv.sh [VENV]        # default VENV: /work/venvs/escnn
#   VENV/bin/python -m bench.escnn_blocks --quick
#
# The project itself is not pip-installed there; the benchmark finds it on PYTHONPATH
# (run it from the repository root, or set PYTHONPATH=<repo>).
set -euo pipefail
VENV="${1:-/work/venvs/escnn}"

if ! command -v gfortran >/dev/null 2>&1; then
    apt-get update
    apt-get install -y gfortran
fi

python3 -m venv "$VENV"
PY="$VENV/bin/python"
export PATH="$VENV/bin:$PATH"   # the py3nj build runs meson and ninja from the venv
"$PY" -m pip install --upgrade "pip<25" wheel
# torch first, the CPU build the main environment has (2.13.0+cpu)
# (on the project's machines pip's find-links, /opt/wheels, holds the +cpu wheel; stop if
# pip picked another build)
"$PY" -m pip install "torch==2.13.0"
"$PY" -c 'import torch; assert torch.__version__.endswith("+cpu"), "not the CPU build: " + torch.__version__; print("torch", torch.__version__)'

# py3nj (an escnn dependency) is a Fortran extension built by f2py with meson-python and
# gfortran; build it against the venv's numpy < 2 (no build isolation).
"$PY" -m pip install "numpy<2" meson-python meson ninja
"$PY" -m pip install --no-build-isolation py3nj
"$PY" -m pip install "numpy<2" "escnn==1.0.11"
"$PY" - <<'EOF'
import numpy, torch, escnn
print("numpy", numpy.__version__, "torch", torch.__version__, "escnn ok")
EOF
