#!/usr/bin/env bash
# Installs otdrive's C library for C and C++ programs:
#
#   tools/install.sh [PREFIX]          # default PREFIX: /usr/local
#
# PREFIX/lib: libotdrive.so.0.1.0 with the links libotdrive.so.0 (its soname) and
# libotdrive.so, and libotdrive.a; PREFIX/include: otdrive.h and otdrive.hpp;
# PREFIX/lib/pkgconfig/otdrive.pc, so that `pkg-config --cflags --libs otdrive` gives
# the flags. It builds the library with `cargo build --release --lib` first, unless
# OTDRIVE_LIB_DIR names a folder that holds libotdrive.so and libotdrive.a already.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
prefix="${1:-/usr/local}"
if [[ $# -gt 1 || "$prefix" == -* ]]; then
    echo "usage: tools/install.sh [PREFIX]" >&2
    exit 2
fi
version="$(sed -n 's/^version = "\(.*\)"/\1/p' "$repo/Cargo.toml" | head -n1)"
major="${version%%.*}"
built="${OTDRIVE_LIB_DIR:-}"
if [[ -z "$built" ]]; then
    (cd "$repo" && cargo build --release --lib)
    built="$repo/target/release"
fi
for f in libotdrive.so libotdrive.a; do
    [[ -f "$built/$f" ]] || { echo "error: $built/$f is missing" >&2; exit 1; }
done

mkdir -p "$prefix/lib/pkgconfig" "$prefix/include"
install -m 755 "$built/libotdrive.so" "$prefix/lib/libotdrive.so.$version"
ln -sf "libotdrive.so.$version" "$prefix/lib/libotdrive.so.$major"
ln -sf "libotdrive.so.$major" "$prefix/lib/libotdrive.so"
install -m 644 "$built/libotdrive.a" "$prefix/lib/libotdrive.a"
install -m 644 "$repo/include/otdrive.h" "$repo/include/otdrive.hpp" "$prefix/include/"
# The static library needs what Rust's standard library links against.
cat >"$prefix/lib/pkgconfig/otdrive.pc" <<PC
prefix=$prefix
libdir=\${prefix}/lib
includedir=\${prefix}/include

Name: otdrive
Description: OT-Drive traversable-area segmentation on any GPU (C ABI)
Version: $version
Cflags: -I\${includedir}
Libs: -L\${libdir} -lotdrive
Libs.private: -lpthread -ldl -lm
PC
echo "installed otdrive $version into $prefix"
