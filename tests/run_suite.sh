#!/usr/bin/env bash
# The test suite (`make test`): two pytest-xdist workers, a file with module fixtures on one
# worker (its xdist_group mark).  A worker can die in the middle of a test for reasons that
# are not the test's: jax 0.10.2's CPU runtime has segfaulted inside its persistent
# compilation cache (reading an entry, 2026-12-20: tests/test_direct.py, a clean clone;
# writing one: tests/conftest.py, notebook 03, tests/test_reference.py).  xdist may then end
# the whole session without running the rest ("Unexpectedly no active workers available"),
# and an error in a worker's hook ends it with an INTERNALERROR (rc 3; CI, 2026-12-21, 49 of
# 188 tests run).  Where a run is cut short so (a crash in its log, or pytest's rc 2
# "interrupted" / 3 "internal error"), every test that did not
# pass (tests/conftest.py lists the ones that did) runs again: with the two workers if more
# than a few are left, and, if that is cut short too, once more in one process.  The last
# run decides: a real failure fails it again; a run that is not cut short fails as it is.
#     tests/run_suite.sh PYTHON LOG [PYTEST_ARGS...]   (default: tests)
set -uo pipefail
py=$1 log=$(cd "$(dirname "$2")" && pwd)/$(basename "$2")  # absolute: tests change directory
shift 2
[ $# -gt 0 ] || set -- tests
passed="$log.passed" this_run="$log.run"
: > "$passed"
: > "$log"
xdist=(-n 2 --dist loadgroup)

# One pytest run; its output goes to the terminal, to the log and (alone) to $this_run.
run_pytest() {
    FFJAX_SUITE_PASSED="$passed" "$py" -m pytest -q "$@" 2>&1 | tee -a "$log" | tee "$this_run"
    return "${PIPESTATUS[0]}"
}

cut_short() {  # $1: the run's rc
    [ "$1" -eq 2 ] || [ "$1" -eq 3 ] || grep -qE "node down:|crashed while running|^Fatal Python error" "$this_run"
}

# xdist names a crashed test "path::name@group"; the group suffix is not part of the node id.
strip() { sed 's/@[^@ ]*$//' | sort -u; }
collected=$("$py" -m pytest -q --collect-only "$@" 2>/dev/null | grep "::" | sort -u)

# Not passed: collected and never reported passed (in any run so far), or failed in the last
# run other than by a crash (a test whose call passed and whose teardown failed).
not_passed() {
    local crashed failed
    crashed=$(sed -n "s/^worker '[^']*' crashed while running '\(.*\)'$/\1/p" "$this_run" | strip)
    failed=$(sed -nE 's/^(FAILED|ERROR) //p' "$this_run" | sed 's/ - .*//' | strip)
    mapfile -t rest < <(sort -u <(comm -23 <(printf '%s\n' "$collected") <(strip < "$passed")) \
                                <(comm -23 <(printf '%s\n' "$failed") <(printf '%s\n' "$crashed")) | grep .)
}

run_pytest "${xdist[@]}" "$@"
rc=$?
for again in "two workers" "one process"; do
    [ "$rc" -eq 0 ] && exit 0
    cut_short "$rc" || exit "$rc"
    not_passed
    if [ "${#rest[@]}" -eq 0 ]; then
        echo "run_suite: the run was cut short; every test passed (a crashed one when run again by xdist)"
        exit 0
    fi
    [ "$again" = "two workers" ] && [ "${#rest[@]}" -le 4 ] && again="one process"
    echo "run_suite: the run was cut short (rc $rc); the ${#rest[@]} test(s) that did not pass, again, $again:"
    printf '  %s\n' "${rest[@]}"
    if [ "$again" = "two workers" ]; then
        run_pytest "${xdist[@]}" "${rest[@]}"
        rc=$?
    else
        run_pytest "${rest[@]}"
        exit $?
    fi
done
