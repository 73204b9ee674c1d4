#!/usr/bin/env bash
# The Python package's tests (python/): a virtual environment under target/python-venv
# (created once, reused after; `git clean` of target/ resets it), `pip install ./python`
# into it (numpy and pyarrow from PyPI), then the unittest suite.
#
# Without python3 (>= 3.9) or its venv module this prints one line saying what to install and
# exits 0, unless UNITEDVLN_REQUIRE_PYTHON=1 (CI), which makes it a failure.
# Torch is not installed here (too big for CI): the torch tests skip, each with one line. When
# UNITEDVLN_PYTHON_TORCH names a python that has torch (and numpy, pyarrow), the suite also
# runs with it on the source tree (PYTHONPATH=python), and there a missing torch fails.
# UNITEDVLN_FUTURE_NODES_ROOT (a pipeline output root) makes the suite check that real output;
# unset, it is the tiny fuse pipeline's output, when target/release/unitedvln is built.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=target/python-venv

unavailable() {
    if [ "${UNITEDVLN_REQUIRE_PYTHON:-}" = 1 ]; then
        echo "python tests: $1; UNITEDVLN_REQUIRE_PYTHON=1 makes this a failure" >&2
        exit 1
    fi
    echo "python tests skipped: $1"
    exit 0
}

command -v python3 >/dev/null || unavailable "no python3 (apt-get install python3 python3-venv)"
python3 -c 'import sys; sys.exit(sys.version_info < (3, 9))' ||
    unavailable "python3 is $(python3 -c 'import platform; print(platform.python_version())'), the package needs >= 3.9"

# Reuse the environment while its python runs; else (re)create it. Debian's python3 has a venv
# module but without python3-venv it cannot install pip into the environment: say so.
if ! "$venv/bin/python" -c 'import pip' >/dev/null 2>&1; then
    rm -rf "$venv"
    mkdir -p target
    if ! log=$(python3 -m venv "$venv" 2>&1); then
        rm -rf "$venv"
        unavailable "python3 cannot create a virtual environment (apt-get install python3-venv): $(printf '%s' "$log" | tail -n 1)"
    fi
fi

# The loader against real output: the tiny fuse pipeline, run by the binary that `cargo test
# --release` (make test's first step) built. A rerun finds it up to date.
if [ -z "${UNITEDVLN_FUTURE_NODES_ROOT:-}" ] && [ -x target/release/unitedvln ]; then
    echo "python tests: data_samples/tiny_fuse.toml into target/python-tiny"
    if ! log=$(target/release/unitedvln run data_samples/tiny_fuse.toml --out target/python-tiny 2>&1); then
        printf '%s\n' "$log" >&2
        echo "python tests: the tiny fuse pipeline failed" >&2
        exit 1
    fi
    export UNITEDVLN_FUTURE_NODES_ROOT=target/python-tiny
fi

echo "python tests: pip install ./python into $venv"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check ./python
# The installed package, not the source tree, is under test: unittest puts only python/tests
# on the path.
"$venv/bin/python" -m unittest discover -s python/tests -t python/tests -v

if [ -n "${UNITEDVLN_PYTHON_TORCH:-}" ]; then
    echo "python tests: again with $UNITEDVLN_PYTHON_TORCH (torch; the source tree)"
    PYTHONPATH=python UNITEDVLN_REQUIRE_TORCH=1 "$UNITEDVLN_PYTHON_TORCH" -m unittest discover -s python/tests -t python/tests -v
fi
