#!/usr/bin/env bash
# The test suite (`make test`): two pytest-xdist workers, a file with module fixtures on one
# worker (its xdist_group mark).  jax 0.10.2's CPU runtime has segfaulted inside its
# persistent compilation cache (reading an entry, 2026-12-20: tests/test_direct.py, a clean
# clone; writing one: tests/conftest.py, notebook 03, tests/test_reference.py).  A worker
# killed so fails the test it was running, and xdist may end the whole session there
# ("Unexpectedly no active workers available", 2026-12-21: one test never ran).  Where
# the run shows such a crash, every test that did not pass (tests/conftest.py lists the
# ones that did) runs once more in one process, and that run decides: a real failure fails
# it again.
#     tests/run_suite.sh PYTHON LOG [PYTEST_ARGS...]   (default: tests)
set -uo pipefail
py=$1 log=$2
shift 2
[ $# -gt 0 ] || set -- tests
passed="$log.passed"
: > "$passed"
FFJAX_SUITE_PASSED="$passed" "$py" -m pytest -q -n 2 --dist loadgroup "$@" 2>&1 | tee "$log"
rc=${PIPESTATUS[0]}
[ "$rc" -eq 0 ] && exit 0
if ! grep -qE "node down:|crashed while running|^Fatal Python error" "$log"; then
    exit "$rc"
fi
# xdist names a crashed test "path::name@group"; the group suffix is not part of the node id.
# Not passed: collected and never reported passed, or failed other than by a crash (xdist
# may run a crashed test again on the worker that replaces the crashed one).
strip() { sed 's/@[^@ ]*$//' | sort -u; }
crashed=$(sed -n "s/^worker '[^']*' crashed while running '\(.*\)'$/\1/p" "$log" | strip)
failed=$(sed -nE 's/^(FAILED|ERROR) //p' "$log" | sed 's/ - .*//' | strip)
collected=$("$py" -m pytest -q --collect-only "$@" 2>/dev/null | grep "::" | sort -u)
mapfile -t rest < <(sort -u <(comm -23 <(printf '%s\n' "$collected") <(strip < "$passed")) \
                            <(comm -23 <(printf '%s\n' "$failed") <(printf '%s\n' "$crashed")) | grep .)
if [ "${#rest[@]}" -eq 0 ]; then
    echo "run_suite: a worker crashed; every test passed (a crashed one when run again by xdist)"
    exit 0
fi
echo "run_suite: a worker crashed; the ${#rest[@]} test(s) that did not pass, once more, in one process:"
printf '  %s\n' "${rest[@]}"
"$py" -m pytest -q "${rest[@]}" 2>&1 | tee -a "$log"
exit "${PIPESTATUS[0]}"
