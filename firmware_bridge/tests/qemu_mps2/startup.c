/*
 * startup.c - minimal start-up for running the host unit tests on an emulated Cortex-M4
 * (QEMU's mps2-an386 board, `make test-cm4`): vector table with the initial stack pointer and a
 * reset handler that turns the FPU on (the tests are built for hard float) and enters newlib's
 * semihosting start-up (rdimon crt0: .bss, stdio to the host, exit status to QEMU).
 *
 * Not firmware: the real image's start-up is board/stm32f4/startup_stm32f407.c.
 */
#include <stdint.h>

extern uint32_t __stack_top[]; /* mps2_an386.ld */
void _start(void);             /* newlib rdimon crt0 */
void Reset_Handler(void);

void Reset_Handler(void)
{
    *(volatile uint32_t *)0xE000ED88u |= 0xFu << 20; /* SCB->CPACR: CP10, CP11 full access */
    __asm__ volatile("dsb\n\tisb" ::: "memory");
    _start();
}

/* Only SP and reset: a fault locks the emulated core up, which QEMU reports and exits on. */
__attribute__((section(".isr_vector"), used)) static void (*const vectors[2])(void) = {
    (void (*)(void))(uintptr_t)__stack_top,
    Reset_Handler,
};
