# Sourced by run.sh and test.sh: create (first use) or reuse the local virtual environment
# .venv and install this package with its extras; re-install when pyproject.toml changes.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
py="${PYTHON:-}"
if [ -z "$py" ]; then
  for cand in python3.11 python3.12 python3.13 python3; do
    if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
      py="$cand"; break
    fi
  done
fi
[ -n "$py" ] || { echo "deepleng_ctrl needs Python >= 3.11 (set PYTHON=/path/to/python3.11)" >&2; exit 1; }
if [ ! -x "$root/.venv/bin/python" ]; then
  echo "creating $root/.venv with $py" >&2
  "$py" -m venv "$root/.venv"
fi
stamp="$root/.venv/.deepleng_installed"
want="$(sha256sum "$root/pyproject.toml" | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "installing deepleng_ctrl and its dependencies into .venv (first run: a few minutes)" >&2
  "$root/.venv/bin/python" -m pip install --quiet --upgrade pip
  "$root/.venv/bin/python" -m pip install --quiet -e "$root[dev,bench]"
  echo "$want" > "$stamp"
fi
export PATH="$root/.venv/bin:$PATH"
export MPLBACKEND=Agg
# the matrices here are small (16x16 to 184x184): a multi-threaded BLAS only adds
# synchronization, and under load it made building a QP tracker 1-8 s instead of 0.2-0.6 s
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
