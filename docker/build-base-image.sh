#!/usr/bin/env bash
# Build a Debian bookworm base image without any registry: debootstrap a minimal root file system and
# `docker import` it. Needed where Docker Hub cannot be reached; elsewhere build with the default
# BASE_IMAGE (debian:bookworm-slim) and skip this.
#
#   docker/build-base-image.sh [IMAGE]      # default vlnav-base:bookworm; no-op when the image exists
#
# Environment: DEBIAN_MIRROR (default http://deb.debian.org/debian), VLNAV_BASE_FORCE=1 to rebuild.
set -euo pipefail

image="${1:-vlnav-base:bookworm}"
mirror="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"

if [[ "${VLNAV_BASE_FORCE:-0}" != 1 ]] && docker image inspect "$image" >/dev/null 2>&1; then
    echo "$image already present"
    exit 0
fi
if ! command -v debootstrap >/dev/null 2>&1; then
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap >&2 \
        || { apt-get update -qq >&2 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap >&2; }
fi

dir="$(mktemp -d /tmp/vlnav-rootfs.XXXXXX)"
trap 'rm -rf "$dir"' EXIT
debootstrap --variant=minbase bookworm "$dir" "$mirror" >&2
# Same sources as the official image, so apt-get inside the Dockerfile behaves the same.
cat > "$dir/etc/apt/sources.list" <<SOURCES
deb $mirror bookworm main
deb $mirror bookworm-updates main
deb http://deb.debian.org/debian-security bookworm-security main
SOURCES
rm -rf "$dir"/var/cache/apt/archives/*.deb "$dir"/var/lib/apt/lists/*
tar -C "$dir" -c . | docker import --change 'CMD ["/bin/bash"]' - "$image" >/dev/null
echo "$image built"
