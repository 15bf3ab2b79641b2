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
ALLOCATORS = ("malloc", "free", "calloc", "realloc", "_sbrk", "sbrk",
              "_malloc_r", "_free_r", "_calloc_r", "_realloc_r", "_sbrk_r")

# readelf -S -W: "[ 1] .isr_vector PROGBITS 08000000 001000 000188 00 A 0 0 4" (flags may be empty)
SECTION_RE = re.compile(r"\[\s*\d+\]\s+(\S+)\s+(\S+)\s+([0-9a-f]{8})\s+[0-9a-f]+\s+([0-9a-f]+)"
                        r"\s+[0-9a-f]{2}\s+(\S*)\s+\d+\s+\d+\s+\d+\s*$")


def tool(prefix, name, *args):
    return subprocess.run([prefix + name, *args], check=True, capture_output=True,
                          text=True).stdout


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
    return list(struct.unpack("<%dI" % n, raw[:4 * n]))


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
        print("%s  %s" % ("PASS" if ok else "FAIL", text))

    def addr_of(name):
        return syms.get(name, (None, "U"))

    # (a) vector table first in flash, initial SP, reset vector with the Thumb bit
    vec = [s for s in secs if s[0] == ".isr_vector"]
    lowest = min((s[2] for s in secs if in_flash(s[2])), default=None)
    check(bool(vec) and vec[0][2] == FLASH_BASE and lowest == FLASH_BASE
          and len(words) == VECTOR_WORDS,
          "vector table at 0x%08x: %d words (SP + 15 exceptions + %d IRQs), found %s"
          % (FLASH_BASE, VECTOR_WORDS, IRQ_COUNT,
             "%d words at 0x%08x" % (len(words), vec[0][2]) if vec else "no .isr_vector"))
    sp = words[0] if words else None
    check(sp == RAM_BASE + RAM_SIZE,
          "initial SP = end of SRAM 0x%08x (got %s)"
          % (RAM_BASE + RAM_SIZE, "none" if sp is None else "0x%08x" % sp))
    reset, _ = addr_of("Reset_Handler")
    got = words[1] if len(words) > 1 else None
    check(reset is not None and got == reset | 1,
          "reset vector = Reset_Handler | 1 (Thumb): %s"
          % ("0x%08x" % got if got is not None else "missing"))
    bad = [i for i, w in enumerate(words[1:], start=1) if not vector_ok(i, w)]
    check(len(words) == VECTOR_WORDS and not bad,
          "vector entries: %d handlers in flash with the Thumb bit, zero at the %d reserved slots%s"
          % (VECTOR_WORDS - 1 - len(RESERVED), len(RESERVED),
             "" if not bad else "; wrong at word(s) %s" % bad))

    # (b) the tick interrupt goes to the port's handler, not to the weak default
    index = 16 + TICK_IRQ
    tick, kind = addr_of(TICK_HANDLER)
    default, _ = addr_of("Default_Handler")
    got = words[index] if len(words) > index else None
    check(tick is not None and kind == "T" and tick != default and got == tick | 1,
          "IRQ %d (vector word %d) = %s from the port (%s, nm type %s), not Default_Handler"
          % (TICK_IRQ, index, TICK_HANDLER, "0x%08x" % got if got is not None else "missing",
             kind))

    # (c) allocation-free: no allocator or heap hook linked (defined or referenced)
    linked = [name for name in ALLOCATORS if name in syms]
    check(not linked, "allocation-free: no %s linked%s"
          % ("/".join(ALLOCATORS[:6]), "" if not linked else "; found %s" % linked))

    # (d) sizes: flash = everything loaded from flash (incl. the .data image), RAM = .data + .bss
    flash = sum(size for _, stype, a, size in secs if stype != "NOBITS"
                and (in_flash(a) or in_ram(a)))
    ram = sum(size for _, _, a, size in secs if in_ram(a))
    stack, _ = addr_of("STACK_RESERVE")
    stack = stack or 0
    check(flash <= FLASH_SIZE, "flash: %d bytes of %d KiB (%.1f %%)"
          % (flash, FLASH_SIZE // 1024, 100.0 * flash / FLASH_SIZE))
    check(ram + stack <= RAM_SIZE, "RAM: %d bytes .data + .bss, + %d bytes stack reserve, of %d KiB"
          " (%.1f %%)" % (ram, stack, RAM_SIZE // 1024, 100.0 * (ram + stack) / RAM_SIZE))
    return results


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("elf")
    parser.add_argument("--prefix", default="arm-none-eabi-", help="binutils prefix")
    args = parser.parse_args(argv)
    print("check_image: %s" % args.elf)
    try:
        results = run_checks(args.prefix, args.elf)
    except (OSError, subprocess.CalledProcessError) as exc:
        print("FAIL  cannot read the image: %s" % exc)
        return 1
    failed = results.count(False)
    print("%d checks, %d failed" % (len(results), failed))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
