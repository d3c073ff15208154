#!/usr/bin/env bash
# Build the relay image for the Raspberry Pi's architecture on an amd64 machine with no
# Docker engine and no binfmt_misc, and try it under qemu-user, invoked explicitly (as root):
#
#   deploy/image-foreign.sh [arm64|armhf]        (default arm64: Pi 3/4/5 with a 64-bit OS)
#
#   1. a Debian bookworm root of that architecture: `debootstrap --foreign` (downloads and
#      unpacks the required packages, runs nothing), then every downloaded package
#      (python3, python3-venv and their dependencies) unpacked with `dpkg-deb -x`;
#      the users of base-passwd, the relay's user. Cached as a tar in $QUADLINK_CACHE
#      (default /var/cache/quadlink), like the amd64 base;
#   2. the relay: this checkout's wheel and the core dependencies' wheels for that
#      platform (`pip install --platform manylinux2014_<machine> --only-binary=:all:
#      --target`) into the root's /usr/lib/python3/dist-packages, and a `relay` script;
#   3. an image assembled with buildah (`buildah from scratch`, the root as one layer, the
#      amd64 image's configuration: user 10001:20, environment, HEALTHCHECK, entrypoint),
#      committed as localhost/quadlink-relay:<arch>;
#   4. checks on the committed image (buildah mount): every ELF file (native extensions,
#      the interpreter, libraries) is for the image's machine; `relay --version`,
#      `relay doctor` (it imports the Betaflight backend and fc-setup) and
#      deploy/image-smoke.py (the amd64 image's forwarding smoke test) with the image's
#      relay under `qemu-<arch>-static -L ROOT ROOT/usr/bin/python3.11`.
#
# Needs: debootstrap buildah qemu-user-static (.ci/run installs them), python3 >= 3.11
# with pip ($PYTHON; default .venv/bin/python when it exists).
set -euo pipefail
cd "$(dirname "$0")/.."

ARCH=${1:-arm64}
case "$ARCH" in
    arm64) MACHINE=aarch64; QEMU=qemu-aarch64-static; ELF_MACHINE=183 ;;
    armhf) MACHINE=armv7l; QEMU=qemu-arm-static; ELF_MACHINE=40 ;;
    *) echo "image-foreign: architecture $ARCH: arm64 or armhf" >&2; exit 2 ;;
esac
CACHE=${QUADLINK_CACHE:-/var/cache/quadlink}
ROOT_TAR=$CACHE/bookworm-$ARCH-python3.tar
IMAGE=localhost/quadlink-relay:$ARCH
SITE=usr/lib/python3/dist-packages
PY=3.11
# the host's Python for pip and the checks: the project's venv when there is one
PYTHON=${PYTHON:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}
t0=$(date +%s)
say() { echo "image-foreign $ARCH: $* (+$(( $(date +%s) - t0 )) s)"; }

for tool in debootstrap buildah dpkg-deb "$QEMU" "$PYTHON"; do
    command -v "$tool" >/dev/null || { echo "image-foreign: $tool is missing" >&2; exit 2; }
done
[ "$(id -u)" = 0 ] || { echo "image-foreign: must run as root" >&2; exit 2; }

work=$(mktemp -d "${TMPDIR:-/tmp}/quadlink-foreign.XXXXXX")
ctr=""
mnt_ctr=""
cleanup() {
    [ -n "$mnt_ctr" ] && { buildah umount "$mnt_ctr" >/dev/null 2>&1 || true; buildah rm "$mnt_ctr" >/dev/null 2>&1 || true; }
    [ -n "$ctr" ] && { buildah rm "$ctr" >/dev/null 2>&1 || true; }
    rm -rf "$work"
}
trap cleanup EXIT

# ---------------------------------------------------------------- 1. the root (cached)
if [ ! -s "$ROOT_TAR" ]; then
    mkdir -p "$CACHE"
    root=$work/root
    say "debootstrap --foreign --arch=$ARCH bookworm"
    debootstrap --foreign --arch="$ARCH" --variant=minbase --include=python3,python3-venv \
        bookworm "$root" >"$CACHE/debootstrap-$ARCH.log" 2>&1 \
        || { tail -20 "$CACHE/debootstrap-$ARCH.log"; exit 1; }
    say "dpkg-deb -x $(ls "$root"/var/cache/apt/archives/*.deb | wc -l) packages"
    for deb in "$root"/var/cache/apt/archives/*.deb; do
        dpkg-deb -x "$deb" "$root"
    done
    # what the packages' maintainer scripts would have made (none of them ran)
    cp "$root/usr/share/base-passwd/passwd.master" "$root/etc/passwd"
    cp "$root/usr/share/base-passwd/group.master" "$root/etc/group"
    echo "quadlink:x:10001:20:quadlink relay:/var/lib/quadlink-relay:/usr/sbin/nologin" \
        >>"$root/etc/passwd"
    ln -sf "python$PY" "$root/usr/bin/python3"
    mkdir -p "$root/var/lib/quadlink-relay" "$root/etc/quadlink" "$root/tmp"
    chown 10001:20 "$root/var/lib/quadlink-relay"
    chmod 0700 "$root/var/lib/quadlink-relay"
    chmod 1777 "$root/tmp"
    rm -rf "$root/debootstrap" "$root"/var/cache/apt/archives/*.deb \
        "$root/usr/share/doc" "$root/usr/share/man" "$root/usr/share/locale"
    tar -C "$root" -cf "$ROOT_TAR.tmp" .
    mv "$ROOT_TAR.tmp" "$ROOT_TAR"
    rm -rf "$root"
fi

# ---------------------------------------------------------------- 2. the relay's wheels
say "the relay's wheels for manylinux2014_$MACHINE"
# what the Dockerfile copies, and nothing else: the relay's wheel has shared and relay only
mkdir -p "$work/src"
cp -r pyproject.toml README.md shared relay "$work/src/"
find "$work/src" -name __pycache__ -prune -exec rm -rf {} +
"$PYTHON" -m pip wheel --quiet --no-deps --wheel-dir "$work/dist" "$work/src" \
    >"$work/wheel.log" 2>&1 || { tail -20 "$work/wheel.log"; exit 1; }
"$PYTHON" -m pip install --quiet --no-compile --target "$work/layer/$SITE" \
    --platform "manylinux2014_$MACHINE" --python-version "$PY" --implementation cp \
    --abi "cp${PY/./}" --only-binary=:all: "$work"/dist/quadlink-*.whl \
    >"$work/pip.log" 2>&1 || { tail -20 "$work/pip.log"; exit 1; }
rm -rf "$work/layer/$SITE/bin"  # console scripts with the host's interpreter: ours below
mkdir -p "$work/layer/usr/local/bin"
cat >"$work/layer/usr/local/bin/relay" <<EOF
#!/usr/bin/python$PY
import sys
from relay.cli import main
sys.exit(main())
EOF
chmod 0755 "$work/layer/usr/local/bin/relay"

# ---------------------------------------------------------------- 3. the image
say "buildah: $IMAGE"
export BUILDAH_FORMAT=docker  # HEALTHCHECK is a Docker-format field (as in image-test.sh)
ctr=$(buildah from --arch "$ARCH" scratch)
buildah add "$ctr" "$ROOT_TAR" / >/dev/null
buildah copy "$ctr" "$work/layer" / >/dev/null
buildah config --arch "$ARCH" --os linux \
    --env PYTHONDONTWRITEBYTECODE=1 --env PYTHONUNBUFFERED=1 \
    --env PATH=/usr/local/bin:/usr/bin:/bin \
    --env QUADLINK_RELAY_SERIAL=/dev/quadlink-fc \
    --env QUADLINK_RELAY_LISTEN=0.0.0.0:14650 \
    --env QUADLINK_RELAY_KEY=/run/secrets/quadlink-relay.key \
    --env QUADLINK_RELAY_HTTP=127.0.0.1:8650 \
    --user 10001:20 --workingdir /var/lib/quadlink-relay \
    --volume /var/lib/quadlink-relay --port 14650/udp \
    --healthcheck 'CMD ["python3", "-m", "relay.healthcheck"]' \
    --healthcheck-interval 10s --healthcheck-timeout 5s --healthcheck-start-period 10s \
    --healthcheck-retries 3 --stop-signal SIGTERM --entrypoint '["relay"]' --cmd '' \
    --label org.opencontainers.image.title=quadlink-relay "$ctr"
buildah commit --quiet --format docker --rm "$ctr" "$IMAGE" >/dev/null
ctr=""

# ---------------------------------------------------------------- 4. checks
mnt_ctr=$(buildah from "$IMAGE")
mnt=$(buildah mount "$mnt_ctr")
arch=$(buildah inspect --type image --format '{{.OCIv1.Architecture}}' "$IMAGE")
[ "$arch" = "$ARCH" ] || [ "$ARCH/$arch" = "armhf/arm" ] \
    || { echo "image-foreign: image architecture $arch, not $ARCH" >&2; exit 1; }
hc=$(buildah inspect --type image --format '{{.Docker.Config.Healthcheck.Test}}' "$IMAGE")
case "$hc" in *relay.healthcheck*) ;; *) echo "image-foreign: no HEALTHCHECK" >&2; exit 1 ;; esac
buildah inspect --type image --format '{{.OCIv1.Config.User}}' "$IMAGE" | grep -qx '10001:20'
say "ELF machine of every ELF file in the image (native extensions, interpreter, libraries)"
"$PYTHON" deploy/elf-check.py "$ELF_MACHINE" "$mnt"
"$PYTHON" deploy/elf-check.py "$ELF_MACHINE" "$mnt/$SITE" "$mnt/usr/lib/python$PY/lib-dynload"
run=("$QEMU" -L "$mnt" "$mnt/usr/bin/python$PY")
say "relay --version under $QEMU"
"${run[@]}" "$mnt/usr/local/bin/relay" --version
say "relay doctor under $QEMU (imports the Betaflight backend; no controller: exit 1)"
out=$("${run[@]}" "$mnt/usr/local/bin/relay" doctor --fc betaflight --serial /nonexistent \
    --insecure --listen 127.0.0.1:0) && { echo "$out"; echo "image-foreign: doctor passed?" >&2; exit 1; }
grep -q '^FAIL  serial: /nonexistent does not exist' <<<"$out" || { echo "$out"; exit 1; }
say "forwarding smoke test, the image's relay under $QEMU"
QUADLINK_SMOKE_PYTHON="${run[*]}" QUADLINK_SMOKE_TIMEOUT_S=60 PYTHONPATH="$mnt/$SITE" \
    "$PYTHON" deploy/image-smoke.py
say "done"
