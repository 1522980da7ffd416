#!/usr/bin/env bash
# The test suite (`make test`): two pytest-xdist workers, a file with module fixtures on one
# worker (its xdist_group mark).  A worker killed by a signal fails the test it was running:
# jax 0.10.2's CPU runtime has segfaulted inside its persistent compilation cache (reading
# an entry, 2026-12-20: tests/test_direct.py, a clean clone; writing one, tests/conftest.py).
# Where every failure of the run is such a crash, those tests, and only they, run once more
# in one process, and that run decides; any other failure fails the suite at once.
#     tests/run_suite.sh PYTHON LOG [PYTEST_ARGS...]   (default: tests)
set -uo pipefail
py=$1 log=$2
shift 2
[ $# -gt 0 ] || set -- tests
"$py" -m pytest -q -n 2 --dist loadgroup "$@" 2>&1 | tee "$log"
rc=${PIPESTATUS[0]}
[ "$rc" -eq 0 ] && exit 0
# xdist names a crashed test "path::name@group"; the group suffix is not part of the node id.
mapfile -t crashed < <(sed -n "s/^worker '[^']*' crashed while running '\(.*\)'$/\1/p" "$log" | sed 's/@[^@]*$//' | sort -u)
# A test may be reported once per crash (xdist gives a crashed worker's group to another
# worker, which can crash in the same test): count each failed test once.
failures=$(sed -n 's/^\(FAILED\|ERROR\) \([^ ]*\).*/\2/p' "$log" | sed 's/@[^@]*$//' | sort -u | wc -l)
if [ "${#crashed[@]}" -eq 0 ] || [ "$failures" -ne "${#crashed[@]}" ]; then
    exit "$rc"
fi
echo "run_suite: ${#crashed[@]} test(s) failed only because their worker crashed; once more, in one process:"
printf '  %s\n' "${crashed[@]}"
"$py" -m pytest -q "${crashed[@]}" 2>&1 | tee -a "$log"
exit "${PIPESTATUS[0]}"
