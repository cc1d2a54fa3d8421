#!/usr/bin/env bash
# Builds the extension pe_ddpg._core with AddressSanitizer and
# UndefinedBehaviorSanitizer and runs the buffer tests against it. Exits
# non-zero on any failed test and on any sanitizer report.
#
#   tools/sanitize.sh                 smoke test, then tests/test_buffer*.py
#   tools/sanitize.sh -k persistence  extra arguments go to pytest
#   tools/sanitize.sh --clean         the same, then delete its venv and build folder
#
# Everything lives in its own folders, so the development venv (.venv) and its
# editable build are never touched:
#   build/asan-venv   a venv with the package's dependencies (constrained by
#                     requirements/cpu.txt, as in CI), its test extra and its
#                     build requirements; remade when those change
#   build/asan        the CMake build folder, kept for fast incremental rebuilds
# Override with PE_DDPG_ASAN_VENV / PE_DDPG_ASAN_BUILD; PYTHON picks the
# interpreter the venv is made from (default: python3).
#
# ASan must be the first runtime loaded into the process, and python itself is
# not instrumented, so the runtime the extension links against is preloaded
# (LD_PRELOAD). Leak detection is off: CPython frees little at exit by design.
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
VENV=${PE_DDPG_ASAN_VENV:-$ROOT/build/asan-venv}
BUILD=${PE_DDPG_ASAN_BUILD:-$ROOT/build/asan}
PYTHON=${PYTHON:-python3}
export CMAKE_BUILD_PARALLEL_LEVEL=${CMAKE_BUILD_PARALLEL_LEVEL:-2}
# The venv's imports write the bytecode they compile (see --no-compile below), whatever the caller's environment.
unset PYTHONDONTWRITEBYTECODE

clean=0
pytest_args=()
for argument in "$@"; do
  case $argument in
    --clean) clean=1 ;;
    *) pytest_args+=("$argument") ;;
  esac
done

SCRATCH=$(mktemp -d "${TMPDIR:-/tmp}/pe_ddpg-sanitize.XXXXXX")
REPORTS=$SCRATCH/reports  # sanitizer reports only: anything here fails the run
mkdir "$REPORTS"
cleanup() {
  rm -rf "$SCRATCH"
  if [[ $clean == 1 ]]; then rm -rf "$VENV" "$BUILD"; fi
}
trap cleanup EXIT

step() { printf '\n==> %s\n' "$*"; }
seconds() { echo $(( $(date +%s) - $1 )); }

# ---------------------------------------------------------------- venv
# What the venv needs, read from pyproject.toml: the runtime dependencies
# (importing pe_ddpg imports the agent, so torch too), what the buffer tests
# take of the test extra (pytest and pytest-xdist, which pyproject's addopts
# name, hypothesis, scipy), and the build
# requirements (the package is built without isolation); constrained by
# requirements/cpu.txt as in CI (torch's CPU build).
started=$(date +%s)
"$PYTHON" - "$ROOT/pyproject.toml" > "$SCRATCH/requirements.txt" <<'PY'
import sys, tomllib
pyproject = tomllib.load(open(sys.argv[1], "rb"))
buffer_tests = [requirement for requirement in pyproject["project"]["optional-dependencies"]["test"]
                if requirement.startswith(("pytest", "hypothesis", "scipy"))]
wanted = pyproject["project"]["dependencies"] + buffer_tests
print("\n".join(wanted + pyproject["build-system"]["requires"]))
PY
if [[ -f $ROOT/requirements/cpu.txt ]]; then
  cp "$ROOT/requirements/cpu.txt" "$SCRATCH/constraints.txt"
else
  echo "torch==2.13.0" > "$SCRATCH/constraints.txt"
fi
if ! command -v cmake >/dev/null || ! command -v ninja >/dev/null; then
  printf 'cmake>=3.18\nninja\n' >> "$SCRATCH/requirements.txt"  # scikit-build-core needs both
fi
cat "$SCRATCH/requirements.txt" "$SCRATCH/constraints.txt" > "$SCRATCH/stamp.txt"
if [[ ! -x $VENV/bin/python ]] || ! cmp -s "$SCRATCH/stamp.txt" "$VENV/pe_ddpg-requirements.txt"; then
  step "creating $VENV"
  rm -rf "$VENV"
  "$PYTHON" -m venv "$VENV"
  # --no-compile: byte-compiling torch's files would take longer than installing them; imports compile what runs
  # (once: PYTHONDONTWRITEBYTECODE is unset above).
  "$VENV/bin/python" -m pip install --quiet --no-compile -r "$SCRATCH/requirements.txt" -c "$SCRATCH/constraints.txt"
  cp "$SCRATCH/stamp.txt" "$VENV/pe_ddpg-requirements.txt"
  echo "venv ready in $(seconds "$started") s"
fi

# ---------------------------------------------------------------- build
step "building pe_ddpg with PE_DDPG_SANITIZE=ON into $BUILD"
started=$(date +%s)
# A plain (not editable) install into the venv's site-packages, so nothing
# points back into the source tree's python/ folder.
"$VENV/bin/python" -m pip install --quiet --no-deps --no-build-isolation --force-reinstall \
  --config-settings=cmake.define.PE_DDPG_SANITIZE=ON \
  --config-settings=cmake.build-type=RelWithDebInfo \
  --config-settings=build-dir="$BUILD" \
  "$ROOT"
echo "built in $(seconds "$started") s"

# Located without importing it: the extension cannot load before ASan is preloaded.
CORE=$(cd "$SCRATCH" && "$VENV/bin/python" -c '
import glob, importlib.util, os
package = os.path.dirname(importlib.util.find_spec("pe_ddpg").origin)
print(*glob.glob(os.path.join(package, "_core*.so")))')
case $CORE in
  "$VENV"/*) ;;
  *) echo "error: pe_ddpg._core resolves to $CORE, not to the sanitized install in $VENV" >&2; exit 1 ;;
esac
ASAN_RUNTIME=$(ldd "$CORE" | awk '/libasan\.so/ {print $3}')
UBSAN_RUNTIME=$(ldd "$CORE" | awk '/libubsan\.so/ {print $3}')
if [[ -z $ASAN_RUNTIME ]]; then
  echo "error: $CORE is not linked against libasan: the sanitizer build did not take effect" >&2
  exit 1
fi
echo "engine: $CORE"
echo "preloading: $ASAN_RUNTIME ${UBSAN_RUNTIME}"

# ---------------------------------------------------------------- run
# A report fails the run three ways: the process exits at once (86 for ASan,
# 87 for UBSan); ASan also writes it to a file in $REPORTS (one per process,
# subprocesses included); and UBSan, which writes only to stderr, is found in
# the output, which pytest leaves uncaptured at the descriptor level
# (--capture=sys) so that a report is shown even when the process dies.
run_sanitized() {
  env LD_PRELOAD="$ASAN_RUNTIME${UBSAN_RUNTIME:+ $UBSAN_RUNTIME}" \
    PYTHONMALLOC=malloc \
    ASAN_OPTIONS="detect_leaks=0:halt_on_error=1:abort_on_error=0:exitcode=86:strict_string_checks=1:detect_stack_use_after_return=1:check_initialization_order=1:log_path=$REPORTS/asan" \
    UBSAN_OPTIONS="halt_on_error=1:print_stacktrace=1:exitcode=87" \
    "$@" 2>&1 | tee -a "$SCRATCH/output.log"
  return "${PIPESTATUS[0]}"
}

report_and_exit() {
  local status=$1
  if compgen -G "$REPORTS/*" >/dev/null; then
    echo >&2
    echo "==> AddressSanitizer reports:" >&2
    cat "$REPORTS"/* >&2
    status=1
  fi
  if grep -qE 'runtime error:|ERROR: [A-Za-z]+Sanitizer|SUMMARY: [A-Za-z]+Sanitizer' "$SCRATCH/output.log"; then
    echo >&2
    echo "==> sanitizer reports in the output:" >&2
    grep -E -A3 'runtime error:|ERROR: [A-Za-z]+Sanitizer|SUMMARY: [A-Za-z]+Sanitizer' "$SCRATCH/output.log" >&2
    status=1
  fi
  if [[ $status == 0 ]]; then echo "sanitizers: no reports"; fi
  exit "$status"
}

touch "$SCRATCH/output.log"
step "smoke test (tools/sanitize_smoke.py)"
started=$(date +%s)
status=0
(cd "$ROOT" && run_sanitized "$VENV/bin/python" tools/sanitize_smoke.py) || status=$?
echo "smoke test: exit $status in $(seconds "$started") s"
if [[ $status != 0 ]]; then report_and_exit "$status"; fi

shopt -s nullglob
tests=("$ROOT"/tests/test_buffer*.py)
shopt -u nullglob
if [[ ${#tests[@]} == 0 ]]; then
  echo "no tests/test_buffer*.py yet: ran the smoke test only"
  report_and_exit 0
fi

step "pytest ${tests[*]#"$ROOT"/} ${pytest_args[*]:-}"
started=$(date +%s)
status=0
# From the repository root, for pyproject's pytest settings; python/ is not on
# sys.path there, so `import pe_ddpg` finds the sanitized install.
# Both tiers: the long random programs of the slow tier are what finds memory errors. In one process (-n 0), so
# that every report lands in this output.
(cd "$ROOT" && run_sanitized "$VENV/bin/python" -m pytest -p no:cacheprovider --capture=sys -q -n 0 -m "slow or not slow" "${tests[@]}" \
  ${pytest_args[@]+"${pytest_args[@]}"}) || status=$?
echo "pytest: exit $status in $(seconds "$started") s"
report_and_exit "$status"
