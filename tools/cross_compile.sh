#!/usr/bin/env bash
# Cross-compile the C card firmware (firmware_protocol/c: codec and state machine) for a
# Cortex-M4 with arm-none-eabi-gcc, warnings as errors, and print its flash and RAM size.
# Also builds it for the host with the system compiler, warnings as errors.
#
#   tools/cross_compile.sh          # needs arm-none-eabi-gcc (Debian: gcc-arm-none-eabi)
#
# Exit status: 0 built, 1 a compiler error or warning, 2 no cross compiler.
# Environment: ARM_PREFIX (default arm-none-eabi-), HOST_CC (default cc; empty: skip).
set -euo pipefail
cd "$(dirname "$0")/.."

prefix=${ARM_PREFIX:-arm-none-eabi-}
src=firmware_protocol/c
if ! command -v "${prefix}gcc" >/dev/null 2>&1; then
    echo "cross_compile: error: ${prefix}gcc not found (apt-get install gcc-arm-none-eabi)" >&2
    exit 2
fi

out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT

warnings=(-std=c99 -pedantic -Wall -Wextra -Werror -Wconversion -Wsign-conversion -Wshadow
          -Wstrict-prototypes -Wmissing-prototypes)
mcu=(-mcpu=cortex-m4 -mthumb -Os -ffreestanding -ffunction-sections
     -fdata-sections -fstack-usage -fcallgraph-info=su)

echo "== ${prefix}gcc $("${prefix}gcc" -dumpversion): ${mcu[*]} ${warnings[*]}"
for name in hil_protocol hil_card; do
    (cd "$out" && "${prefix}gcc" "${mcu[@]}" "${warnings[@]}" -c "$OLDPWD/$src/$name.c" -o "$name.o") ||
        exit 1
done
# The card's state, as a port allocates it (statically): its RAM.
cat > "$out/instance.c" <<'EOF'
#include "hil_card.h"
hil_card_t hil_card_instance;
hil_deframer_t hil_deframer_instance; /* serial ports only */
EOF
"${prefix}gcc" "${mcu[@]}" "${warnings[@]}" -I "$src" \
    -c "$out/instance.c" -o "$out/instance.o" || exit 1

echo
echo "== code (flash = text + data; the firmware has no static RAM of its own: data = bss = 0)"
"${prefix}size" -t "$out/hil_protocol.o" "$out/hil_card.o" | sed "s|$out/||"
echo
echo "== state (RAM): hil_card_t and hil_deframer_t"
"${prefix}nm" -S --size-sort "$out/instance.o" | while read -r _addr size _type symbol; do
    printf "  %-24s %d bytes\n" "$symbol" "$((16#$size))"
done
echo
echo "== stack: worst case of each entry point (bytes, from the call graph; the HAL"
echo "   functions the card calls through its pointers come on top of this)"
python3 - "$out"/*.ci <<'PY'
import re, sys
size, calls = {}, {}
for path in sys.argv[1:]:
    text = open(path).read()
    for title, label in re.findall(r'node: \{ title: "([^"]+)" label: "([^"]+)"', text):
        m = re.search(r"(\d+) bytes", label)
        name = title.split(":")[-1]
        if m:
            size[name] = int(m.group(1))
    for src, dst in re.findall(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"', text):
        calls.setdefault(src.split(":")[-1], set()).add(dst.split(":")[-1])

def depth(fn, seen=()):
    if fn in seen:
        raise SystemExit(f"recursion through {fn}")
    below = [depth(c, (*seen, fn)) for c in calls.get(fn, ()) if c in size]
    return size[fn] + max(below, default=0)

for entry in ("hil_card_rx", "hil_card_poll", "hil_card_fault", "hil_card_init",
              "hil_deframer_push", "hil_serial_encode"):
    print(f"  {entry:<24} {depth(entry)}")
PY
echo
# GCC may emit memcpy/memset for struct copies even with -ffreestanding.
defined=$("${prefix}nm" --defined-only "$out/hil_protocol.o" "$out/hil_card.o" | awk 'NF == 3 {print $3}')
undefined=$("${prefix}nm" -u "$out/hil_protocol.o" "$out/hil_card.o" | awk 'NF == 2 {print $2}' |
    grep -vxF "$defined" | sort -u | tr '\n' ' ')
echo "== symbols the toolchain's libc must provide: ${undefined:-none}"

host_cc=${HOST_CC-cc}
if [ -n "$host_cc" ] && command -v "$host_cc" >/dev/null 2>&1; then
    echo
    echo "== host: $host_cc ${warnings[*]} -O2"
    for name in hil_protocol hil_card; do
        "$host_cc" "${warnings[@]}" -O2 -c "$src/$name.c" -o "$out/host-$name.o" || exit 1
    done
    echo "  warning-free"
fi

# The STM32F405/F407 board port (firmware_protocol/c/ports/stm32f4, issue #21): its three
# images with the port's Makefile (the same -Werror flags), their flash and RAM, and the
# worst stack of each interrupt handler: the call graph, where a call through the card's
# HAL pointers (__indirect_call) costs the deepest HAL function of that image.
echo
echo "== STM32F4 port: images (flash = text + data, RAM = data + bss; stack on top of RAM)"
make -s -C "$src/ports/stm32f4" OUT="$out/stm32f4" CROSS="$prefix" all || exit 1
"${prefix}size" "$out"/stm32f4/*.elf | sed "s|$out/stm32f4/||"
echo
echo "== STM32F4 port: worst stack of each handler, bytes (call graph + the HAL functions)"
python3 - "$out/stm32f4" <<'PY'
import re, sys
from pathlib import Path
HAL = ("hal_now_us", "plant_latch_encoders", "plant_read_limits", "plant_drive_enable",
       "plant_drive_setpoint", "plant_event", "transport_send")
ENTRIES = ("Reset_Handler", "SysTick_Handler", "USART1_IRQHandler", "CAN1_RX0_IRQHandler",
           "CAN1_SCE_IRQHandler", "HardFault_Handler")
for image in ("pil", "serial", "can"):
    size, calls = {"__indirect_call": 0}, {}
    for path in (Path(sys.argv[1]) / image).glob("*.ci"):
        text = path.read_text()
        for title, label in re.findall(r'node: \{ title: "([^"]+)" label: "([^"]+)"', text):
            m = re.search(r"(\d+) bytes", label)
            if m:
                size[title.split(":")[-1]] = int(m.group(1))
        for a, b in re.findall(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"', text):
            calls.setdefault(a.split(":")[-1], set()).add(b.split(":")[-1])
    calls["__indirect_call"] = {h for h in HAL if h in size}

    def depth(fn, seen=()):
        if fn in seen:
            raise SystemExit(f"recursion through {fn}")
        below = [depth(c, (*seen, fn)) for c in calls.get(fn, ()) if c in size]
        return size[fn] + max(below, default=0)

    print(f"  {image}: " + ", ".join(f"{e} {depth(e)}" for e in ENTRIES if e in size))
PY
