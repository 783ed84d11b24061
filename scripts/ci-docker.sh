#!/usr/bin/env bash
# The container part of .ci/run: `make docker-test` on a Docker engine of its own.
# - installs docker.io and debootstrap where missing (apt-get, needs root);
# - starts its own dockerd (--bridge=none --iptables=false: no bridge, no address of any
#   range, no firewall rules) on its own socket, data and exec roots, and stops it on exit;
# - keeps the engine's data (the base image, the layer cache) and the wheelhouse in
#   $DOLFINX_ST_DOCKER_STATE (default /var/lib/dolfinx_st-docker) for the next run, which
#   reuses them while their recipe/stamp matches;
# - fails when the engine cannot start, the image cannot be built or a test fails.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

STATE="${DOLFINX_ST_DOCKER_STATE:-/var/lib/dolfinx_st-docker}"
RUNDIR="${DOLFINX_ST_DOCKER_RUN:-/run/dolfinx_st-docker}"
say() { echo "[ci-docker] $*"; }
fail() { echo "[ci-docker] FAILED: $*" >&2; exit 1; }
start=$SECONDS

missing=()
command -v dockerd >/dev/null 2>&1 || missing+=(docker.io)
command -v docker >/dev/null 2>&1 || missing+=(docker.io)
command -v debootstrap >/dev/null 2>&1 || missing+=(debootstrap)
if ((${#missing[@]})); then
    [[ "$(id -u)" == 0 ]] || fail "needs root to install ${missing[*]}"
    say "apt-get install ${missing[*]}"
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}"; } \
        >/tmp/dolfinx_st-apt.log 2>&1 || fail "apt-get install ${missing[*]} failed (log /tmp/dolfinx_st-apt.log)"
fi

mkdir -p "$STATE/engine" "$RUNDIR"
dockerd --bridge=none --iptables=false --data-root "$STATE/engine" --exec-root "$RUNDIR/exec" \
    --pidfile "$RUNDIR/docker.pid" --host "unix://$RUNDIR/docker.sock" \
    >"$STATE/dockerd.log" 2>&1 &
DOCKERD=$!
stop_engine() {
    kill "$DOCKERD" 2>/dev/null || true
    wait "$DOCKERD" 2>/dev/null || true
}
trap stop_engine EXIT
export DOCKER_HOST="unix://$RUNDIR/docker.sock"
for _ in $(seq 60); do
    docker info >/dev/null 2>&1 && break
    kill -0 "$DOCKERD" 2>/dev/null || break
    sleep 1
done
kill -0 "$DOCKERD" 2>/dev/null && docker info >/dev/null 2>&1 \
    || fail "the Docker engine cannot start here (dockerd --bridge=none --iptables=false): $(grep -m1 -iE 'level=(fatal|error)' "$STATE/dockerd.log" | cut -c1-200)"
say "engine $(docker version --format '{{.Server.Version}}') up, data in $STATE"

export DOLFINX_ST_WHEEL_CACHE="$STATE/wheelhouse-cp313"
make docker-test
# untagged images of older runs (the layer cache of the current Dockerfile is kept)
docker image prune -f --filter "until=72h" >/dev/null || true
say "docker part passed in $((SECONDS - start)) s"
