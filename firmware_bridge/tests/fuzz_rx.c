/*
 * fuzz_rx.c - libFuzzer target for everything the board receives.
 *
 * The input is split into records: [op u8][len u8][len bytes]. op selects raw serial bytes, a
 * CRC-valid serial frame of fuzzed type and payload (so that the fuzzer reaches the message
 * handlers), a CAN frame (id from 2 bytes, dlc and data from the rest), or a tick (time step,
 * encoder steps and input bits from the bytes). After every step the safety invariants are checked and a
 * violation aborts (libFuzzer reports it as a crash):
 *   - the force output is within +-force_limit, and zero while the amplifier is disabled;
 *   - a disabling fault is never latched while the amplifier is enabled;
 *   - the configuration in force always passes ecpfw_config_check;
 *   - everything the board transmits decodes as a valid frame.
 * Build and run: make fuzz (clang -fsanitize=fuzzer,address,undefined).
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "ecpfw.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

static void check_invariants(ecpfw_ctx_t *c)
{
    int32_t f = ecpfw_force_output_mn(c);
    int32_t lim = ecpfw_config(c)->force_limit_mn;
    uint8_t out[ECPFW_TX_RING];
    size_t n, i;
    ecp_deframer_t d;
    if (f > lim || f < -lim) abort();
    if (!ecpfw_amp_enabled(c) && f != 0) abort();
    if (ecpfw_amp_enabled(c) && (ecpfw_faults(c) & ECP_FLT_DISABLING_MASK)) abort();
    if (ecpfw_config_check(&c->board, ecpfw_config(c)) != 0) abort();
    n = ecpfw_tx(c, out, sizeof out);
    ecp_deframer_reset(&d);
    for (i = 0; i < n; ++i) {
        uint8_t *block;
        size_t len;
        ecp_frame_t fr;
        if (ecp_deframer_push(&d, out[i], &block, &len) == ECP_DEFRAME_BLOCK) {
            if (ecp_frame_decode(block, len, &fr) != ECP_FRAME_OK) abort();
        }
    }
    if (d.len != 0u) abort();
    {
        uint16_t id;
        uint8_t cd[8], dlc;
        int k = 0;
        while (ecpfw_tx_can(c, &id, cd, &dlc)) {
            if (dlc > 8u || ++k > 3) abort(); /* telemetry pair + at most one sporadic frame */
        }
    }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static ecpfw_ctx_t c; /* static: the context is large for a fuzzer stack */
    ecpfw_board_t b;
    uint32_t now = 0;
    uint16_t raw[2] = {0, 0};
    size_t pos = 0;
    ecpfw_board_defaults(&b);
    if (ecpfw_init(&c, &b) != 0) abort();
    /* open sessions so that commands can take effect: fuzzing then reaches the enabled state */
    {
        uint8_t p[ECP_LEN_HELLO], w[ECP_MAX_WIRE];
        ecp_hello_t h = {ECP_PROTO_MAJOR, 0};
        ecp_can_frame_t f;
        ecp_pack_hello(&h, p);
        ecpfw_rx_bytes(&c, w, ecp_frame_encode(ECP_MSG_HELLO, 0, p, sizeof p, w, sizeof w));
        ecp_can_pack_control(ECP_CAN_OP_HELLO, 0, ECP_PROTO_MAJOR, &f);
        ecpfw_rx_can(&c, f.id, f.data, f.dlc);
    }
    while (pos + 2u <= size) {
        uint8_t op = data[pos];
        size_t len = data[pos + 1u];
        const uint8_t *rec = data + pos + 2u;
        if (len > size - pos - 2u) len = size - pos - 2u;
        pos += 2u + len;
        switch (op % 4u) {
        case 0:
            ecpfw_rx_bytes(&c, rec, len);
            break;
        case 3: /* a CRC-valid frame of a fuzzed type and payload: reaches the handlers */
            if (len >= 1u) {
                uint8_t w[ECP_MAX_WIRE];
                size_t n = ecp_frame_encode(rec[0], (uint16_t)pos, rec + 1, len - 1u, w, sizeof w);
                ecpfw_rx_bytes(&c, w, n);
            }
            break;
        case 1:
            if (len >= 2u) {
                uint8_t dlc = (uint8_t)(len - 2u > 8u ? 8u : len - 2u);
                uint16_t id = (uint16_t)(((rec[0] | (rec[1] << 8)) & 0x7FF));
                ecpfw_rx_can(&c, id, rec + 2, dlc);
            }
            break;
        default: {
            uint32_t step = len > 0u ? (uint32_t)rec[0] * 20u : 1000u;
            now += step;
            if (len > 1u) raw[0] = (uint16_t)(raw[0] + (int8_t)rec[1]);
            if (len > 2u) raw[1] = (uint16_t)(raw[1] + (int8_t)rec[2]);
            ecpfw_tick(&c, now, raw, len > 3u ? rec[3] : 0u);
            break;
        }
        }
        check_invariants(&c);
    }
    return 0;
}
