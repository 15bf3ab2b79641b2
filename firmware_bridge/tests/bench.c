/*
 * bench.c - host benchmark of one board tick: decode a FORCE_COMMAND frame from the serial
 * byte stream, run the tick (encoders, inputs, watchdog, clamp, limits, DAC code) and encode
 * and fetch the TELEMETRY frame. Prints the median over batches, in microseconds per tick.
 */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "ecpfw.h"

#define BATCHES 301
#define PER_BATCH 2000

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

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
    static double per_tick_us[BATCHES];
    uint8_t out[ECP_MAX_WIRE * 4];
    uint8_t p[ECP_LEN_HELLO];
    uint8_t wire[ECP_MAX_WIRE];
    ecp_hello_t hello = {ECP_PROTO_MAJOR, ECP_PROTO_MINOR};
    uint32_t t_us = 0;
    uint16_t raw[2] = {0, 0};
    uint16_t seq = 0;
    size_t n, i, b, sink = 0;
    unsigned long dac_sum = 0;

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
        double t0, t1;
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
        t0 = now_s();
        for (i = 0; i < PER_BATCH; ++i) {
            ecpfw_rx_bytes(&ctx, frames[i], lens[i]);
            t_us += 1000u;
            raw[0] = (uint16_t)(raw[0] + 7u);
            raw[1] = (uint16_t)(raw[1] - 3u);
            ecpfw_tick(&ctx, t_us, raw, 0u);
            sink += ecpfw_tx(&ctx, out, sizeof out);
            dac_sum += ecpfw_dac_code(&ctx);
        }
        t1 = now_s();
        per_tick_us[b] = (t1 - t0) * 1e6 / PER_BATCH;
    }
    if (!ecpfw_amp_enabled(&ctx) || ecpfw_faults(&ctx) != 0u) {
        fprintf(stderr, "bench: the board did not stay enabled (faults 0x%04x)\n", (unsigned)ecpfw_faults(&ctx));
        return 1;
    }
    qsort(per_tick_us, BATCHES, sizeof per_tick_us[0], cmp_double);
    printf("ecpfw bench: board tick (rx 1 FORCE_COMMAND frame + tick + encode TELEMETRY), %d x %d ticks\n", BATCHES, PER_BATCH);
    printf("median %.3f us per tick (min %.3f, p90 %.3f); %lu telemetry bytes out (dac checksum %lu)\n",
           per_tick_us[BATCHES / 2], per_tick_us[0], per_tick_us[(BATCHES * 9) / 10], (unsigned long)sink, dac_sum);
    return 0;
}
