#!/usr/bin/env bash
# Runs a command on Mesa 26's lavapipe (the one with cooperative matrices), inside a
# Debian trixie folder set up with debootstrap (shared/DESIGN.md §6), as root.
#
#   tools/mesa26.sh setup            # create or reuse the folder (about a minute, 700 MB)
#   tools/mesa26.sh run CMD [ARGS]   # run CMD in the checkout, inside the folder
#
# The folder is OTDRIVE_TRIXIE (default: /var/tmp/otdrive-trixie). The checkout is
# bind-mounted at the same path inside it, so binaries built here (glibc 2.36) run there
# unchanged, and /proc, /dev and /tmp come along.
set -euo pipefail

root="${OTDRIVE_TRIXIE:-/var/tmp/otdrive-trixie}"
repo="$(cd "$(dirname "$0")/.." && pwd)"

setup() {
    if [[ -f "$root/.otdrive-ready" ]]; then
        return
    fi
    command -v debootstrap >/dev/null || apt-get install -y -qq debootstrap >/dev/null
    debootstrap --variant=minbase trixie "$root" >/dev/null
    echo "deb http://deb.debian.org/debian trixie-backports main" \
        >"$root/etc/apt/sources.list.d/backports.list"
    chroot "$root" apt-get update -qq
    DEBIAN_FRONTEND=noninteractive chroot "$root" apt-get install -y -qq \
        -t trixie-backports mesa-vulkan-drivers libvulkan1 >/dev/null
    DEBIAN_FRONTEND=noninteractive chroot "$root" apt-get install -y -qq python3-numpy >/dev/null
    touch "$root/.otdrive-ready"
}

mount_once() {
    local src="$1" dst="$root$1"
    mkdir -p "$dst"
    # A bind mount left from before its source folder was replaced shows the old one:
    # remount it when it no longer shows the same folder.
    if mountpoint -q "$dst" && [[ "$(stat -c %d:%i "$src")" != "$(stat -c %d:%i "$dst")" ]]; then
        umount -l "$dst"
    fi
    mountpoint -q "$dst" || mount --bind "$src" "$dst"
}

run() {
    setup
    for d in /proc /dev /tmp "$repo" "$(dirname "$repo")/shared"; do
        [[ -d "$d" ]] && mount_once "$d"
    done
    local xdg="/tmp/otdrive-xdg-mesa26"
    mkdir -p "$xdg" && chmod 700 "$xdg"
    # A clean environment: the OTDRIVE_* variables and what the run needs, nothing else.
    local pass=()
    while IFS= read -r v; do pass+=("$v"); done < <(env | grep -E '^(OTDRIVE_|RUST_)' || true)
    # shellcheck disable=SC2016 # $0 and $@ expand inside the chroot's shell
    chroot "$root" /usr/bin/env -i PATH=/usr/bin:/bin HOME=/root \
        WGPU_BACKEND=vulkan XDG_RUNTIME_DIR="$xdg" "${pass[@]}" \
        /bin/sh -c 'cd "$0" && exec "$@"' "$repo" "$@"
}

case "${1:-}" in
setup) setup ;;
run) shift; run "$@" ;;
*) echo "usage: $0 setup | run CMD [ARGS...]" >&2; exit 2 ;;
esac
