#!/usr/bin/env bash
# Build the local Debian bookworm base image (no registry needed): debootstrap --variant=minbase
# into a temporary directory, trimmed like debian:bookworm-slim, then `podman import`.
# Cached: does nothing when the image already exists (FORCE=1 rebuilds).
#   usage: docker/base-image.sh [IMAGE]        (default localhost/thermodepth-base:bookworm)
set -euo pipefail

image=${1:-localhost/thermodepth-base:bookworm}
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}

if [[ "${FORCE:-0}" != 1 ]] && podman image exists "$image"; then
    echo "base image $image: cached"
    exit 0
fi

rootfs=$(mktemp -d /var/tmp/thermodepth-rootfs.XXXXXX)
trap 'rm -rf "$rootfs"' EXIT

debootstrap --variant=minbase bookworm "$rootfs" "$mirror" >"$rootfs.log" 2>&1 || {
    tail -20 "$rootfs.log" >&2
    echo "error: debootstrap failed (mirror $mirror); full log: $rootfs.log" >&2
    exit 1
}
rm -f "$rootfs.log"

# As debian:bookworm-slim does: no docs/man/locales from later apt installs, no apt caches.
cat >"$rootfs/etc/dpkg/dpkg.cfg.d/docker-slim" <<'CFG'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/info/*
path-exclude /usr/share/locale/*
path-include /usr/share/locale/locale.alias
CFG
rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* \
    "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/info/*

tar --numeric-owner -C "$rootfs" -c . | podman import --quiet \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'CMD ["/bin/bash"]' \
    - "$image" >/dev/null
echo "base image $image: built from debootstrap (bookworm minbase, $mirror)"
