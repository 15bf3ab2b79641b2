/*
 * bench.c - benchmark of one board tick: decode a FORCE_COMMAND frame from the serial byte
 * stream, run the tick (encoders, inputs, watchdog, clamp, limits, DAC code) and encode and fetch
 * the TELEMETRY frame. Prints the median over batches per tick:
 *
 *  - on the host (`make bench`): microseconds, from CLOCK_MONOTONIC;
 *  - built with ECPFW_BENCH_ICOUNT for QEMU's mps2-an386 Cortex-M4 run with `-icount shift=0`
 *    (`make bench-cm4`): instructions. There every instruction advances virtual time by 1 ns and
 *    SysTick counts the board's 25 MHz clock, so one SysTick count is 40 instructions. This is a
 *    count, not a cycle-accurate timing: the STM32F407 needs about one to two cycles per instruction.
 */
#ifndef ECPFW_BENCH_ICOUNT
#define _POSIX_C_SOURCE 199309L
#endif
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "ecpfw.h"

#define PER_BATCH 2000

#ifdef ECPFW_BENCH_ICOUNT
#define BATCHES 31 /* the count is deterministic: a few batches suffice */
#define UNIT "instructions"
#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#define INSTRUCTIONS_PER_SYSTICK 40.0 /* 1 ns per instruction (icount shift=0), 25 MHz SysTick */

typedef uint32_t stamp_t;

static void stamp_init(void)
{
    SYST_RVR = 0xFFFFFFu;
    SYST_CVR = 0u;
    SYST_CSR = 5u; /* processor clock, counting, no interrupt */
}

static stamp_t stamp(void)
{
    return SYST_CVR;
}

/* a 24-bit down counter: exact while a batch stays below 2^24 counts (671 million instructions) */
static double elapsed(stamp_t t0, stamp_t t1)
{
    return (double)((t0 - t1) & 0xFFFFFFu) * INSTRUCTIONS_PER_SYSTICK;
}
#else
#include <time.h>

#define BATCHES 301
#define UNIT "us"

typedef double stamp_t;

static void stamp_init(void)
{
}

static stamp_t stamp(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

static double elapsed(stamp_t t0, stamp_t t1)
{
    return (t1 - t0) * 1e6;
}
#endif

static int cmp_double(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

int main(void)
{
    static ecpfw_ctx_t ctx;
    ecpfw_board_t board;
    static uint8_t frames[PER_BATCH][ECP_MAX_WIRE];
    static size_t lens[PER_BATCH];
    static double per_tick[BATCHES];
    uint8_t out[ECP_MAX_WIRE * 4];
    uint8_t p[ECP_LEN_HELLO];
    uint8_t wire[ECP_MAX_WIRE];
    ecp_hello_t hello = {ECP_PROTO_MAJOR, ECP_PROTO_MINOR};
    uint32_t t_us = 0;
    uint16_t raw[2] = {0, 0};
    uint16_t seq = 0;
    size_t n, i, b, sink = 0;
    unsigned long dac_sum = 0;

    stamp_init();
    ecpfw_board_defaults(&board);
    if (ecpfw_init(&ctx, &board) != 0) {
        fprintf(stderr, "bench: init failed\n");
        return 1;
    }
    ecp_pack_hello(&hello, p);
    n = ecp_frame_encode(ECP_MSG_HELLO, seq++, p, sizeof p, wire, sizeof wire);
    ecpfw_rx_bytes(&ctx, wire, n);
    while (ecpfw_tx(&ctx, out, sizeof out) > 0u) {
    }

    for (b = 0; b < BATCHES; ++b) {
        stamp_t t0, t1;
        /* prepare the batch's command frames outside the timed region (the host makes them) */
        for (i = 0; i < PER_BATCH; ++i) {
            ecp_force_command_t m;
            uint8_t q[ECP_LEN_FORCE_COMMAND];
            m.force_mn = (int32_t)((i * 37u) % 20001u) - 10000;
            m.answers = (uint16_t)(ctx.sample + i);
            m.flags = ECP_CMD_ENABLE;
            ecp_pack_force_command(&m, q);
            lens[i] = ecp_frame_encode(ECP_MSG_FORCE_COMMAND, ++seq, q, sizeof q, frames[i], ECP_MAX_WIRE);
        }
        t0 = stamp();
        for (i = 0; i < PER_BATCH; ++i) {
            ecpfw_rx_bytes(&ctx, frames[i], lens[i]);
            t_us += 1000u;
            raw[0] = (uint16_t)(raw[0] + 7u);
            raw[1] = (uint16_t)(raw[1] - 3u);
            ecpfw_tick(&ctx, t_us, raw, 0u);
            sink += ecpfw_tx(&ctx, out, sizeof out);
            dac_sum += ecpfw_dac_code(&ctx);
        }
        t1 = stamp();
        per_tick[b] = elapsed(t0, t1) / PER_BATCH;
    }
    if (!ecpfw_amp_enabled(&ctx) || ecpfw_faults(&ctx) != 0u) {
        fprintf(stderr, "bench: the board did not stay enabled (faults 0x%04x)\n", (unsigned)ecpfw_faults(&ctx));
        return 1;
    }
    qsort(per_tick, BATCHES, sizeof per_tick[0], cmp_double);
    printf("ecpfw bench: board tick (rx 1 FORCE_COMMAND frame + tick + encode TELEMETRY), %d x %d ticks\n", BATCHES, PER_BATCH);
    printf("median %.3f " UNIT " per tick (min %.3f, p90 %.3f); %lu telemetry bytes out (dac checksum %lu)\n",
           per_tick[BATCHES / 2], per_tick[0], per_tick[(BATCHES * 9) / 10], (unsigned long)sink, dac_sum);
#ifdef ECPFW_BENCH_ICOUNT
    printf("at 168 MHz and 1 to 2 cycles per instruction: %.1f to %.1f us per tick\n", per_tick[BATCHES / 2] / 168.0,
           2.0 * per_tick[BATCHES / 2] / 168.0);
#endif
    return 0;
}
