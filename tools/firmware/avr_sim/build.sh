#!/usr/bin/env bash
# Build the simavr harness (hmcs_avr_sim) with the host's gcc against libsimavr (Debian: simavr,
# libsimavr-dev, libelf-dev). Cached like ../build.sh: the last line printed is "harness: <path>".
#
#   tools/firmware/avr_sim/build.sh [--out DIR]
#
# Exit status 3 when gcc, pkg-config or libsimavr is missing, 1 when the build fails.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
fw="$(dirname "$here")"
out="$fw/build"
case "${1:-}" in
    --out) out="${2:?--out needs a folder}" ;;
    --out=*) out="${1#--out=}" ;;
    "") ;;
    *) echo "avr_sim/build.sh: unknown argument '$1'" >&2; exit 2 ;;
esac
for tool in gcc pkg-config; do
    command -v "$tool" >/dev/null 2>&1 || { echo "avr_sim/build.sh: $tool not found" >&2; exit 3; }
done
if ! pkg-config --exists simavr; then
    echo "avr_sim/build.sh: libsimavr not found: install simavr, libsimavr-dev and libelf-dev" >&2
    exit 3
fi
srcs=("$here/hmcs_avr_sim.c" "$here/twi_slave.c" "$fw/chips/hmcs_chips.c")
flags=(-std=gnu11 -O2 -Wall -Wextra -Werror -I"$here" -I"$fw/chips" $(pkg-config --cflags simavr))
libs=($(pkg-config --libs simavr) -lelf)
key="$( { printf '%s\n' "${flags[@]}" "${libs[@]}"; gcc --version | head -1; pkg-config --modversion simavr;
          cat "${srcs[@]}" "$here"/*.h "$fw/chips/hmcs_chips.h" "$0"; } | sha256sum | cut -c1-16 )"
exe="$out/avr_sim-$key/hmcs_avr_sim"
if [ ! -x "$exe" ]; then
    mkdir -p "$out/avr_sim-$key"
    tmp="$(mktemp "$exe.XXXXXX")"
    trap 'rm -f "$tmp"' EXIT
    gcc "${flags[@]}" "${srcs[@]}" -o "$tmp" "${libs[@]}"
    mv -f "$tmp" "$exe"
fi
echo "harness: $exe"
