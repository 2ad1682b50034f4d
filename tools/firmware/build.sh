#!/usr/bin/env bash
# Build hmcs_node.ino with the real Arduino AVR core (Debian's arduino-core-avr, avr-gcc, avr-libc),
# following the core's own compile recipe (platform.txt: -Os, -flto, section garbage collection), and
# print flash and RAM use against the chip's limits.
#
#   tools/firmware/build.sh [--board mega|uno] [--out DIR] [-DNAME[=VALUE]]...
#
#   --board mega   ATmega2560 (Arduino Mega 2560): frames on Serial1 (the HC-05), messages on Serial
#   --board uno    ATmega328P (Uno, Nano, Pro Mini): one UART, frames on Serial, no messages
#   -D...          passed to the sketch, e.g. -DHMCS_INT_PIN=2 or -DHMCS_NODE_ID=3
#   --out DIR      build folder (default tools/firmware/build); each configuration gets its own
#                  sub-folder named by a hash of the sources and flags, so an unchanged build is reused
#
# The last line printed is "elf: <path>". Exit status 2 on bad usage, 3 when the toolchain or the core
# is missing, 1 when the build fails or the program does not fit.
set -euo pipefail

here="$(cd "$(dirname "$0")" && pwd)"
board=mega
out="$here/build"
defines=()
while [ $# -gt 0 ]; do
    case "$1" in
        --board) board="${2:?--board needs mega or uno}"; shift 2 ;;
        --board=*) board="${1#--board=}"; shift ;;
        --out) out="${2:?--out needs a folder}"; shift 2 ;;
        --out=*) out="${1#--out=}"; shift ;;
        -D*) defines+=("$1"); shift ;;
        -h|--help) sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "build.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
    esac
done

# Board facts from the core's boards.txt (mega.menu.cpu.atmega2560.*, uno.*).
case "$board" in
    mega) mcu=atmega2560; variant=mega; board_macro=AVR_MEGA2560; flash_max=253952; ram_max=8192 ;;
    uno) mcu=atmega328p; variant=standard; board_macro=AVR_UNO; flash_max=32256; ram_max=2048 ;;
    *) echo "build.sh: unknown board '$board' (mega or uno)" >&2; exit 2 ;;
esac

core_root="${ARDUINO_AVR_CORE:-/usr/share/arduino/hardware/arduino/avr}"
for tool in avr-gcc avr-g++ avr-gcc-ar avr-size; do
    if ! command -v "$tool" >/dev/null 2>&1; then
        echo "build.sh: $tool not found: install gcc-avr and avr-libc (apt-get install gcc-avr avr-libc)" >&2
        exit 3
    fi
done
if [ ! -f "$core_root/cores/arduino/Arduino.h" ] || [ ! -f "$core_root/libraries/Wire/src/Wire.cpp" ]; then
    echo "build.sh: Arduino AVR core not found in $core_root: install arduino-core-avr or set ARDUINO_AVR_CORE" >&2
    exit 3
fi

f_cpu=16000000L
common=(-mmcu="$mcu" -DF_CPU="$f_cpu" -DARDUINO=10807 -DARDUINO_"$board_macro" -DARDUINO_ARCH_AVR)
cflags=(-c -g -Os -std=gnu11 -ffunction-sections -fdata-sections -flto -fno-fat-lto-objects)
cxxflags=(-c -g -Os -std=gnu++11 -fpermissive -fno-exceptions -ffunction-sections -fdata-sections
          -fno-threadsafe-statics -Wno-error=narrowing -flto)
sflags=(-c -g -x assembler-with-cpp -flto)
includes=(-I"$core_root/cores/arduino" -I"$core_root/variants/$variant" -I"$core_root/libraries/Wire/src"
          -I"$core_root/libraries/Wire/src/utility" -I"$here/hmcs_node")
sketch_warn=(-Wall -Wextra -Werror)

# One folder per configuration: hash of every input and every flag.
key="$( { printf '%s\n' "$mcu" "$variant" "${defines[@]+"${defines[@]}"}" "${common[@]}" "${cflags[@]}" "${cxxflags[@]}";
          avr-gcc --version | head -1;
          cat "$here/build.sh" "$here/hmcs_node/hmcs_node.ino" "$here/hmcs_node/hmcs_frame.c" "$here/hmcs_node/hmcs_frame.h";
          find "$core_root/cores/arduino" "$core_root/variants/$variant" "$core_root/libraries/Wire/src" -type f \
              -newer /dev/null -printf '%P %s %T@\n' | sort; } | sha256sum | cut -c1-16 )"
dir="$out/$board-$key"
elf="$dir/hmcs_node.elf"

if [ ! -f "$elf" ]; then
    mkdir -p "$out"
    tmp="$(mktemp -d "$dir.tmp.XXXXXX")" # private to this build: two builds of one configuration may race
    trap 'rm -rf "$tmp"' EXIT
    mkdir -p "$tmp/core"
    # The Arduino core and the Wire library, as the IDE builds them (warnings off, as platform.txt).
    objs=()
    for src in "$core_root"/cores/arduino/*.c "$core_root"/libraries/Wire/src/utility/twi.c; do
        o="$tmp/core/$(basename "$src").o"
        avr-gcc "${cflags[@]}" -w "${common[@]}" "${includes[@]}" "$src" -o "$o"; objs+=("$o")
    done
    # Debian's avr-gcc 5's <float.h> hides DECIMAL_DIG from C++, which the core's WString.cpp uses
    # (the IDE's own avr-gcc 7 shows it): give it the compiler's value.
    for src in "$core_root"/cores/arduino/*.cpp "$core_root"/libraries/Wire/src/Wire.cpp; do
        o="$tmp/core/$(basename "$src").o"
        avr-g++ "${cxxflags[@]}" -w -DDECIMAL_DIG=__DECIMAL_DIG__ "${common[@]}" "${includes[@]}" "$src" -o "$o"
        objs+=("$o")
    done
    for src in "$core_root"/cores/arduino/*.S; do
        o="$tmp/core/$(basename "$src").o"
        avr-gcc "${sflags[@]}" "${common[@]}" "${includes[@]}" "$src" -o "$o"; objs+=("$o")
    done
    avr-gcc-ar rcs "$tmp/core.a" "${objs[@]}"
    # The sketch: the .ino is C++ that already includes Arduino.h and declares before use.
    cp "$here/hmcs_node/hmcs_node.ino" "$tmp/hmcs_node.ino.cpp"
    avr-g++ "${cxxflags[@]}" "${sketch_warn[@]}" "${common[@]}" "${defines[@]+"${defines[@]}"}" "${includes[@]}" \
        "$tmp/hmcs_node.ino.cpp" -o "$tmp/hmcs_node.ino.cpp.o"
    avr-gcc "${cflags[@]}" "${sketch_warn[@]}" "${common[@]}" "${includes[@]}" \
        "$here/hmcs_node/hmcs_frame.c" -o "$tmp/hmcs_frame.c.o"
    avr-gcc -w -Os -g -flto -fuse-linker-plugin -Wl,--gc-sections -mmcu="$mcu" -o "$tmp/hmcs_node.elf" \
        "$tmp/hmcs_node.ino.cpp.o" "$tmp/hmcs_frame.c.o" "$tmp/core.a" -lm
    mv -T "$tmp" "$dir" 2>/dev/null || [ -f "$elf" ] # a concurrent build may have finished first
fi

# Flash = .text + .data (initial values live in flash); RAM = .data + .bss + .noinit (static use only,
# the stack comes on top), as the IDE's recipe.size.regex counts them.
read -r text data bss noinit < <(avr-size -A "$elf" | awk '
    $1==".text"{t=$2} $1==".data"{d=$2} $1==".bss"{b=$2} $1==".noinit"{n=$2}
    END{printf "%d %d %d %d\n", t, d, b, n}')
flash=$((text + data))
ram=$((data + bss + noinit))
printf 'board: %s (%s, %s Hz)%s\n' "$board" "$mcu" "${f_cpu%L}" "${defines[*]+ ${defines[*]}}"
printf 'flash: %d of %d bytes (%d%%)\n' "$flash" "$flash_max" $((100 * flash / flash_max))
printf 'ram: %d of %d bytes (%d%%) static, leaving %d for the stack\n' "$ram" "$ram_max" $((100 * ram / ram_max)) \
    $((ram_max - ram))
if [ "$flash" -gt "$flash_max" ] || [ "$ram" -gt "$ram_max" ]; then
    echo "build.sh: the program does not fit the $mcu" >&2
    exit 1
fi
echo "elf: $elf"
