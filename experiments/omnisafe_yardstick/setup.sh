#!/usr/bin/env bash
# The Python environment of the OmniSafe yardstick (issue 22), with the
# versions its committed runs used. Usage: setup.sh VENV_DIR
#
# OmniSafe 0.5.0 is installed without its dependencies (its safety-gymnasium
# 1.0.0 does not import on Python 3.11, and pygame 2.1.0 does not build
# without SDL); the listed ones are installed by hand, and patch_omnisafe.py
# makes `import omnisafe` skip the Safety-Gymnasium adapters. gym 0.15.7 and
# cloudpickle 1.2.2 are what the authors' environment imports.
set -euo pipefail
venv=${1:?usage: setup.sh VENV_DIR}
here=$(cd "$(dirname "$0")" && pwd)
python3 -m venv "$venv"
"$venv/bin/pip" install -q torch==2.15.0 numpy==1.26.4 gymnasium==1.4.0 pandas==2.0.3 PyYAML==6.0.5 typer==0.29.3 \
  matplotlib==3.11.2 seaborn==0.13.2 tensorboard==2.22.0 moviepy==2.2.1 wandb==0.31.0 gdown==6.5.2 \
  gym==0.15.7 cloudpickle==1.2.2
"$venv/bin/pip" install -q --no-deps omnisafe==0.5.0
"$venv/bin/python" "$here/patch_omnisafe.py"
"$venv/bin/python" -c 'import omnisafe; print("omnisafe", omnisafe.__version__, "ready")'
