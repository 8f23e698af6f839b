#!/usr/bin/env bash
# The project's test command: set up; run the fast lane (pytest -m "not slow", in parallel) and
# then the end-to-end lane (pytest -m slow, one test at a time: real-time timing is asserted
# there); then lint (ruff), type-check (mypy) and check the layer contracts (lint-imports).
# Arguments, when given, replace the two lanes: bash scripts/test.sh -m "not slow" runs the
# fast lane only, bash scripts/test.sh tests/companion/cli/test_config.py one file.
set -uo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --ray || exit 1  # with the ray extra: its tests run here too
# Let pytest cache its rewritten test modules even where the environment turns bytecode off.
unset PYTHONDONTWRITEBYTECODE

lane() {  # run pytest; "no tests collected" (5) counts as 0 here, reported by the caller
  .venv/bin/python -m pytest "$@"
  local rc=$?
  if [ "$rc" -eq 5 ]; then return 55; fi
  return "$rc"
}

if [ "$#" -gt 0 ]; then
  lane "$@"; rc=$?
  if [ "$rc" -eq 55 ]; then echo "pytest collected no tests" >&2; exit 1; fi
  [ "$rc" -eq 0 ] || exit "$rc"
else
  lane -m "not slow"; fast=$?
  lane -m slow -n 0; slow=$?
  if [ "$fast" -eq 55 ] && [ "$slow" -eq 55 ]; then echo "pytest collected no tests" >&2; exit 1; fi
  for rc in "$fast" "$slow"; do
    if [ "$rc" -ne 0 ] && [ "$rc" -ne 55 ]; then exit "$rc"; fi
  done
fi
.venv/bin/ruff check . || exit 1
.venv/bin/mypy || exit 1
.venv/bin/lint-imports || exit 1
