#!/usr/bin/env bash
# Make the Debian base image of the wheel route without a registry: debootstrap a minimal
# Debian from the host's configured apt mirror and load it with `docker import`.
#
# Usage: docker/local-base.sh [IMAGE]     (default: $DOLFINX_ST_BASE or dolfinx_st-base:trixie)
# Environment: DEBIAN_SUITE (default trixie: its python3 is 3.13; the project needs >= 3.12),
#              DEBIAN_MIRROR (default: the first Debian URI of the host's /etc/apt).
# An existing image with the same recipe label that starts (`true` under --network none) is
# reused. Needs root, debootstrap and a running Docker engine. Nothing of the host (apt or
# pip configuration, certificates) goes into the image: debootstrap writes its own
# /etc/apt/sources.list naming the mirror.
set -euo pipefail

IMAGE="${1:-${DOLFINX_ST_BASE:-dolfinx_st-base:trixie}}"
SUITE="${DEBIAN_SUITE:-trixie}"
step() { echo "[local-base] $*"; }
die() { echo "[local-base] error: $*" >&2; exit 1; }

host_mirror() {
    local uri
    uri="$(grep -hs -E '^(URIs:|deb )' /etc/apt/sources.list.d/*.sources /etc/apt/sources.list.d/*.list \
        /etc/apt/sources.list 2>/dev/null \
        | grep -oE 'https?://[^ ]*/debian/?( |$)' | head -n1 | tr -d ' ')" || true
    echo "$uri"
}
MIRROR="${DEBIAN_MIRROR:-$(host_mirror)}"
[[ -n "$MIRROR" ]] || die "no Debian mirror in the host's /etc/apt; set DEBIAN_MIRROR=URL"
RECIPE="$(printf '%s\n' "$SUITE" "$MIRROR" minbase | sha256sum | cut -c1-16)"

command -v docker >/dev/null || die "no docker client; apt-get install docker.io"
docker info >/dev/null 2>&1 || die "the Docker engine does not answer (start dockerd)"

if [[ "$(docker image inspect -f '{{index .Config.Labels "org.dolfinx_st.base"}}' "$IMAGE" 2>/dev/null)" == "$RECIPE" ]] \
    && docker run --rm --network none "$IMAGE" true >/dev/null 2>&1; then
    step "reuse $IMAGE (suite $SUITE, mirror $MIRROR)"
    exit 0
fi

command -v debootstrap >/dev/null || die "no debootstrap; apt-get install debootstrap"
[[ "$(id -u)" == 0 ]] || die "debootstrap needs root"
ROOTFS="$(mktemp -d /tmp/dolfinx_st-rootfs.XXXXXX)"
trap 'rm -rf "$ROOTFS"' EXIT
step "debootstrap --variant=minbase $SUITE from $MIRROR (a few minutes)"
debootstrap --variant=minbase "$SUITE" "$ROOTFS" "$MIRROR" >"$ROOTFS.log" 2>&1 \
    || { tail -n 20 "$ROOTFS.log" >&2; die "debootstrap failed (log: $ROOTFS.log)"; }
rm -f "$ROOTFS.log"
rm -rf "$ROOTFS"/var/cache/apt/archives/*.deb "$ROOTFS"/var/lib/apt/lists/*
step "docker import -> $IMAGE"
tar -C "$ROOTFS" -c . | docker import \
    -c "LABEL org.dolfinx_st.base=$RECIPE" \
    -c 'ENV LANG=C.UTF-8' \
    -c 'CMD ["bash"]' - "$IMAGE" >/dev/null
docker run --rm --network none "$IMAGE" true || die "the imported image does not start"
step "done: $IMAGE"
