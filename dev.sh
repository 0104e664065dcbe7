#!/usr/bin/env bash
# dcmg's two set-up commands (see README):
#   ./dev.sh demo   - the main job on the embedded default (everything on this host)
#   ./dev.sh test   - the whole test suite (what .ci/run calls)
# Each creates or reuses an isolated environment in .venv and installs what it needs.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$here"
PY="${PYTHON:-python3}"
VENV="$here/.venv"

ensure_env() {
    if ! "$PY" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' 2>/dev/null; then
        echo "dev.sh: need Python >= 3.11 as '$PY' (set PYTHON=/path/to/python3.11)" >&2
        exit 2
    fi
    if [ ! -x "$VENV/bin/python" ]; then
        echo "dev.sh: creating $VENV" >&2
        "$PY" -m venv "$VENV"
    fi
    # reinstall only when the project's metadata changed
    stamp="$VENV/.dcmg-installed"
    want="$(cat pyproject.toml constraints.txt | sha256sum | cut -d' ' -f1)"
    if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
        echo "dev.sh: installing dcmg and its dependencies into $VENV" >&2
        "$VENV/bin/python" -m pip install --quiet --upgrade pip
        "$VENV/bin/python" -m pip install --quiet -c constraints.txt -e ".[test]"  # the tested versions
        echo "$want" > "$stamp"
    fi
}

cmd="${1:-}"
shift || true
case "$cmd" in
    demo)
        ensure_env
        out="${DCMG_OUT:-$here/out/paper}"
        mkdir -p "$out"
        exec "$VENV/bin/python" -m services.demo --out "$out" "$@"
        ;;
    test)
        ensure_env
        # tests/services/test_dashboard.py drives Debian's Chromium (never a browser download)
        if [ ! -x /usr/bin/chromium ] && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
            echo "dev.sh: installing chromium (apt-get) for the dashboard's browser test" >&2
            apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
        fi
        export MPLBACKEND=Agg
        exec "$VENV/bin/python" -m pytest "$@"
        ;;
    *)
        echo "usage: ./dev.sh demo [--out DIR]  |  ./dev.sh test [pytest args]" >&2
        exit 2
        ;;
esac
