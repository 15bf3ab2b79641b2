/*
 * stm32f407vg.ld - STM32F407VG (1 MiB flash, 128 KiB SRAM1+SRAM2) for startup_stm32f407.c.
 *
 * Everything lives in the contiguous 128 KiB SRAM at 0x20000000; the 64 KiB CCM RAM at
 * 0x10000000 is left unused because DMA2 cannot reach it (the UART RX ring is a DMA target).
 * No heap: the firmware is allocation-free (check_image.py verifies no allocator is linked).
 * The stack grows down from the end of SRAM; STACK_RESERVE is what .data + .bss must leave.
 */
ENTRY(Reset_Handler)

MEMORY
{
    FLASH (rx)  : ORIGIN = 0x08000000, LENGTH = 1024K
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 128K
}

_estack = ORIGIN(RAM) + LENGTH(RAM);
STACK_RESERVE = 4K;

SECTIONS
{
    .isr_vector :
    {
        KEEP(*(.isr_vector))
    } > FLASH

    .text :
    {
        . = ALIGN(4);
        *(.text .text.*)
    } > FLASH

    .rodata :
    {
        . = ALIGN(4);
        *(.rodata .rodata.*)
        . = ALIGN(4);
    } > FLASH

    /* unwind index of libgcc helpers; keeps the linker from placing it at address 0 */
    .ARM.exidx :
    {
        *(.ARM.exidx* .gnu.linkonce.armexidx.*)
    } > FLASH

    .data :
    {
        . = ALIGN(4);
        _sdata = .;
        *(.data .data.*)
        . = ALIGN(4);
        _edata = .;
    } > RAM AT > FLASH
    _sidata = LOADADDR(.data);

    .bss (NOLOAD) :
    {
        . = ALIGN(4);
        _sbss = .;
        *(.bss .bss.*)
        *(COMMON)
        . = ALIGN(4);
        _ebss = .;
    } > RAM

    ASSERT(_ebss + STACK_RESERVE <= _estack, "RAM overflow: .data + .bss leave less than STACK_RESERVE for the stack")
}
