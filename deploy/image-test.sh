#!/usr/bin/env bash
# Build the relay image for real and try it: no Docker engine needed (as root).
#
#   1. a local Debian bookworm base made with debootstrap (cached: $QUADLINK_CACHE,
#      default /var/cache/quadlink), imported as localhost/quadlink-base;
#   2. podman build --isolation chroot of ./Dockerfile on that base;
#   3. buildah from + buildah run --isolation chroot: relay --help, the image's
#      HEALTHCHECK present, and deploy/image-smoke.py (forwarding, HELLO, health
#      check up/down, SIGTERM) inside the image, as the image's non-root user.
#
# --format docker keeps HEALTHCHECK (the OCI format has no such field).
# `podman run` does not work in this sandbox (its runtime cannot set resource
# limits), `buildah run` does. Needs: podman buildah debootstrap (.ci/run installs them).
set -euo pipefail
cd "$(dirname "$0")/.."

CACHE=${QUADLINK_CACHE:-/var/cache/quadlink}
BASE_TAR=$CACHE/bookworm-minbase-python3.tar
BASE_IMAGE=localhost/quadlink-base
IMAGE=localhost/quadlink-relay
CERTS=/etc/ssl/certs/ca-certificates.crt
t0=$(date +%s)
say() { echo "image-test: $* (+$(( $(date +%s) - t0 )) s)"; }

for tool in podman buildah debootstrap; do
    command -v "$tool" >/dev/null || { echo "image-test: $tool is missing" >&2; exit 2; }
done
[ "$(id -u)" = 0 ] || { echo "image-test: must run as root" >&2; exit 2; }

if ! podman image exists "$BASE_IMAGE"; then
    if [ ! -s "$BASE_TAR" ]; then
        mkdir -p "$CACHE"
        root=$(mktemp -d "$CACHE/rootfs.XXXXXX")
        say "debootstrap bookworm minbase into $root"
        debootstrap --variant=minbase --include=python3,python3-venv bookworm "$root" \
            >"$CACHE/debootstrap.log" 2>&1 || { tail -20 "$CACHE/debootstrap.log"; exit 1; }
        tar -C "$root" -cf "$BASE_TAR.tmp" .
        mv "$BASE_TAR.tmp" "$BASE_TAR"
        rm -rf "$root"
    fi
    say "importing $BASE_TAR as $BASE_IMAGE"
    podman import "$BASE_TAR" "$BASE_IMAGE" >/dev/null 2>&1
fi

say "podman build"
vol=()
[ -f "$CERTS" ] && vol=(-v "$CERTS:$CERTS:ro")
podman build --format docker --isolation chroot --build-arg BASE="$BASE_IMAGE" "${vol[@]}" \
    -t "$IMAGE" . >"$CACHE/build.log" 2>&1 || { tail -30 "$CACHE/build.log"; exit 1; }

ctr=$(buildah from "$IMAGE")
trap 'buildah rm "$ctr" >/dev/null' EXIT

say "relay --help inside the image"
buildah run --isolation chroot "$ctr" -- relay --help >/dev/null

say "image configuration"
buildah inspect --type container --format '{{.OCIv1.Config.User}}' "$ctr" | grep -qx '10001:20'
if buildah run --isolation chroot "$ctr" -- python3 -c 'import pygame' 2>/dev/null; then
    echo "image-test: pygame must not be in the image" >&2; exit 1
fi
hc=$(buildah inspect --type container --format '{{.Docker.Config.Healthcheck.Test}}' "$ctr")
echo "image-test: HEALTHCHECK $hc"
case "$hc" in *relay.healthcheck*) ;; *) echo "image-test: no HEALTHCHECK" >&2; exit 1 ;; esac

say "forwarding smoke test inside the image"
buildah copy "$ctr" deploy/image-smoke.py /tmp/image-smoke.py >/dev/null
buildah run --isolation chroot "$ctr" -- python3 /tmp/image-smoke.py

podman image prune -f >/dev/null 2>&1 || true  # layers of earlier builds
say "done"
