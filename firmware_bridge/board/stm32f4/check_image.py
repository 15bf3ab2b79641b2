#!/usr/bin/env python3
"""Check a linked STM32F407 firmware image (`make stm32-check`).

Reads the ELF with the Arm binutils (nm, objcopy, readelf) and the Python standard library only.
Each check prints PASS or FAIL; the exit status is 1 if any check failed.

    check_image.py [--prefix arm-none-eabi-] build/stm32f4/ecp210_fw.elf
"""

import argparse
import os
import re
import struct
import subprocess
import sys
import tempfile

FLASH_BASE, FLASH_SIZE = 0x08000000, 1024 * 1024
RAM_BASE, RAM_SIZE = 0x20000000, 128 * 1024
IRQ_COUNT = 82  # STM32F407: IRQ 0..81 (stm32f407xx.h)
VECTOR_WORDS = 16 + IRQ_COUNT  # initial SP + 15 exceptions + IRQs
RESERVED = {7, 8, 9, 10, 13, 16 + 79}  # zero words of the Cortex-M4 / STM32F407 table
TICK_IRQ, TICK_HANDLER = 54, "TIM6_DAC_IRQHandler"
ALLOCATORS = (
    "malloc",
    "free",
    "calloc",
    "realloc",
    "_sbrk",
    "sbrk",
    "_malloc_r",
    "_free_r",
    "_calloc_r",
    "_realloc_r",
    "_sbrk_r",
)

# readelf -S -W: "[ 1] .isr_vector PROGBITS 08000000 001000 000188 00 A 0 0 4" (flags may be empty)
SECTION_RE = re.compile(
    r"\[\s*\d+\]\s+(\S+)\s+(\S+)\s+([0-9a-f]{8})\s+[0-9a-f]+\s+([0-9a-f]+)"
    r"\s+[0-9a-f]{2}\s+(\S*)\s+\d+\s+\d+\s+\d+\s*$"
)


def tool(prefix, name, *args):
    return subprocess.run([prefix + name, *args], check=True, capture_output=True, text=True).stdout


def symbols(prefix, elf):
    """name -> (address or None if undefined, nm type letter)"""
    table = {}
    for line in tool(prefix, "nm", elf).splitlines():
        parts = line.split()
        if len(parts) == 3:
            table[parts[2]] = (int(parts[0], 16), parts[1])
        elif len(parts) == 2:
            table[parts[1]] = (None, parts[0])
    return table


def sections(prefix, elf):
    """[(name, type, address, size)] of the allocated sections"""
    found = []
    for line in tool(prefix, "readelf", "-S", "-W", elf).splitlines():
        m = SECTION_RE.search(line)
        if m and "A" in m.group(5):
            found.append((m.group(1), m.group(2), int(m.group(3), 16), int(m.group(4), 16)))
    return found


def vector_words(prefix, elf):
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "vectors.bin")
        tool(prefix, "objcopy", "-O", "binary", "--only-section=.isr_vector", elf, out)
        with open(out, "rb") as f:
            raw = f.read()
    n = len(raw) // 4
    return list(struct.unpack(f"<{n}I", raw[: 4 * n]))


def in_flash(addr):
    return FLASH_BASE <= addr < FLASH_BASE + FLASH_SIZE


def in_ram(addr):
    return RAM_BASE <= addr < RAM_BASE + RAM_SIZE


def vector_ok(index, word):
    """reserved slots hold 0, every other one a Thumb (odd) address in flash"""
    if index in RESERVED:
        return word == 0
    return bool(word & 1) and in_flash(word & ~1)


def run_checks(prefix, elf):
    syms = symbols(prefix, elf)
    secs = sections(prefix, elf)
    words = vector_words(prefix, elf)
    results = []

    def check(ok, text):
        results.append(ok)
        print("{}  {}".format("PASS" if ok else "FAIL", text))

    def addr_of(name):
        return syms.get(name, (None, "U"))

    # (a) vector table first in flash, initial SP, reset vector with the Thumb bit
    vec = [s for s in secs if s[0] == ".isr_vector"]
    lowest = min((s[2] for s in secs if in_flash(s[2])), default=None)
    check(
        bool(vec)
        and vec[0][2] == FLASH_BASE
        and lowest == FLASH_BASE
        and len(words) == VECTOR_WORDS,
        f"vector table at 0x{FLASH_BASE:08x}: {VECTOR_WORDS} words (SP + 15 exceptions + "
        f"{IRQ_COUNT} IRQs), found "
        + (f"{len(words)} words at 0x{vec[0][2]:08x}" if vec else "no .isr_vector"),
    )
    sp = words[0] if words else None
    check(
        sp == RAM_BASE + RAM_SIZE,
        "initial SP = end of SRAM 0x{:08x} (got {})".format(
            RAM_BASE + RAM_SIZE, "none" if sp is None else f"0x{sp:08x}"
        ),
    )
    reset, _ = addr_of("Reset_Handler")
    got = words[1] if len(words) > 1 else None
    check(
        reset is not None and got == reset | 1,
        "reset vector = Reset_Handler | 1 (Thumb): %s"
        % (f"0x{got:08x}" if got is not None else "missing"),
    )
    bad = [i for i, w in enumerate(words[1:], start=1) if not vector_ok(i, w)]
    check(
        len(words) == VECTOR_WORDS and not bad,
        f"vector entries: {VECTOR_WORDS - 1 - len(RESERVED)} handlers in flash with the Thumb bit, "
        f"zero at the {len(RESERVED)} reserved slots"
        + ("" if not bad else f"; wrong at word(s) {bad}"),
    )

    # (b) the tick interrupt goes to the port's handler, not to the weak default
    index = 16 + TICK_IRQ
    tick, kind = addr_of(TICK_HANDLER)
    default, _ = addr_of("Default_Handler")
    got = words[index] if len(words) > index else None
    check(
        tick is not None and kind == "T" and tick != default and got == tick | 1,
        f"IRQ {TICK_IRQ} (vector word {index}) = {TICK_HANDLER} from the port "
        f"({f'0x{got:08x}' if got is not None else 'missing'}, nm type {kind}), "
        "not Default_Handler",
    )

    # (c) allocation-free: no allocator or heap hook linked (defined or referenced)
    linked = [name for name in ALLOCATORS if name in syms]
    check(
        not linked,
        f"allocation-free: no {'/'.join(ALLOCATORS[:6])} linked"
        + ("" if not linked else f"; found {linked}"),
    )

    # (d) sizes: flash = everything loaded from flash (incl. the .data image), RAM = .data + .bss
    flash = sum(
        size for _, stype, a, size in secs if stype != "NOBITS" and (in_flash(a) or in_ram(a))
    )
    ram = sum(size for _, _, a, size in secs if in_ram(a))
    stack, _ = addr_of("STACK_RESERVE")
    stack = stack or 0
    check(
        flash <= FLASH_SIZE,
        f"flash: {flash} bytes of {FLASH_SIZE // 1024} KiB ({100.0 * flash / FLASH_SIZE:.1f} %)",
    )
    check(
        ram + stack <= RAM_SIZE,
        f"RAM: {ram} bytes .data + .bss, + {stack} bytes stack reserve, of {RAM_SIZE // 1024} KiB "
        f"({100.0 * (ram + stack) / RAM_SIZE:.1f} %)",
    )
    return results


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("elf")
    parser.add_argument("--prefix", default="arm-none-eabi-", help="binutils prefix")
    args = parser.parse_args(argv)
    print(f"check_image: {args.elf}")
    try:
        results = run_checks(args.prefix, args.elf)
    except (OSError, subprocess.CalledProcessError) as exc:
        print(f"FAIL  cannot read the image: {exc}")
        return 1
    failed = results.count(False)
    print(f"{len(results)} checks, {failed} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
