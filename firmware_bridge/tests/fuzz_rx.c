/*
 * fuzz_rx.c - libFuzzer target for everything the board receives.
 *
 * The input is split into records: [op u8][len u8][len bytes]. op selects raw serial bytes, a
 * CRC-valid serial frame of fuzzed type and payload (so that the fuzzer reaches the message
 * handlers), a CAN frame (id from 2 bytes, dlc and data from the rest), a tick (time step,
 * encoder steps and input bits from the bytes), or a payload for every unpacker (the board's and a
 * host's), whose verdicts are checked against the rule of docs/protocol.md section 1.1: 0 only for
 * a payload with the exact length, zero reserved fields and no undefined bit (and then it packs back
 * to the same bytes), ECP_UNPACK_UNDEFINED_BITS only for a board->host payload whose layout is
 * right but which has an undefined bit, -1 otherwise. After every step the safety invariants are
 * checked and a violation aborts (libFuzzer reports it as a crash):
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

static uint16_t u16_at(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }

/* The board->host unpackers: telemetry, fault report, hello reply (serial) and the CAN fault frame. */
static void check_board_unpackers(const uint8_t *rec, size_t len)
{
    uint8_t back[ECP_MAX_PAYLOAD];
    {
        ecp_telemetry_t t;
        int rc = ecp_unpack_telemetry(rec, len, &t);
        int layout = len == ECP_LEN_TELEMETRY && u16_at(rec + 26) == 0u;
        if (rc < 0) {
            if (layout) abort();
        } else {
            int undefined = (t.status & ~ECP_ST_KNOWN_MASK) || (t.faults & ~ECP_FLT_KNOWN_MASK) || (t.inputs & ~ECP_IN_KNOWN_MASK);
            if (!layout || rc != (undefined ? ECP_UNPACK_UNDEFINED_BITS : 0)) abort();
            ecp_pack_telemetry(&t, back);
            if (memcmp(back, rec, len) != 0) abort();
        }
    }
    {
        ecp_fault_t f;
        int rc = ecp_unpack_fault(rec, len, &f);
        if (rc < 0) {
            if (len == ECP_LEN_FAULT) abort();
        } else {
            int undefined = ((f.faults | f.new_faults) & ~ECP_FLT_KNOWN_MASK) || (f.status & ~ECP_ST_KNOWN_MASK);
            if (len != ECP_LEN_FAULT || rc != (undefined ? ECP_UNPACK_UNDEFINED_BITS : 0)) abort();
            ecp_pack_fault(&f, back);
            if (memcmp(back, rec, len) != 0) abort();
        }
    }
    {
        ecp_hello_reply_t r;
        int rc = ecp_unpack_hello_reply(rec, len, &r);
        if (rc < 0) {
            if (len == ECP_LEN_HELLO_REPLY) abort();
        } else {
            if (len != ECP_LEN_HELLO_REPLY || rc != ((r.caps & ~ECP_CAP_KNOWN_MASK) ? ECP_UNPACK_UNDEFINED_BITS : 0)) abort();
            ecp_pack_hello_reply(&r, back);
            if (memcmp(back, rec, len) != 0) abort();
        }
    }
    if (len <= 8u) {
        ecp_can_frame_t f;
        uint16_t faults, fresh;
        uint8_t sample;
        int rc;
        memset(&f, 0, sizeof f);
        f.id = ECP_CAN_ID_FAULT;
        f.dlc = (uint8_t)len;
        memcpy(f.data, rec, len);
        rc = ecp_can_unpack_fault(&f, &faults, &fresh, &sample);
        if (rc < 0) {
            if (len == ECP_CAN_DLC_FAULT) abort();
        } else if (len != ECP_CAN_DLC_FAULT || rc != (((faults | fresh) & ~ECP_FLT_KNOWN_MASK) ? ECP_UNPACK_UNDEFINED_BITS : 0)) {
            abort();
        }
    }
}

/* The host->board unpackers the board runs: never 0 for a payload with an undefined bit or reserved field. */
static void check_host_unpackers(const uint8_t *rec, size_t len)
{
    uint8_t back[ECP_MAX_PAYLOAD];
    ecp_force_command_t m;
    ecp_config_t c;
    if (ecp_unpack_force_command(rec, len, &m) == 0) {
        if (len != ECP_LEN_FORCE_COMMAND || (rec[6] & ~ECP_CMD_ENABLE) || rec[7]) abort();
        ecp_pack_force_command(&m, back);
        if (memcmp(back, rec, len) != 0) abort();
    } else if (len == ECP_LEN_FORCE_COMMAND && !(rec[6] & ~ECP_CMD_ENABLE) && !rec[7]) {
        abort();
    }
    if (ecp_unpack_config(rec, len, &c) == 0) {
        if (len != ECP_LEN_CONFIG || (u16_at(rec + 24) & ~ECP_CFG_TRAVEL_LIMITS)) abort();
        ecp_pack_config(&c, back);
        if (memcmp(back, rec, len) != 0) abort();
    }
    if (len >= 1u && len <= 8u) {
        ecp_can_frame_t f;
        uint8_t page;
        uint32_t value;
        int rc;
        memset(&f, 0, sizeof f);
        f.id = ECP_CAN_ID_CONFIG;
        f.dlc = (uint8_t)len;
        memcpy(f.data, rec, len);
        rc = ecp_can_unpack_config(&f, &page, &value);
        if (rc >= 0 && (len != ECP_CAN_DLC_CONFIG || rec[0] >= ECP_CAN_CFG_PAGES)) abort();
        if (rc == 0 && !ecp_can_config_value_ok(page, value)) abort();
        if (rc == ECP_UNPACK_UNDEFINED_BITS && ecp_can_config_value_ok(page, value)) abort();
        if (rc == 0 && page == ECP_CAN_CFG_ENC_JUMP_MAX && value > 0xFFFFu) abort(); /* the truncation bug */
    }
}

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
        switch (op % 5u) {
        case 4:
            check_board_unpackers(rec, len);
            check_host_unpackers(rec, len);
            break;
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
