#!/usr/bin/env bash
# Build the relay image for real and try it: no Docker engine needed (as root).
#
#   1. a local Debian bookworm base made with debootstrap (cached: $QUADLINK_CACHE,
#      default /var/cache/quadlink), imported as localhost/quadlink-base;
#   2. podman build --isolation chroot of ./Dockerfile on that base;
#   3. buildah from + buildah run --isolation chroot: relay --help (and fc-setup's,
#      doctor's), the image's HEALTHCHECK present, and deploy/image-smoke.py (forwarding,
#      HELLO, health check up/down, SIGTERM) inside the image, as the image's non-root user;
#   4. Betaflight: quad-sim --fc betaflight (Betaflight 4.6 SITL and its plant) on the
#      host, and deploy/image-bf-smoke.py inside the image, as its user, against the
#      SITL's MSP port socket://127.0.0.1:5761 (buildah run shares the host's loopback):
#      relay fc-setup, relay doctor, relay --fc betaflight: session, arm, setpoints that
#      reach Betaflight as RC, disarm. Needs the host's .venv (quad-sim) and the SITL build
#      (make betaflight-sitl); without them it is skipped, except under CI (CI set): fails.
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

say "relay --help, relay fc-setup --help, relay doctor --help inside the image"
for cmd in "" fc-setup doctor; do
    # shellcheck disable=SC2086  # $cmd is one word or none
    buildah run --isolation chroot "$ctr" -- relay $cmd --help >/dev/null
done

say "image configuration"
buildah inspect --type container --format '{{.OCIv1.Config.User}}' "$ctr" | grep -qx '10001:20'
# the relay only: no PC extras, no ground station, no simulator, no reflector
absent=$(buildah run --isolation chroot "$ctr" -- python3 -c '
import importlib.util
print(" ".join(m for m in ("pygame", "matplotlib", "groundstation", "onboard", "reflector")
               if importlib.util.find_spec(m) is not None))')
[ -z "$absent" ] || { echo "image-test: must not be in the image: $absent" >&2; exit 1; }
for script in groundstation quad-sim quadlink-reflector; do
    if buildah run --isolation chroot "$ctr" -- sh -c "command -v $script" >/dev/null 2>&1; then
        echo "image-test: $script must not be in the image" >&2; exit 1
    fi
done
hc=$(buildah inspect --type container --format '{{.Docker.Config.Healthcheck.Test}}' "$ctr")
echo "image-test: HEALTHCHECK $hc"
case "$hc" in *relay.healthcheck*) ;; *) echo "image-test: no HEALTHCHECK" >&2; exit 1 ;; esac

say "forwarding smoke test inside the image"
buildah copy "$ctr" deploy/image-smoke.py /tmp/image-smoke.py >/dev/null
buildah run --isolation chroot "$ctr" -- python3 /tmp/image-smoke.py

say "Betaflight: quad-sim --fc betaflight (SITL) on the host"
QUAD_SIM=.venv/bin/quad-sim
SITL=$(make -s betaflight-sitl 2>/dev/null || true)
if [ ! -x "$QUAD_SIM" ] || [ ! -x "$SITL" ]; then
    why="no $QUAD_SIM or no SITL build ($SITL): make .venv/.installed-test betaflight-sitl"
    if [ -n "${CI:-}" ]; then echo "image-test: $why" >&2; exit 1; fi
    say "SKIPPED the Betaflight image test: $why"
else
    simdir=$(mktemp -d)
    "$QUAD_SIM" --fc betaflight --sitl "$SITL" --seed 1 >"$simdir/out" 2>"$simdir/log" &
    sim=$!
    trap 'kill "$sim" 2>/dev/null || true; wait "$sim" 2>/dev/null || true; rm -rf "$simdir"; buildah rm "$ctr" >/dev/null' EXIT
    # quad-sim waits for the machine-wide SITL lock (/tmp/quadlink-sitl.lock), then boots it
    for _ in $(seq 600); do
        grep -q '^ready socket://' "$simdir/out" && break
        kill -0 "$sim" 2>/dev/null || { tail -20 "$simdir/log"; exit 1; }
        sleep 0.5
    done
    grep -q '^ready socket://127.0.0.1:5761' "$simdir/out" || { tail -20 "$simdir/log"; exit 1; }
    say "Betaflight smoke test inside the image"
    buildah copy "$ctr" deploy/image-bf-smoke.py /tmp/image-bf-smoke.py >/dev/null
    buildah run --isolation chroot "$ctr" -- python3 /tmp/image-bf-smoke.py 127.0.0.1:5761
fi

podman image prune -f >/dev/null 2>&1 || true  # layers of earlier builds
say "done"
