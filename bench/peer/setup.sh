#!/usr/bin/env bash
# Creates the git-ignored virtual environment bench/peer/.venv for the PyTorch peer benchmark and
# installs the pinned packages of bench/peer/requirements.txt into it. Safe to run again.
#
# The peer runs on the CPU only, but PyPI's torch wheel is the CUDA build and there is no CPU
# wheel on PyPI: even libtorch_cpu.so is linked against libcudart and libcupti, so
# `pip install torch --no-deps` fails at `import torch`. The CUDA libraries are therefore
# installed too (about 5 GB); they are loaded but never used.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
python="${PYTHON:-python3}"
if [ ! -x "$here/.venv/bin/python" ]; then
    "$python" -m venv "$here/.venv"
fi
# No cache: the wheels would otherwise take another 3 GB of disk.
"$here/.venv/bin/python" -m pip install --quiet --no-cache-dir --disable-pip-version-check -r "$here/requirements.txt"
"$here/.venv/bin/python" -c 'import torch; torch.ones(2) @ torch.ones(2); print("peer venv ready:", torch.__version__)'
