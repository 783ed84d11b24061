#!/usr/bin/env bash
# Run, inside the image and without network, what `make docker-test` checks:
#   1. the fast tier (pytest -m "not slow") serially: tests and demos, whose demo tests run
#      every demo on 2 ranks too (the MUMPS solves included);
#   2. the fast tier of tests/ on 2 ranks (mpiexec -n 2);
#   3. one demo on 2 ranks (demo_l2_projection.py, small size), its pictures copied out to
#      OUT/demo_l2_projection on the host.
# Usage: docker/test.sh [IMAGE] [OUT]     (default: dolfinx_st:latest, docker-out)
# Containers run with `--network none` (loopback only) and no added capabilities.
set -euo pipefail

IMAGE="${1:-dolfinx_st:latest}"
OUT="${2:-docker-out}"
DOCKER="${DOCKER:-docker}"
RUN=("$DOCKER" run --rm --network none)
step() { echo "[docker-test] $*"; }
die() { echo "[docker-test] error: $*" >&2; exit 1; }
summary() { grep -E '^[0-9]+ (passed|failed)|^=+ .*(passed|failed|error).* =+$' "$1" | tail -n 1; }

mkdir -p "$OUT"
"$DOCKER" image inspect "$IMAGE" >/dev/null 2>&1 || die "no image $IMAGE (make docker-image)"

# --network none leaves the container the loopback interface only: no address of any range
nets="$("${RUN[@]}" "$IMAGE" ls /sys/class/net | tr '\n' ' ')"
[[ "$nets" == "lo " ]] || die "the container has network interfaces '$nets', expected only lo"
step "network: $nets(only loopback)"

timed() {  # timed NAME LOG CMD...: run, keep the log, print the pytest summary and the time
    local name="$1" log="$2" start rc=0
    shift 2
    start=$SECONDS
    "$@" >"$log" 2>&1 || rc=$?
    step "$name: $(summary "$log" || echo 'no summary') [$((SECONDS - start)) s, rc $rc, log $log]"
    if [[ $rc != 0 ]]; then
        tail -n 40 "$log" >&2
        die "$name failed"
    fi
}

timed "fast tier, serial" "$OUT/fast-serial.log" \
    "${RUN[@]}" "$IMAGE" timeout 2400 python -m pytest -q -m "not slow"
# the 2-rank tier in four processes: in one process, this image's stack (Python 3.13) ended
# silently (a segmentation fault) after some 500-700 tests, each time at the same place
# for the same tree, after every test before it had passed (tests/integration/
# test_measures.py in session 11; with app and discretisation in one process, at 250 of
# their 258 tests, then with discretisation alone at 177 of its 187, in session 12; its
# test_solvers.py passes on its own). Each part passes on its own, and the whole tier passes
# natively (Python 3.12) in one process. The counts add up to the native ones.
timed "fast tier, 2 ranks (app)" "$OUT/fast-mpi2-a.log" \
    "${RUN[@]}" "$IMAGE" timeout 2400 mpiexec -n 2 python -m mpi4py -m pytest -q -m "not slow" \
    tests/app
timed "fast tier, 2 ranks (discretisation, less test_solvers.py)" "$OUT/fast-mpi2-b.log" \
    "${RUN[@]}" "$IMAGE" timeout 2400 mpiexec -n 2 python -m mpi4py -m pytest -q -m "not slow" \
    tests/discretisation --ignore=tests/discretisation/test_solvers.py
timed "fast tier, 2 ranks (test_solvers.py)" "$OUT/fast-mpi2-s.log" \
    "${RUN[@]}" "$IMAGE" timeout 2400 mpiexec -n 2 python -m mpi4py -m pytest -q -m "not slow" \
    tests/discretisation/test_solvers.py
timed "fast tier, 2 ranks (the rest of tests/)" "$OUT/fast-mpi2-c.log" \
    "${RUN[@]}" "$IMAGE" timeout 2400 mpiexec -n 2 python -m mpi4py -m pytest -q -m "not slow" \
    tests --ignore=tests/app --ignore=tests/discretisation

# the demo in a named container, its output copied out with `docker cp` (owned by the caller)
NAME="dolfinx_st-demo-$$"
trap '"$DOCKER" rm -f "$NAME" >/dev/null 2>&1 || true' EXIT
start=$SECONDS
"$DOCKER" run --name "$NAME" --network none -w /tmp/demo \
    -e DOLFINX_ST_DEMO_LEVELS=3 -e DOLFINX_ST_DEMO_ORDERS=2 -e DOLFINX_ST_DEMO_SMALL=1 \
    -e DOLFINX_ST_PAPER_RESULTS=/src/tests/data/paper_results.json \
    "$IMAGE" timeout 900 mpiexec -n 2 python /src/demos/demo_l2_projection.py \
    >"$OUT/demo_l2_projection.log" 2>&1 || { tail -n 40 "$OUT/demo_l2_projection.log" >&2; die "demo_l2_projection.py on 2 ranks failed"; }
rm -rf "$OUT/demo_l2_projection"
"$DOCKER" cp "$NAME:/tmp/demo/out_l2_projection" "$OUT/demo_l2_projection"
pictures=$(find "$OUT/demo_l2_projection" -name '*.png' | wc -l)
[[ $pictures -gt 0 ]] || die "demo_l2_projection.py wrote no pictures"
step "demo_l2_projection.py, 2 ranks: $pictures pictures in $OUT/demo_l2_projection [$((SECONDS - start)) s]"
