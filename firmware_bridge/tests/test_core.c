/*
 * test_core.c - host unit tests of the firmware core: CRC, COBS, frame codec, de-framer,
 * encoder extension, CAN mapping, and the board behaviour (handshake, watchdog, re-enable,
 * clamp, limit switches, travel limits, faults, config), plus a deterministic random-frame
 * stress test. Built with gcc -std=c99 -Wall -Wextra -Werror -pedantic by `make test`.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "cobs.h"
#include "crc.h"
#include "ecp_wire.h"
#include "ecpfw.h"
#include "encoder.h"
#include "harness.h"
#include "proto.h"
#include "proto_can.h"

/* ---- host-side helpers --------------------------------------------------------------- */

typedef struct {
    uint8_t type;
    uint16_t seq;
    uint8_t payload[ECP_MAX_PAYLOAD];
    size_t len;
} frame_t;

#define MAX_FRAMES 64

/* Drain the board's serial TX and decode every frame; returns the count. Fails the test on a
 * frame the host cannot decode. */
static size_t drain(ecpfw_ctx_t *c, frame_t *out, size_t max)
{
    uint8_t buf[ECPFW_TX_RING];
    size_t n = ecpfw_tx(c, buf, sizeof buf);
    size_t i, count = 0;
    ecp_deframer_t d;
    ecp_deframer_reset(&d);
    for (i = 0; i < n; ++i) {
        uint8_t *block;
        size_t len;
        if (ecp_deframer_push(&d, buf[i], &block, &len) == ECP_DEFRAME_BLOCK) {
            ecp_frame_t f;
            CHECK_EQ(ecp_frame_decode(block, len, &f), ECP_FRAME_OK);
            if (count < max) {
                out[count].type = f.type;
                out[count].seq = f.seq;
                out[count].len = f.len;
                memcpy(out[count].payload, f.payload, f.len);
            }
            count++;
        }
    }
    CHECK_EQ(d.len, 0); /* nothing left half-way */
    return count;
}

static size_t drain_discard(ecpfw_ctx_t *c)
{
    frame_t fr[MAX_FRAMES];
    return drain(c, fr, MAX_FRAMES);
}

/* Last frame of a given type in fr[0..n), or NULL. */
static const frame_t *find(const frame_t *fr, size_t n, uint8_t type)
{
    const frame_t *hit = NULL;
    size_t i;
    for (i = 0; i < n; ++i) {
        if (fr[i].type == type) {
            hit = &fr[i];
        }
    }
    return hit;
}

static int send(ecpfw_ctx_t *c, uint8_t type, uint16_t seq, const uint8_t *p, size_t n)
{
    uint8_t wire[ECP_MAX_WIRE];
    size_t len = ecp_frame_encode(type, seq, p, n, wire, sizeof wire);
    CHECK(len > 0u);
    return ecpfw_rx_bytes(c, wire, len);
}

static uint16_t host_seq;

static int send_cmd(ecpfw_ctx_t *c, int32_t force_mn, int enable)
{
    ecp_force_command_t m;
    uint8_t p[ECP_LEN_FORCE_COMMAND];
    m.force_mn = force_mn;
    m.answers = (uint16_t)(c->sample - 1u);
    m.flags = enable ? ECP_CMD_ENABLE : 0u;
    ecp_pack_force_command(&m, p);
    return send(c, ECP_MSG_FORCE_COMMAND, ++host_seq, p, sizeof p);
}

static int send_hello(ecpfw_ctx_t *c, uint8_t major)
{
    ecp_hello_t h;
    uint8_t p[ECP_LEN_HELLO];
    h.proto_major = major;
    h.proto_minor = 0;
    ecp_pack_hello(&h, p);
    return send(c, ECP_MSG_HELLO, ++host_seq, p, sizeof p);
}

static int send_clear(ecpfw_ctx_t *c, uint16_t mask)
{
    ecp_clear_fault_t m;
    uint8_t p[ECP_LEN_CLEAR_FAULT];
    m.mask = mask;
    ecp_pack_clear_fault(&m, p);
    return send(c, ECP_MSG_CLEAR_FAULT, ++host_seq, p, sizeof p);
}

static int send_config(ecpfw_ctx_t *c, const ecp_config_t *cfg)
{
    uint8_t p[ECP_LEN_CONFIG];
    ecp_pack_config(cfg, p);
    return send(c, ECP_MSG_CONFIG, ++host_seq, p, sizeof p);
}

static uint32_t now;
static uint16_t raw[2];

static void tick_in(ecpfw_ctx_t *c, uint32_t inputs)
{
    now += c->board.sample_period_us;
    ecpfw_tick(c, now, raw, inputs);
}

static void tick(ecpfw_ctx_t *c) { tick_in(c, 0u); }

/* A board with defaults, a session open, one tick done and the TX drained. */
static void setup(ecpfw_ctx_t *c)
{
    ecpfw_board_t b;
    ecpfw_board_defaults(&b);
    CHECK_EQ(ecpfw_init(c, &b), 0);
    now = 1000000u;
    raw[0] = raw[1] = 0;
    host_seq = 100;
    CHECK_EQ(send_hello(c, ECP_PROTO_MAJOR), 1);
    tick(c);
    drain_discard(c);
}

/* The telemetry of the last tick. */
static ecp_telemetry_t last_telemetry(ecpfw_ctx_t *c)
{
    frame_t fr[MAX_FRAMES];
    size_t n = drain(c, fr, MAX_FRAMES);
    const frame_t *t = find(fr, n, ECP_MSG_TELEMETRY);
    ecp_telemetry_t m;
    memset(&m, 0, sizeof m);
    CHECK(t != NULL);
    if (t != NULL) {
        CHECK_EQ(ecp_unpack_telemetry(t->payload, t->len, &m), 0);
    }
    return m;
}

static uint32_t rng_state = 0x12345678u;
static uint32_t rnd(void) /* xorshift32, deterministic */
{
    uint32_t x = rng_state;
    x ^= x << 13;
    x ^= x >> 17;
    x ^= x << 5;
    rng_state = x;
    return x;
}

/* ---- CRC ----------------------------------------------------------------------------- */

TEST(crc_check_value)
{
    const uint8_t check[] = "123456789";
    uint32_t inc;
    CHECK_EQ(ecp_crc32c(check, 9), ECP_CRC32C_CHECK);
    CHECK_EQ(ecp_crc32c(check, 9), 0xE3069283u);
    CHECK_EQ(ecp_crc32c(NULL, 0), 0u);
    inc = ecp_crc32c_update(ECP_CRC32C_INIT, check, 4);
    inc = ecp_crc32c_update(inc, check + 4, 5) ^ 0xFFFFFFFFu;
    CHECK_EQ(inc, 0xE3069283u);
    {
        /* RFC 3720 B.4 test vectors: 32 bytes of zeros and of 0xFF */
        uint8_t z[32];
        memset(z, 0, sizeof z);
        CHECK_EQ(ecp_crc32c(z, 32), 0x8A9136AAu);
        memset(z, 0xFF, sizeof z);
        CHECK_EQ(ecp_crc32c(z, 32), 0x62A8AB43u);
    }
}

/* ---- COBS ---------------------------------------------------------------------------- */

static int cobs_roundtrip(const uint8_t *src, size_t n)
{
    uint8_t enc[700], dec[700];
    size_t e = ecp_cobs_encode(src, n, enc, sizeof enc);
    size_t d = 0;
    size_t i;
    if (e == 0u || e > ECP_COBS_MAX_ENCODED(n)) {
        return 0;
    }
    for (i = 0; i < e; ++i) {
        if (enc[i] == 0u) {
            return 0;
        }
    }
    if (ecp_cobs_decode(enc, e, dec, sizeof dec, &d) != ECP_COBS_OK || d != n) {
        return 0;
    }
    return n == 0u || memcmp(src, dec, n) == 0;
}

TEST(cobs_vectors)
{
    uint8_t out[300];
    uint8_t in[300];
    size_t n, i;
    /* empty input -> a single code byte */
    CHECK_EQ(ecp_cobs_encode(NULL, 0, out, sizeof out), 1);
    CHECK_EQ(out[0], 0x01);
    /* one zero -> 01 01 */
    in[0] = 0;
    CHECK_EQ(ecp_cobs_encode(in, 1, out, sizeof out), 2);
    CHECK(out[0] == 1 && out[1] == 1);
    /* 11 22 00 33 -> 03 11 22 02 33 */
    in[0] = 0x11; in[1] = 0x22; in[2] = 0x00; in[3] = 0x33;
    n = ecp_cobs_encode(in, 4, out, sizeof out);
    CHECK_EQ(n, 5);
    CHECK(out[0] == 3 && out[1] == 0x11 && out[2] == 0x22 && out[3] == 2 && out[4] == 0x33);
    /* 254 non-zero bytes -> FF + 254 bytes, no trailing code */
    for (i = 0; i < 254; ++i) in[i] = (uint8_t)(i + 1);
    n = ecp_cobs_encode(in, 254, out, sizeof out);
    CHECK_EQ(n, 255);
    CHECK_EQ(out[0], 0xFF);
    CHECK(memcmp(out + 1, in, 254) == 0);
    /* 255 non-zero bytes -> FF + 254, 02 + 1 */
    in[254] = 0xFF;
    n = ecp_cobs_encode(in, 255, out, sizeof out);
    CHECK_EQ(n, 257);
    CHECK(out[0] == 0xFF && out[255] == 0x02 && out[256] == 0xFF);
    /* 00 followed by 254 non-zero bytes -> 01 FF ... */
    in[0] = 0;
    for (i = 1; i < 255; ++i) in[i] = (uint8_t)i;
    n = ecp_cobs_encode(in, 255, out, sizeof out);
    CHECK_EQ(n, 256);
    CHECK(out[0] == 0x01 && out[1] == 0xFF);
    /* decoder accepts a redundant trailing 01 after a full run */
    {
        uint8_t e[256], d[300];
        size_t dl = 0;
        e[0] = 0xFF;
        for (i = 1; i < 255; ++i) e[i] = (uint8_t)i;
        e[255] = 0x01;
        CHECK_EQ(ecp_cobs_decode(e, 256, d, sizeof d, &dl), ECP_COBS_OK);
        CHECK_EQ(dl, 254);
    }
}

TEST(cobs_roundtrips)
{
    uint8_t in[600];
    size_t n, i;
    /* all-zero, all-nonzero and random inputs across the 254/255 block boundaries */
    for (n = 0; n <= 600; ++n) {
        memset(in, 0, n);
        CHECK(cobs_roundtrip(in, n));
        memset(in, 0xA5, n);
        CHECK(cobs_roundtrip(in, n));
        for (i = 0; i < n; ++i) in[i] = (uint8_t)(rnd() % 4u == 0u ? 0u : rnd());
        CHECK(cobs_roundtrip(in, n));
    }
}

TEST(cobs_errors)
{
    uint8_t d[16];
    size_t dl = 0;
    const uint8_t zero_inside[] = {0x03, 0x11, 0x00};
    const uint8_t truncated[] = {0x05, 0x11, 0x22};
    const uint8_t ok[] = {0x03, 0x11, 0x22, 0x02, 0x33};
    uint8_t out[4];
    CHECK_EQ(ecp_cobs_decode(zero_inside, 3, d, sizeof d, &dl), ECP_COBS_ERR_ZERO);
    CHECK_EQ(ecp_cobs_decode(truncated, 3, d, sizeof d, &dl), ECP_COBS_ERR_TRUNCATED);
    CHECK_EQ(ecp_cobs_decode(ok, 0, d, sizeof d, &dl), ECP_COBS_ERR_EMPTY);
    CHECK_EQ(ecp_cobs_decode(ok, 5, d, 3, &dl), ECP_COBS_ERR_OVERFLOW);
    CHECK_EQ(ecp_cobs_decode(ok, 5, d, 4, &dl), ECP_COBS_OK);
    CHECK_EQ(dl, 4);
    /* encoder refuses a too small buffer instead of overrunning it */
    CHECK_EQ(ecp_cobs_encode(ok, 5, out, 4), 0);
    CHECK_EQ(ecp_cobs_encode(ok, 5, out, 0), 0);
    /* in-place decoding */
    {
        uint8_t b[5];
        memcpy(b, ok, 5);
        CHECK_EQ(ecp_cobs_decode(b, 5, b, 5, &dl), ECP_COBS_OK);
        CHECK(dl == 4 && b[0] == 0x11 && b[1] == 0x22 && b[2] == 0 && b[3] == 0x33);
    }
}

/* ---- frame codec --------------------------------------------------------------------- */

static int frame_roundtrip(uint8_t type, uint16_t seq, const uint8_t *p, size_t n)
{
    uint8_t wire[ECP_MAX_WIRE];
    size_t len = ecp_frame_encode(type, seq, p, n, wire, sizeof wire);
    ecp_frame_t f;
    size_t i;
    if (len < 2u || wire[len - 1u] != 0u) {
        return 0;
    }
    for (i = 0; i + 1u < len; ++i) {
        if (wire[i] == 0u) {
            return 0;
        }
    }
    if (ecp_frame_decode(wire, len - 1u, &f) != ECP_FRAME_OK) {
        return 0;
    }
    return f.type == type && f.seq == seq && f.len == n && (n == 0u || memcmp(f.payload, p, n) == 0);
}

TEST(codec_roundtrip_all_messages)
{
    uint8_t p[ECP_MAX_PAYLOAD];
    size_t n;
    {
        ecp_hello_t a = {1, 7}, b;
        n = ecp_pack_hello(&a, p);
        CHECK(frame_roundtrip(ECP_MSG_HELLO, 1, p, n));
        CHECK_EQ(ecp_unpack_hello(p, n, &b), 0);
        CHECK(b.proto_major == 1 && b.proto_minor == 7);
    }
    {
        ecp_force_command_t a, b;
        a.force_mn = -123456;
        a.answers = 0xBEEF;
        a.flags = ECP_CMD_ENABLE;
        n = ecp_pack_force_command(&a, p);
        CHECK_EQ(n, ECP_LEN_FORCE_COMMAND);
        CHECK(frame_roundtrip(ECP_MSG_FORCE_COMMAND, 0xFFFF, p, n));
        CHECK_EQ(ecp_unpack_force_command(p, n, &b), 0);
        CHECK(b.force_mn == -123456 && b.answers == 0xBEEF && b.flags == ECP_CMD_ENABLE);
        a.force_mn = INT32_MIN;
        ecp_pack_force_command(&a, p);
        CHECK_EQ(ecp_unpack_force_command(p, n, &b), 0);
        CHECK_EQ(b.force_mn, INT32_MIN);
        p[6] = 0x02; /* undefined flag */
        CHECK_EQ(ecp_unpack_force_command(p, n, &b), -1);
        CHECK_EQ(ecp_unpack_force_command(p, n - 1u, &b), -1);
    }
    {
        ecp_config_t a, b;
        a.watchdog_us = 50000;
        a.force_limit_mn = 5000;
        a.travel_min[0] = -1;
        a.travel_max[0] = 2;
        a.travel_min[1] = -300000;
        a.travel_max[1] = 400000;
        a.flags = ECP_CFG_TRAVEL_LIMITS;
        a.enc_jump_max = 999;
        n = ecp_pack_config(&a, p);
        CHECK(frame_roundtrip(ECP_MSG_CONFIG, 2, p, n));
        CHECK_EQ(ecp_unpack_config(p, n, &b), 0);
        CHECK(memcmp(&a, &b, sizeof a) == 0 || (a.watchdog_us == b.watchdog_us && a.travel_max[1] == b.travel_max[1] && a.enc_jump_max == b.enc_jump_max));
    }
    {
        ecp_hello_reply_t a, b;
        memset(&a, 0, sizeof a);
        a.proto_major = 1;
        a.fw_minor = 2;
        a.dac_bits = 12;
        a.caps = 0x1F;
        a.sample_period_us = 884;
        a.counts_per_m[0] = 226600.0f;
        a.counts_per_m[1] = 226666.5f;
        a.force_limit_max_mn = 15000;
        a.watchdog_us = 20000;
        n = ecp_pack_hello_reply(&a, p);
        CHECK_EQ(n, ECP_LEN_HELLO_REPLY);
        CHECK(frame_roundtrip(ECP_MSG_HELLO_REPLY, 3, p, n));
        CHECK_EQ(ecp_unpack_hello_reply(p, n, &b), 0);
        CHECK(b.counts_per_m[1] == 226666.5f && b.sample_period_us == 884 && b.caps == 0x1F);
        a.caps = 0x3F; /* bit 5 is not defined */
        ecp_pack_hello_reply(&a, p);
        CHECK_EQ(ecp_unpack_hello_reply(p, n, &b), ECP_UNPACK_UNDEFINED_BITS);
        CHECK_EQ(b.caps, 0x3F);
    }
    {
        ecp_telemetry_t a, b;
        a.time_us = 0xFFFFFFF0u;
        a.enc[0] = -2000000000;
        a.enc[1] = 2000000000;
        a.force_mn = -9999;
        a.status = 0x1FF;
        a.faults = 0x101;
        a.cmd_seq = 65535;
        a.cmd_lag = 1;
        a.inputs = 0x3F;
        a.rx_bad = 7;
        n = ecp_pack_telemetry(&a, p);
        CHECK(frame_roundtrip(ECP_MSG_TELEMETRY, 4, p, n));
        CHECK_EQ(ecp_unpack_telemetry(p, n, &b), 0);
        CHECK(b.time_us == a.time_us && b.enc[0] == a.enc[0] && b.enc[1] == a.enc[1] && b.force_mn == a.force_mn);
        CHECK(b.status == a.status && b.faults == a.faults && b.cmd_seq == a.cmd_seq && b.cmd_lag == 1 && b.inputs == 0x3F && b.rx_bad == 7);
        /* an undefined bit in status, faults or inputs: decoded, flagged for the receiver to fail closed */
        a.status = 0x1FF | (1u << 10);
        ecp_pack_telemetry(&a, p);
        CHECK_EQ(ecp_unpack_telemetry(p, n, &b), ECP_UNPACK_UNDEFINED_BITS);
        CHECK_EQ(b.status, a.status);
        a.status = 0x3FF;
        a.faults = 0x1000;
        ecp_pack_telemetry(&a, p);
        CHECK_EQ(ecp_unpack_telemetry(p, n, &b), ECP_UNPACK_UNDEFINED_BITS);
        CHECK_EQ(b.faults, 0x1000);
        a.faults = 0x1FF;
        a.inputs = 0x40;
        ecp_pack_telemetry(&a, p);
        CHECK_EQ(ecp_unpack_telemetry(p, n, &b), ECP_UNPACK_UNDEFINED_BITS);
        a.inputs = 0x3F;
        ecp_pack_telemetry(&a, p);
        CHECK_EQ(ecp_unpack_telemetry(p, n, &b), 0);
        p[26] = 1; /* the reserved u16: a layout error */
        CHECK_EQ(ecp_unpack_telemetry(p, n, &b), -1);
    }
    {
        ecp_fault_t a = {123, 3, 1, 0x80, 9}, b;
        n = ecp_pack_fault(&a, p);
        CHECK(frame_roundtrip(ECP_MSG_FAULT, 5, p, n));
        CHECK_EQ(ecp_unpack_fault(p, n, &b), 0);
        CHECK(b.time_us == 123 && b.faults == 3 && b.new_faults == 1 && b.status == 0x80 && b.sample == 9);
        a.new_faults = 0x1000;
        ecp_pack_fault(&a, p);
        CHECK_EQ(ecp_unpack_fault(p, n, &b), ECP_UNPACK_UNDEFINED_BITS);
        a.new_faults = 1;
        a.status = 0x400;
        ecp_pack_fault(&a, p);
        CHECK_EQ(ecp_unpack_fault(p, n, &b), ECP_UNPACK_UNDEFINED_BITS);
    }
    {
        ecp_ack_t a = {ECP_MSG_CONFIG, ECP_NACK_BUSY, 77}, b;
        n = ecp_pack_ack(&a, p);
        CHECK(frame_roundtrip(ECP_MSG_NACK, 6, p, n));
        CHECK_EQ(ecp_unpack_ack(p, n, &b), 0);
        CHECK(b.type == ECP_MSG_CONFIG && b.code == ECP_NACK_BUSY && b.seq == 77);
    }
    {
        ecp_clear_fault_t a = {0xFFFF}, b;
        ecp_zero_t z = {3}, y;
        n = ecp_pack_clear_fault(&a, p);
        CHECK_EQ(ecp_unpack_clear_fault(p, n, &b), 0);
        CHECK_EQ(b.mask, 0xFFFF);
        n = ecp_pack_zero(&z, p);
        CHECK_EQ(ecp_unpack_zero(p, n, &y), 0);
        CHECK_EQ(y.mask, 3);
        p[0] = 4;
        CHECK_EQ(ecp_unpack_zero(p, n, &y), -1);
    }
    CHECK(frame_roundtrip(ECP_MSG_ESTOP, 7, NULL, 0));
    /* the longest frame fits in ECP_MAX_WIRE */
    {
        uint8_t big[ECP_MAX_PAYLOAD], wire[ECP_MAX_WIRE];
        memset(big, 0x5A, sizeof big);
        CHECK(ecp_frame_encode(0x7F, 1, big, sizeof big, wire, sizeof wire) > 0u);
        CHECK_EQ(ecp_frame_encode(0x7F, 1, big, sizeof big + 1u, wire, sizeof wire), 0);
        CHECK_EQ(ecp_frame_encode(0x7F, 1, big, sizeof big, wire, 10), 0);
    }
}

TEST(codec_rejects_corruption)
{
    uint8_t p[ECP_LEN_FORCE_COMMAND], wire[ECP_MAX_WIRE], work[ECP_MAX_WIRE];
    ecp_force_command_t m = {2500, 10, ECP_CMD_ENABLE};
    size_t len, bit, i, k;
    ecp_frame_t f;
    ecp_pack_force_command(&m, p);
    len = ecp_frame_encode(ECP_MSG_FORCE_COMMAND, 42, p, sizeof p, wire, sizeof wire);
    /* every single-bit flip of the encoded block is rejected */
    for (bit = 0; bit < (len - 1u) * 8u; ++bit) {
        memcpy(work, wire, len);
        work[bit / 8u] ^= (uint8_t)(1u << (bit % 8u));
        CHECK(ecp_frame_decode(work, len - 1u, &f) != ECP_FRAME_OK);
    }
    /* every truncation is rejected */
    for (k = 1; k < len - 1u; ++k) {
        memcpy(work, wire, len);
        CHECK(ecp_frame_decode(work, k, &f) != ECP_FRAME_OK);
    }
    /* every two-byte burst replacement is rejected */
    for (i = 0; i + 2u < len; ++i) {
        for (k = 0; k < 64u; ++k) {
            memcpy(work, wire, len);
            work[i] = (uint8_t)(rnd() | 1u);
            work[i + 1u] = (uint8_t)(rnd() | 1u);
            if (memcmp(work, wire, len) != 0) {
                CHECK(ecp_frame_decode(work, len - 1u, &f) != ECP_FRAME_OK);
            }
        }
    }
    /* reserved header byte, unknown type, wrong length: CRC-valid but rejected with a reason */
    {
        uint8_t raw[ECP_MAX_RAW], enc[ECP_MAX_ENCODED];
        size_t e;
        uint32_t crc;
        raw[0] = ECP_MSG_FORCE_COMMAND;
        raw[1] = 1; /* reserved */
        raw[2] = 1;
        raw[3] = 0;
        memcpy(raw + 4, p, sizeof p);
        crc = ecp_crc32c(raw, 12);
        ecp_put_u32(raw + 12, crc);
        e = ecp_cobs_encode(raw, 16, enc, sizeof enc);
        CHECK_EQ(ecp_frame_decode(enc, e, &f), ECP_FRAME_ERR_HEADER);
    }
    len = ecp_frame_encode(0x42, 9, p, sizeof p, wire, sizeof wire);
    CHECK_EQ(ecp_frame_decode(wire, len - 1u, &f), ECP_FRAME_ERR_TYPE);
    CHECK(f.type == 0x42 && f.seq == 9);
    len = ecp_frame_encode(ECP_MSG_FORCE_COMMAND, 9, p, sizeof p - 1u, wire, sizeof wire);
    CHECK_EQ(ecp_frame_decode(wire, len - 1u, &f), ECP_FRAME_ERR_LENGTH);
    {
        uint8_t tiny[3] = {0x03, 0x01, 0x02};
        CHECK_EQ(ecp_frame_decode(tiny, 3, &f), ECP_FRAME_ERR_SHORT);
    }
    {
        uint8_t huge[ECP_MAX_ENCODED + 5];
        memset(huge, 0x11, sizeof huge);
        CHECK_EQ(ecp_frame_decode(huge, sizeof huge, &f), ECP_FRAME_ERR_OVERSIZE);
    }
}

TEST(deframer_resync)
{
    ecp_deframer_t d;
    uint8_t wire[ECP_MAX_WIRE];
    uint8_t stream[400];
    size_t n = 0, len, i, blocks = 0, oversize = 0, empty = 0, good = 0;
    ecp_hello_t h = {1, 0};
    uint8_t p[ECP_LEN_HELLO];
    ecp_pack_hello(&h, p);
    len = ecp_frame_encode(ECP_MSG_HELLO, 1, p, sizeof p, wire, sizeof wire);
    /* garbage, an oversize run, empty frames, then a good frame, then half a frame + good */
    for (i = 0; i < 10; ++i) stream[n++] = (uint8_t)(0x31 + i);
    stream[n++] = 0;
    for (i = 0; i < 100; ++i) stream[n++] = 0x55;
    stream[n++] = 0;
    stream[n++] = 0;
    stream[n++] = 0;
    memcpy(stream + n, wire, len);
    n += len;
    memcpy(stream + n, wire, len / 2u);
    n += len / 2u;
    stream[n++] = 0;
    memcpy(stream + n, wire, len);
    n += len;
    ecp_deframer_reset(&d);
    for (i = 0; i < n; ++i) {
        uint8_t *block;
        size_t bl;
        ecp_frame_t f;
        switch (ecp_deframer_push(&d, stream[i], &block, &bl)) {
        case ECP_DEFRAME_BLOCK:
            blocks++;
            if (ecp_frame_decode(block, bl, &f) == ECP_FRAME_OK) good++;
            break;
        case ECP_DEFRAME_OVERSIZE: oversize++; break;
        case ECP_DEFRAME_EMPTY: empty++; break;
        case ECP_DEFRAME_MORE: break;
        }
    }
    CHECK_EQ(good, 2);
    CHECK_EQ(oversize, 1);
    CHECK_EQ(empty, 2);
    CHECK_EQ(blocks, 4); /* garbage, good, half, good */
}

/* ---- encoder ------------------------------------------------------------------------- */

TEST(encoder_wraparound)
{
    ecp_encoder_t e;
    uint16_t r = 0xFFF0u;
    int i;
    CHECK_EQ(ecp_wrap_delta16(0xFFFF, 0x0000), 1);
    CHECK_EQ(ecp_wrap_delta16(0x0000, 0xFFFF), -1);
    CHECK_EQ(ecp_wrap_delta16(0x7FF0, 0x8010), 32);
    CHECK_EQ(ecp_wrap_delta16(0, 0x7FFF), 32767);
    CHECK_EQ(ecp_wrap_delta16(0, 0x8000), -32768);
    ecp_encoder_init(&e);
    CHECK_EQ(ecp_encoder_update(&e, r), 0); /* priming */
    CHECK_EQ(e.count, 0);
    /* forward through 0xFFFF -> 0 many times: 5 revolutions of the 16-bit counter */
    for (i = 0; i < 5 * 65536 / 1000; ++i) {
        r = (uint16_t)(r + 1000u);
        CHECK_EQ(ecp_encoder_update(&e, r), 1000);
    }
    CHECK_EQ(e.count, (5 * 65536 / 1000) * 1000);
    /* and back past the start into negative counts */
    for (i = 0; i < 2 * (5 * 65536 / 1000); ++i) {
        r = (uint16_t)(r - 1000u);
        ecp_encoder_update(&e, r);
    }
    CHECK_EQ(e.count, -(5 * 65536 / 1000) * 1000);
    ecp_encoder_zero(&e);
    CHECK_EQ(e.count, 0);
    /* saturation instead of signed overflow */
    e.count = INT32_MAX - 5;
    r = (uint16_t)(r + 100u);
    ecp_encoder_update(&e, r);
    CHECK_EQ(e.count, INT32_MAX);
    CHECK(e.saturated);
    e.count = INT32_MIN + 5;
    e.saturated = 0;
    r = (uint16_t)(r - 100u);
    ecp_encoder_update(&e, r);
    CHECK_EQ(e.count, INT32_MIN);
    CHECK(e.saturated);
}

TEST(core_encoder_counts_through_tick)
{
    ecpfw_ctx_t c;
    ecp_telemetry_t t;
    int i;
    setup(&c);
    raw[0] = 0xFF00u;
    raw[1] = 0x0100u;
    tick(&c); /* first tick after setup primed at 0: these are real deltas */
    CHECK_EQ(ecpfw_counts(&c, 0), -256);
    CHECK_EQ(ecpfw_counts(&c, 1), 256);
    for (i = 0; i < 200; ++i) {
        raw[0] = (uint16_t)(raw[0] + 1500u);
        raw[1] = (uint16_t)(raw[1] - 1500u);
        tick(&c);
        if (i + 1 < 200) drain_discard(&c);
    }
    t = last_telemetry(&c);
    CHECK_EQ(t.enc[0], -256 + 200 * 1500);
    CHECK_EQ(t.enc[1], 256 - 200 * 1500);
    CHECK_EQ(ecpfw_faults(&c), 0);
}

/* ---- board behaviour ----------------------------------------------------------------- */

TEST(core_init_and_silence_before_hello)
{
    ecpfw_ctx_t c;
    ecpfw_board_t b;
    ecpfw_board_defaults(&b);
    CHECK_EQ(ecpfw_init(&c, &b), 0);
    now = 0;
    raw[0] = raw[1] = 0;
    tick(&c);
    CHECK_EQ(ecpfw_tx_pending(&c), 0); /* no telemetry before a HELLO */
    CHECK_EQ(ecpfw_amp_enabled(&c), 0);
    CHECK_EQ(ecpfw_dac_code(&c), 2048); /* mid-scale = 0 V */
    /* enable without a session is refused */
    host_seq = 0;
    CHECK_EQ(send_cmd(&c, 1000, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_amp_enabled(&c), 0);
    CHECK(ecpfw_status(&c) & ECP_ST_ENABLE_REFUSED);
    CHECK_EQ(ecpfw_stats(&c)->enable_refused, 1);
    /* invalid boards are refused */
    b.dac_bits = 1;
    CHECK_EQ(ecpfw_init(&c, &b), -1);
    CHECK_EQ(ecpfw_rx_bytes(&c, (const uint8_t *)"\x01\x00", 2), 0);
    ecpfw_board_defaults(&b);
    b.watchdog_min_us = 1000; /* shorter than two periods */
    CHECK_EQ(ecpfw_init(&c, &b), -1);
    ecpfw_board_defaults(&b);
    b.counts_per_m[1] = 0.0f;
    CHECK_EQ(ecpfw_init(&c, &b), -1);
    ecpfw_board_defaults(&b);
    b.defaults.force_limit_mn = b.force_limit_max_mn + 1;
    CHECK_EQ(ecpfw_init(&c, &b), -1);
}

TEST(core_hello_reply)
{
    ecpfw_ctx_t c;
    ecpfw_board_t b;
    frame_t fr[MAX_FRAMES];
    size_t n;
    const frame_t *h;
    ecp_hello_reply_t r;
    ecpfw_board_defaults(&b);
    CHECK_EQ(ecpfw_init(&c, &b), 0);
    CHECK_EQ(send_hello(&c, ECP_PROTO_MAJOR), 1);
    n = drain(&c, fr, MAX_FRAMES);
    CHECK_EQ(n, 1);
    h = find(fr, n, ECP_MSG_HELLO_REPLY);
    CHECK(h != NULL);
    if (h != NULL) {
        CHECK_EQ(ecp_unpack_hello_reply(h->payload, h->len, &r), 0);
        CHECK(r.proto_major == ECP_PROTO_MAJOR && r.fw_major == ECPFW_VERSION_MAJOR);
        CHECK(r.sample_period_us == 1000 && r.counts_per_m[0] == 226600.0f && r.dac_bits == 12);
        CHECK(r.force_limit_max_mn == 15000 && r.force_limit_mn == 10000 && r.watchdog_us == 20000);
        CHECK(r.watchdog_min_us == 3000 && r.watchdog_max_us == 1000000 && r.dac_full_scale_mn == 20000);
    }
    CHECK(ecpfw_status(&c) & ECP_ST_SESSION);
    /* incompatible major: the reply (naming our version) first, then NACK(VERSION); no session */
    CHECK_EQ(send_hello(&c, (uint8_t)(ECP_PROTO_MAJOR + 1u)), 1);
    n = drain(&c, fr, MAX_FRAMES);
    CHECK_EQ(n, 2);
    CHECK_EQ(fr[0].type, ECP_MSG_HELLO_REPLY);
    CHECK(fr[1].type == ECP_MSG_NACK && fr[1].payload[0] == ECP_MSG_HELLO && fr[1].payload[1] == ECP_NACK_VERSION);
    CHECK((ecpfw_status(&c) & ECP_ST_SESSION) == 0);
}

TEST(core_enable_and_telemetry)
{
    ecpfw_ctx_t c;
    ecp_telemetry_t t;
    frame_t fr[MAX_FRAMES];
    size_t n;
    uint16_t seq_before;
    setup(&c);
    CHECK_EQ(send_cmd(&c, 2500, 1), 1);
    CHECK_EQ(ecpfw_amp_enabled(&c), 0); /* applied at the tick, not at reception */
    seq_before = (uint16_t)c.sample;
    tick(&c);
    CHECK_EQ(ecpfw_amp_enabled(&c), 1);
    CHECK_EQ(ecpfw_force_output_mn(&c), 2500);
    CHECK(ecpfw_force_output(&c) > 2.4999f && ecpfw_force_output(&c) < 2.5001f);
    CHECK_EQ(ecpfw_dac_code(&c), 2048 + (2500 * 2047 + 10000) / 20000);
    n = drain(&c, fr, MAX_FRAMES);
    CHECK_EQ(n, 1);
    CHECK_EQ(fr[0].type, ECP_MSG_TELEMETRY);
    CHECK_EQ(fr[0].seq, seq_before);
    CHECK_EQ(ecp_unpack_telemetry(fr[0].payload, fr[0].len, &t), 0);
    CHECK_EQ(t.force_mn, 2500);
    CHECK(t.status & ECP_ST_ENABLED);
    CHECK(t.status & ECP_ST_SESSION);
    CHECK_EQ(t.cmd_seq, host_seq);
    CHECK_EQ(t.cmd_lag, 1); /* it answered the previous sample */
    CHECK_EQ(t.time_us, now);
    /* telemetry seq increments by one per tick */
    tick(&c);
    n = drain(&c, fr, MAX_FRAMES);
    CHECK_EQ(fr[0].seq, (uint16_t)(seq_before + 1u));
    /* negative full-scale mapping and explicit disable */
    CHECK_EQ(send_cmd(&c, -10000, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_dac_code(&c), 2048 - (10000 * 2047 + 10000) / 20000);
    CHECK_EQ(send_cmd(&c, 3000, 0), 1);
    tick(&c);
    CHECK_EQ(ecpfw_amp_enabled(&c), 0);
    CHECK_EQ(ecpfw_force_output_mn(&c), 0);
    CHECK_EQ(ecpfw_dac_code(&c), 2048);
    CHECK_EQ(ecpfw_faults(&c), 0); /* a disable is not a fault */
}

TEST(core_status_fault_means_a_disabling_fault)
{
    ecpfw_ctx_t c;
    ecp_telemetry_t t;
    setup(&c);
    CHECK_EQ(send_cmd(&c, 1000, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_amp_enabled(&c), 1);
    drain_discard(&c);
    /* a warning (a late tick) sets WARNING, never FAULT, and the amplifier stays on */
    now += 5000u;
    CHECK_EQ(send_cmd(&c, 1000, 1), 1);
    tick(&c);
    t = last_telemetry(&c);
    CHECK(t.faults == ECP_FLT_TICK_LATE && (t.status & ECP_ST_WARNING) && !(t.status & ECP_ST_FAULT));
    CHECK(t.status & ECP_ST_ENABLED);
    /* a disabling fault sets FAULT (whatever its bit number: ENC_RANGE is above the CAN low byte) */
    c.enc[1].saturated = 1;
    tick(&c);
    t = last_telemetry(&c);
    CHECK((t.faults & ECP_FLT_ENC_RANGE) && (t.status & ECP_ST_FAULT) && (t.status & ECP_ST_WARNING));
    CHECK(!(t.status & ECP_ST_ENABLED) && t.force_mn == 0);
    c.enc[1].saturated = 0;
    CHECK_EQ(send_clear(&c, 0xFFFF), 1);
    tick(&c);
    t = last_telemetry(&c);
    CHECK(t.faults == 0 && !(t.status & (ECP_ST_FAULT | ECP_ST_WARNING)));
}

TEST(core_cmd_lag_none_before_the_first_command_of_a_session)
{
    ecpfw_ctx_t c;
    ecp_telemetry_t t;
    setup(&c);
    tick(&c);
    t = last_telemetry(&c);
    CHECK_EQ(t.cmd_lag, 255); /* no command yet */
    CHECK_EQ(send_cmd(&c, 0, 0), 1);
    tick(&c);
    t = last_telemetry(&c);
    CHECK_EQ(t.cmd_lag, 1);
    tick(&c);
    t = last_telemetry(&c);
    CHECK_EQ(t.cmd_lag, 2); /* the same command, one sample older */
    CHECK_EQ(send_hello(&c, ECP_PROTO_MAJOR), 1);
    tick(&c);
    t = last_telemetry(&c);
    CHECK_EQ(t.cmd_lag, 255); /* a new session: none again */
}

TEST(core_watchdog_trip_and_explicit_reenable)
{
    ecpfw_ctx_t c;
    frame_t fr[MAX_FRAMES];
    size_t n, i;
    const frame_t *flt;
    ecp_fault_t fm;
    setup(&c);
    CHECK_EQ(send_cmd(&c, 4000, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_amp_enabled(&c), 1);
    /* 20 ms timeout at 1 kHz: 20 ticks without commands are fine, the 21st trips */
    for (i = 0; i < 20; ++i) {
        tick(&c);
        CHECK_EQ(ecpfw_amp_enabled(&c), 1);
    }
    drain_discard(&c);
    tick(&c);
    CHECK_EQ(ecpfw_amp_enabled(&c), 0);
    CHECK_EQ(ecpfw_force_output_mn(&c), 0);
    CHECK(ecpfw_faults(&c) & ECP_FLT_WATCHDOG);
    CHECK_EQ(ecpfw_stats(&c)->watchdog_trips, 1);
    n = drain(&c, fr, MAX_FRAMES);
    flt = find(fr, n, ECP_MSG_FAULT);
    CHECK(flt != NULL);
    if (flt != NULL) {
        CHECK_EQ(ecp_unpack_fault(flt->payload, flt->len, &fm), 0);
        CHECK(fm.new_faults == ECP_FLT_WATCHDOG && (fm.faults & ECP_FLT_WATCHDOG));
    }
    /* commands with enable are refused while the fault is latched ... */
    for (i = 0; i < 5; ++i) {
        CHECK_EQ(send_cmd(&c, 4000, 1), 1);
        tick(&c);
        CHECK_EQ(ecpfw_amp_enabled(&c), 0);
        CHECK(ecpfw_status(&c) & ECP_ST_ENABLE_REFUSED);
    }
    /* ... a CLEAR_FAULT alone does not enable ... */
    CHECK_EQ(send_clear(&c, 0xFFFF), 1);
    n = drain(&c, fr, MAX_FRAMES);
    CHECK(find(fr, n, ECP_MSG_ACK) != NULL);
    tick(&c);
    CHECK_EQ(ecpfw_amp_enabled(&c), 0);
    CHECK_EQ(ecpfw_faults(&c), 0);
    /* ... the next command with the enable bit does */
    CHECK_EQ(send_cmd(&c, 4000, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_amp_enabled(&c), 1);
    CHECK_EQ(ecpfw_force_output_mn(&c), 4000);
}

TEST(core_duplicate_commands_do_not_feed_watchdog)
{
    ecpfw_ctx_t c;
    uint8_t p[ECP_LEN_FORCE_COMMAND], wire[ECP_MAX_WIRE];
    ecp_force_command_t m = {1000, 0, ECP_CMD_ENABLE};
    size_t len, i;
    setup(&c);
    ecp_pack_force_command(&m, p);
    len = ecp_frame_encode(ECP_MSG_FORCE_COMMAND, 500, p, sizeof p, wire, sizeof wire);
    CHECK_EQ(ecpfw_rx_bytes(&c, wire, len), 1);
    tick(&c);
    CHECK_EQ(ecpfw_amp_enabled(&c), 1);
    /* a stuck host replaying the same frame keeps nothing alive */
    for (i = 0; i < 25; ++i) {
        ecpfw_rx_bytes(&c, wire, len);
        tick(&c);
    }
    CHECK_EQ(ecpfw_amp_enabled(&c), 0);
    CHECK(ecpfw_faults(&c) & ECP_FLT_WATCHDOG);
    CHECK_EQ(ecpfw_stats(&c)->rx_dup_cmd, 25);
    /* gaps in the command sequence are counted */
    CHECK_EQ(send_clear(&c, 0xFFFF), 1);
    host_seq = 510;
    CHECK_EQ(send_cmd(&c, 0, 0), 1); /* seq 511: 10 missing after 500 */
    CHECK_EQ(ecpfw_stats(&c)->cmd_gaps, 10);
}

TEST(core_force_clamp)
{
    ecpfw_ctx_t c;
    ecp_telemetry_t t;
    setup(&c);
    CHECK_EQ(send_cmd(&c, 25000, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_force_output_mn(&c), 10000);
    CHECK(ecpfw_status(&c) & ECP_ST_CLAMPED);
    t = last_telemetry(&c);
    CHECK_EQ(t.force_mn, 10000);
    CHECK(t.status & ECP_ST_CLAMPED);
    CHECK_EQ(send_cmd(&c, INT32_MIN, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_force_output_mn(&c), -10000);
    CHECK_EQ(send_cmd(&c, INT32_MAX, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_force_output_mn(&c), 10000);
    CHECK_EQ(send_cmd(&c, 9999, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_force_output_mn(&c), 9999);
    CHECK((ecpfw_status(&c) & ECP_ST_CLAMPED) == 0);
    CHECK_EQ(ecpfw_stats(&c)->clamps, 3);
    CHECK_EQ(ecpfw_faults(&c), 0);
}

TEST(core_limit_switches)
{
    ecpfw_ctx_t c;
    setup(&c);
    CHECK_EQ(send_cmd(&c, 3000, 1), 1);
    tick_in(&c, ECP_IN_LSW1_POS);
    /* pushing into the positive switch is refused ... */
    CHECK_EQ(ecpfw_amp_enabled(&c), 1);
    CHECK_EQ(ecpfw_force_output_mn(&c), 0);
    CHECK(ecpfw_status(&c) & ECP_ST_LIMIT_BLOCK);
    CHECK(ecpfw_status(&c) & ECP_ST_AT_SWITCH);
    CHECK(ecpfw_faults(&c) & ECP_FLT_LIMIT_HIT);
    CHECK_EQ(ecpfw_faults(&c) & ECP_FLT_DISABLING_MASK, 0);
    /* ... pulling away from it is allowed */
    CHECK_EQ(send_cmd(&c, -3000, 1), 1);
    tick_in(&c, ECP_IN_LSW1_POS);
    CHECK_EQ(ecpfw_force_output_mn(&c), -3000);
    CHECK((ecpfw_status(&c) & ECP_ST_LIMIT_BLOCK) == 0);
    /* cart 2 at its negative end blocks negative force on cart 1 (coupled through the gap) */
    CHECK_EQ(send_cmd(&c, -3000, 1), 1);
    tick_in(&c, ECP_IN_LSW2_NEG);
    CHECK_EQ(ecpfw_force_output_mn(&c), 0);
    CHECK_EQ(send_cmd(&c, 3000, 1), 1);
    tick_in(&c, ECP_IN_LSW2_NEG);
    CHECK_EQ(ecpfw_force_output_mn(&c), 3000);
    /* warnings clear when asked */
    CHECK_EQ(send_clear(&c, ECP_FLT_LIMIT_HIT), 1);
    CHECK_EQ(ecpfw_faults(&c), 0);
    CHECK_EQ(send_cmd(&c, 3000, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_faults(&c), 0);
    CHECK_EQ(ecpfw_stats(&c)->limit_blocks, 2);
    /* both switches of one cart at once: wiring fault, disabling, not clearable while present */
    CHECK_EQ(send_cmd(&c, 3000, 1), 1);
    tick_in(&c, ECP_IN_LSW1_POS | ECP_IN_LSW1_NEG);
    CHECK_EQ(ecpfw_amp_enabled(&c), 0);
    CHECK(ecpfw_faults(&c) & ECP_FLT_LSW_WIRING);
    CHECK_EQ(send_clear(&c, 0xFFFF), 1);
    CHECK(ecpfw_faults(&c) & ECP_FLT_LSW_WIRING);
    {
        frame_t fr[MAX_FRAMES];
        size_t n = drain(&c, fr, MAX_FRAMES);
        const frame_t *nack = find(fr, n, ECP_MSG_NACK);
        CHECK(nack != NULL && nack->payload[1] == ECP_NACK_STILL_ACTIVE);
    }
    tick(&c); /* the wiring is repaired */
    CHECK_EQ(send_clear(&c, 0xFFFF), 1);
    CHECK_EQ(ecpfw_faults(&c), 0);
}

TEST(core_travel_limits)
{
    ecpfw_ctx_t c;
    ecp_config_t cfg;
    setup(&c);
    cfg = *ecpfw_config(&c);
    cfg.flags = ECP_CFG_TRAVEL_LIMITS;
    cfg.travel_min[0] = -1000;
    cfg.travel_max[0] = 1000;
    cfg.travel_min[1] = -5000;
    cfg.travel_max[1] = 5000;
    cfg.enc_jump_max = 0; /* the test moves the carts in big steps */
    CHECK_EQ(send_config(&c, &cfg), 1);
    CHECK(ecpfw_status(&c) & ECP_ST_CONFIGURED);
    CHECK_EQ(send_cmd(&c, 2000, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_force_output_mn(&c), 2000);
    raw[0] = 1000; /* cart 1 reaches its max */
    CHECK_EQ(send_cmd(&c, 2000, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_force_output_mn(&c), 0);
    CHECK(ecpfw_status(&c) & ECP_ST_PAST_TRAVEL);
    CHECK(ecpfw_faults(&c) & ECP_FLT_TRAVEL_HIT);
    CHECK_EQ(send_cmd(&c, -2000, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_force_output_mn(&c), -2000);
    raw[0] = 0;
    raw[1] = (uint16_t)-6000; /* cart 2 past its min */
    CHECK_EQ(send_cmd(&c, -2000, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_counts(&c, 1), -6000);
    CHECK_EQ(ecpfw_force_output_mn(&c), 0);
    CHECK_EQ(send_cmd(&c, 2000, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_force_output_mn(&c), 2000);
}

TEST(core_config_validation)
{
    ecpfw_ctx_t c;
    ecp_config_t cfg, good;
    frame_t fr[MAX_FRAMES];
    size_t n;
    setup(&c);
    good = *ecpfw_config(&c);
    cfg = good;
    cfg.watchdog_us = 1000; /* below the minimum */
    CHECK_EQ(send_config(&c, &cfg), 1);
    n = drain(&c, fr, MAX_FRAMES);
    CHECK(find(fr, n, ECP_MSG_NACK) != NULL && find(fr, n, ECP_MSG_NACK)->payload[1] == ECP_NACK_BAD_VALUE);
    cfg = good;
    cfg.force_limit_mn = 16000; /* above the board ceiling */
    send_config(&c, &cfg);
    cfg = good;
    cfg.force_limit_mn = 0;
    send_config(&c, &cfg);
    cfg = good;
    cfg.flags = ECP_CFG_TRAVEL_LIMITS;
    cfg.travel_min[1] = 10;
    cfg.travel_max[1] = 10;
    send_config(&c, &cfg);
    n = drain(&c, fr, MAX_FRAMES);
    CHECK_EQ(n, 3);
    CHECK_EQ(c.stats.nacks, 4);
    CHECK_EQ(ecpfw_config(&c)->watchdog_us, good.watchdog_us);
    /* a valid config applies; the new limit is used */
    cfg = good;
    cfg.force_limit_mn = 3000;
    cfg.watchdog_us = 5000;
    CHECK_EQ(send_config(&c, &cfg), 1);
    n = drain(&c, fr, MAX_FRAMES);
    CHECK(find(fr, n, ECP_MSG_ACK) != NULL);
    CHECK_EQ(ecpfw_config(&c)->force_limit_mn, 3000);
    CHECK_EQ(send_cmd(&c, 5000, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_force_output_mn(&c), 3000);
    /* refused while enabled */
    CHECK_EQ(send_config(&c, &good), 1);
    n = drain(&c, fr, MAX_FRAMES);
    CHECK(find(fr, n, ECP_MSG_NACK) != NULL && find(fr, n, ECP_MSG_NACK)->payload[1] == ECP_NACK_BUSY);
    CHECK_EQ(ecpfw_config(&c)->force_limit_mn, 3000);
    /* the 5 ms watchdog now trips after 6 silent ticks */
    tick(&c); tick(&c); tick(&c); tick(&c); tick(&c);
    CHECK_EQ(ecpfw_amp_enabled(&c), 1);
    tick(&c);
    CHECK_EQ(ecpfw_amp_enabled(&c), 0);
}

TEST(core_estop_paths)
{
    ecpfw_ctx_t c;
    uint8_t d[8] = {0};
    frame_t fr[MAX_FRAMES];
    size_t n;
    /* serial ESTOP zeroes the output immediately, before the next tick */
    setup(&c);
    CHECK_EQ(send_cmd(&c, 5000, 1), 1);
    tick(&c);
    drain_discard(&c);
    CHECK_EQ(send(&c, ECP_MSG_ESTOP, ++host_seq, NULL, 0), 1);
    CHECK_EQ(ecpfw_amp_enabled(&c), 0);
    CHECK_EQ(ecpfw_force_output_mn(&c), 0);
    CHECK_EQ(ecpfw_dac_code(&c), 2048);
    CHECK(ecpfw_faults(&c) & ECP_FLT_ESTOP);
    n = drain(&c, fr, MAX_FRAMES);
    CHECK(find(fr, n, ECP_MSG_ACK) != NULL);
    tick(&c);
    n = drain(&c, fr, MAX_FRAMES);
    CHECK(find(fr, n, ECP_MSG_FAULT) != NULL);
    CHECK_EQ(send_cmd(&c, 5000, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_amp_enabled(&c), 0);
    /* CAN ESTOP with any DLC */
    setup(&c);
    CHECK_EQ(send_cmd(&c, 5000, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_rx_can(&c, ECP_CAN_ID_ESTOP, d, 0), 1);
    CHECK_EQ(ecpfw_amp_enabled(&c), 0);
    CHECK(ecpfw_faults(&c) & ECP_FLT_ESTOP);
    /* local e-stop input: latched, not clearable while pressed */
    setup(&c);
    CHECK_EQ(send_cmd(&c, 5000, 1), 1);
    tick(&c);
    tick_in(&c, ECP_IN_ESTOP);
    CHECK_EQ(ecpfw_amp_enabled(&c), 0);
    CHECK_EQ(send_clear(&c, 0xFFFF), 1);
    CHECK(ecpfw_faults(&c) & ECP_FLT_ESTOP);
    tick(&c);
    CHECK_EQ(send_clear(&c, 0xFFFF), 1);
    CHECK_EQ(ecpfw_faults(&c), 0);
    /* amplifier fault input */
    CHECK_EQ(send_cmd(&c, 5000, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_amp_enabled(&c), 1);
    tick_in(&c, ECP_IN_AMP_FAULT);
    CHECK_EQ(ecpfw_amp_enabled(&c), 0);
    CHECK(ecpfw_faults(&c) & ECP_FLT_AMP_FAULT);
    CHECK(ecpfw_take_events(&c) & ECPFW_EV_FAULT);
    CHECK_EQ(ecpfw_take_events(&c), 0);
}

TEST(core_encoder_jump_and_late_tick)
{
    ecpfw_ctx_t c;
    setup(&c);
    CHECK_EQ(send_cmd(&c, 1000, 1), 1);
    tick(&c);
    raw[0] = 2001; /* more than enc_jump_max = 2000 in one tick */
    CHECK_EQ(send_cmd(&c, 1000, 1), 1);
    tick(&c);
    CHECK_EQ(ecpfw_amp_enabled(&c), 0);
    CHECK(ecpfw_faults(&c) & ECP_FLT_ENC_JUMP);
    CHECK_EQ(ecpfw_stats(&c)->enc_jumps, 1);
    CHECK_EQ(send_clear(&c, 0xFFFF), 1);
    now += 2000; /* a tick 3 ms after the previous one */
    tick(&c);
    CHECK(ecpfw_faults(&c) & ECP_FLT_TICK_LATE);
    CHECK_EQ(ecpfw_faults(&c) & ECP_FLT_DISABLING_MASK, 0);
    CHECK_EQ(ecpfw_stats(&c)->late_ticks, 1);
}

TEST(core_bad_frames_counted_never_acted_upon)
{
    ecpfw_ctx_t c;
    uint8_t p[ECP_LEN_FORCE_COMMAND], wire[ECP_MAX_WIRE];
    ecp_force_command_t m = {5000, 0, ECP_CMD_ENABLE};
    size_t len, bit;
    frame_t fr[MAX_FRAMES];
    size_t n;
    uint32_t bad_before;
    setup(&c);
    ecp_pack_force_command(&m, p);
    len = ecp_frame_encode(ECP_MSG_FORCE_COMMAND, 7, p, sizeof p, wire, sizeof wire);
    /* each single-bit corruption of an enabling command: counted, not acted upon */
    for (bit = 0; bit < (len - 1u) * 8u; ++bit) {
        uint8_t w[ECP_MAX_WIRE];
        memcpy(w, wire, len);
        w[bit / 8u] ^= (uint8_t)(1u << (bit % 8u));
        bad_before = ecpfw_stats(&c)->rx_bad;
        CHECK_EQ(ecpfw_rx_bytes(&c, w, len), 0);
        {
            uint8_t z = 0;
            ecpfw_rx_bytes(&c, &z, 1); /* a corrupted byte may have been a new delimiter */
        }
        CHECK(ecpfw_stats(&c)->rx_bad > bad_before);
        tick(&c);
        CHECK_EQ(ecpfw_amp_enabled(&c), 0);
    }
    drain_discard(&c);
    /* unknown host type with a valid CRC: NACK(UNKNOWN_TYPE); board types: silently counted */
    len = ecp_frame_encode(0x33, 9, p, 4, wire, sizeof wire);
    CHECK_EQ(ecpfw_rx_bytes(&c, wire, len), 0);
    len = ecp_frame_encode(ECP_MSG_TELEMETRY, 9, p, 4, wire, sizeof wire);
    CHECK_EQ(ecpfw_rx_bytes(&c, wire, len), 0);
    len = ecp_frame_encode(0xC4, 9, p, 4, wire, sizeof wire);
    CHECK_EQ(ecpfw_rx_bytes(&c, wire, len), 0);
    len = ecp_frame_encode(ECP_MSG_FORCE_COMMAND, 9, p, 7, wire, sizeof wire);
    CHECK_EQ(ecpfw_rx_bytes(&c, wire, len), 0);
    n = drain(&c, fr, MAX_FRAMES);
    CHECK_EQ(n, 2);
    CHECK(fr[0].type == ECP_MSG_NACK && fr[0].payload[1] == ECP_NACK_UNKNOWN_TYPE);
    CHECK(fr[1].type == ECP_MSG_NACK && fr[1].payload[1] == ECP_NACK_MALFORMED);
    CHECK_EQ(ecpfw_stats(&c)->rx_bad_type, 2);   /* 0x33, 0xC4 */
    CHECK_EQ(ecpfw_stats(&c)->rx_bad_length, 2); /* short TELEMETRY, short FORCE_COMMAND */
    /* the board's own output looped back to its input produces no reply at all */
    tick(&c);
    {
        uint8_t buf[ECPFW_TX_RING];
        size_t k = ecpfw_tx(&c, buf, sizeof buf);
        CHECK(k > 0u);
        ecpfw_rx_bytes(&c, buf, k);
        CHECK_EQ(ecpfw_tx_pending(&c), 0);
    }
    /* an oversize run is dropped and counted, the next frame is fine */
    {
        uint8_t junk[200];
        memset(junk, 0x77, sizeof junk);
        bad_before = ecpfw_stats(&c)->rx_bad_oversize;
        ecpfw_rx_bytes(&c, junk, sizeof junk);
        CHECK_EQ(send_cmd(&c, 1000, 1), 0); /* swallowed by the oversize block it terminates */
        CHECK_EQ(ecpfw_stats(&c)->rx_bad_oversize, bad_before + 1u);
        ecpfw_rx_bytes(&c, junk, sizeof junk);
        junk[0] = 0;
        ecpfw_rx_bytes(&c, junk, 1); /* a leading delimiter resynchronises */
        CHECK_EQ(ecpfw_stats(&c)->rx_bad_oversize, bad_before + 2u);
        CHECK_EQ(send_cmd(&c, 1000, 1), 1);
    }
}

TEST(core_tx_overflow_drops_whole_frames)
{
    ecpfw_ctx_t c;
    int i;
    setup(&c);
    for (i = 0; i < 100; ++i) {
        tick(&c); /* the host never reads */
    }
    CHECK(ecpfw_stats(&c)->tx_dropped > 0u);
    CHECK(ecpfw_tx_pending(&c) <= ECPFW_TX_RING);
    {
        frame_t fr[MAX_FRAMES];
        size_t n = drain(&c, fr, MAX_FRAMES); /* whatever is queued decodes cleanly */
        CHECK(n > 20u);
    }
}

TEST(core_tx_frames_start_with_delimiter)
{
    ecpfw_ctx_t c;
    uint8_t buf[ECPFW_TX_RING];
    size_t n, i, len, blocks = 0, bad = 0;
    uint8_t *block;
    ecp_deframer_t d;
    setup(&c);
    drain_discard(&c);
    tick(&c);
    tick(&c);
    n = ecpfw_tx(&c, buf, sizeof buf);
    CHECK(n > 2u);
    CHECK_EQ(buf[0], 0);     /* leading delimiter */
    CHECK_EQ(buf[n - 1], 0); /* trailing delimiter */
    /* a receiver that saw a noise byte just before the first frame still gets both frames */
    ecp_deframer_reset(&d);
    CHECK_EQ(ecp_deframer_push(&d, 0x55u, &block, &len), ECP_DEFRAME_MORE);
    for (i = 0; i < n; ++i) {
        if (ecp_deframer_push(&d, buf[i], &block, &len) == ECP_DEFRAME_BLOCK) {
            ecp_frame_t f;
            if (ecp_frame_decode(block, len, &f) == ECP_FRAME_OK) {
                blocks++;
            } else {
                bad++;
            }
        }
    }
    CHECK_EQ(blocks, 2);
    CHECK_EQ(bad, 1); /* the noise byte alone, cut off by the leading delimiter */
}

TEST(core_zero_command)
{
    ecpfw_ctx_t c;
    uint8_t p[ECP_LEN_ZERO];
    ecp_zero_t z = {ECP_ZERO_ENC1};
    setup(&c);
    raw[0] = 500;
    raw[1] = 600;
    tick(&c);
    ecp_pack_zero(&z, p);
    CHECK_EQ(send(&c, ECP_MSG_ZERO, ++host_seq, p, sizeof p), 1);
    CHECK_EQ(ecpfw_counts(&c, 0), 0);
    CHECK_EQ(ecpfw_counts(&c, 1), 600);
    raw[0] = 510;
    tick(&c);
    CHECK_EQ(ecpfw_counts(&c, 0), 10);
}

/* ---- CAN ----------------------------------------------------------------------------- */

typedef struct {
    uint16_t id;
    uint8_t dlc;
    uint8_t data[8];
} canf_t;

static size_t can_drain(ecpfw_ctx_t *c, canf_t *out, size_t max)
{
    size_t n = 0;
    canf_t f;
    while (ecpfw_tx_can(c, &f.id, f.data, &f.dlc)) {
        if (n < max) {
            out[n] = f;
        }
        n++;
    }
    return n;
}

static int can_send(ecpfw_ctx_t *c, const ecp_can_frame_t *f)
{
    return ecpfw_rx_can(c, f->id, f->data, f->dlc);
}

TEST(can_pack_unpack)
{
    ecp_can_frame_t a, b;
    ecp_telemetry_t t;
    ecp_force_command_t m = {-12345, 0x1FE, ECP_CMD_ENABLE}, m2;
    uint8_t seq, cseq, st, fl;
    int32_t enc[2];
    uint32_t time24;
    int16_t force;
    ecp_can_pack_force_cmd(&m, 200, &a);
    CHECK(a.id == ECP_CAN_ID_FORCE_CMD && a.dlc == 5);
    CHECK_EQ(ecp_can_unpack_force_cmd(&a, &m2, &seq), 0);
    CHECK(m2.force_mn == -12345 && m2.answers == 0xFE && seq == 200 && m2.flags == 1);
    m.force_mn = 100000; /* saturates at int16 */
    ecp_can_pack_force_cmd(&m, 1, &a);
    CHECK_EQ(ecp_can_unpack_force_cmd(&a, &m2, &seq), 0);
    CHECK_EQ(m2.force_mn, 32767);
    a.data[4] = 0x80;
    CHECK_EQ(ecp_can_unpack_force_cmd(&a, &m2, &seq), -1);
    memset(&t, 0, sizeof t);
    t.enc[0] = -8388607;
    t.enc[1] = 20000000; /* saturates at int24 */
    t.time_us = 0x12345678u;
    t.status = 0x1A5;
    t.faults = 0x121;
    t.force_mn = -10000;
    t.cmd_seq = 0x3456;
    ecp_can_pack_telem(&t, 0x77, &a, &b);
    CHECK_EQ(ecp_can_unpack_telem_a(&a, enc, &cseq, &seq), 0);
    CHECK(enc[0] == -8388607 && enc[1] == 8388607 && cseq == 0x56 && seq == 0x77);
    CHECK_EQ(ecp_can_unpack_telem_b(&b, &time24, &st, &fl, &force, &seq), 0);
    CHECK(time24 == 0x345678u && st == 0xA5 && fl == 0x21 && force == -10000 && seq == 0x77);
    {
        ecp_hello_reply_t r, r2;
        uint8_t page;
        memset(&r, 0, sizeof r);
        memset(&r2, 0, sizeof r2);
        r.proto_major = 1;
        r.fw_major = 1;
        r.fw_patch = 3;
        r.dac_bits = 12;
        r.caps = 0x0F;
        r.sample_period_us = 1000;
        r.counts_per_m[0] = 226600.0f;
        r.counts_per_m[1] = 1234.5f;
        r.force_limit_max_mn = 15000;
        r.force_limit_mn = 10000;
        r.dac_full_scale_mn = 20000;
        r.watchdog_min_us = 3000;
        r.watchdog_max_us = 1000000;
        r.watchdog_us = 20000;
        for (page = 0; page < ECP_CAN_INFO_PAGES; ++page) {
            CHECK_EQ(ecp_can_pack_info(&r, page, &a), 0);
            CHECK_EQ(ecp_can_unpack_info(&a, &r2), page);
        }
        CHECK(memcmp(&r, &r2, sizeof r) == 0);
        CHECK_EQ(ecp_can_pack_info(&r, ECP_CAN_INFO_PAGES, &a), -1);
    }
}

TEST(can_session_commands_and_budget)
{
    ecpfw_ctx_t c;
    ecpfw_board_t bd;
    ecp_can_frame_t f;
    canf_t out[32];
    size_t n, i, sporadic_max = 0;
    ecp_force_command_t m = {4000, 0, ECP_CMD_ENABLE};
    ecp_hello_reply_t info;
    int32_t enc[2];
    uint8_t cseq, seq;
    ecpfw_board_defaults(&bd);
    CHECK_EQ(ecpfw_init(&c, &bd), 0);
    now = 0;
    raw[0] = raw[1] = 0;
    /* HELLO over CAN: ACK(HELLO, OK, seq) first, then the INFO pages, at most one sporadic frame per tick */
    ecp_can_pack_control(ECP_CAN_OP_HELLO, 1, ECP_PROTO_MAJOR, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    memset(&info, 0, sizeof info);
    tick(&c);
    n = can_drain(&c, out, 32);
    CHECK(n == 3u && out[2].id == ECP_CAN_ID_ACK);
    CHECK(out[2].data[0] == ECP_MSG_HELLO && out[2].data[1] == ECP_ACK_OK && out[2].data[2] == 1);
    for (i = 0; i < 15; ++i) {
        size_t k, sporadic = 0;
        tick(&c);
        n = can_drain(&c, out, 32);
        CHECK(n >= 2u && n <= 3u);
        CHECK(out[0].id == ECP_CAN_ID_TELEM_A && out[1].id == ECP_CAN_ID_TELEM_B);
        for (k = 2; k < n; ++k) {
            ecp_can_frame_t g;
            g.id = out[k].id;
            g.dlc = out[k].dlc;
            memcpy(g.data, out[k].data, 8);
            if (g.id == ECP_CAN_ID_INFO) {
                CHECK(ecp_can_unpack_info(&g, &info) >= 0);
            }
            sporadic++;
        }
        if (sporadic > sporadic_max) sporadic_max = sporadic;
    }
    CHECK_EQ(sporadic_max, 1);
    CHECK(info.proto_major == ECP_PROTO_MAJOR && info.sample_period_us == 1000 && info.counts_per_m[1] == 226600.0f && info.watchdog_us == 20000);
    CHECK(ecpfw_status(&c) & ECP_ST_SESSION);
    /* command -> enable; telemetry carries the 8-bit command seq */
    m.answers = (uint16_t)(c.sample - 1u);
    ecp_can_pack_force_cmd(&m, 10, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    tick(&c);
    CHECK_EQ(ecpfw_force_output_mn(&c), 4000);
    n = can_drain(&c, out, 32);
    CHECK_EQ(n, 2);
    {
        ecp_can_frame_t g;
        g.id = out[0].id;
        g.dlc = out[0].dlc;
        memcpy(g.data, out[0].data, 8);
        CHECK_EQ(ecp_can_unpack_telem_a(&g, enc, &cseq, &seq), 0);
        CHECK_EQ(cseq, 10);
        CHECK_EQ(seq, (uint8_t)(c.sample - 1u));
    }
    /* duplicate seq is ignored; wrong DLC is bad; foreign IDs are ignored */
    CHECK_EQ(can_send(&c, &f), 1);
    CHECK_EQ(ecpfw_stats(&c)->rx_dup_cmd, 1);
    f.dlc = 4;
    CHECK_EQ(can_send(&c, &f), -1);
    CHECK_EQ(ecpfw_rx_can(&c, 0x123, f.data, 8), 0);
    CHECK_EQ(ecpfw_rx_can(&c, ECP_CAN_ID_TELEM_A, f.data, 8), -1);
    CHECK_EQ(ecpfw_stats(&c)->can_rx_ignored, 1);
    CHECK_EQ(ecpfw_stats(&c)->can_rx_bad, 2);
    /* the watchdog trips on CAN as well */
    for (i = 0; i < 21; ++i) tick(&c);
    CHECK_EQ(ecpfw_amp_enabled(&c), 0);
    CHECK(ecpfw_faults(&c) & ECP_FLT_WATCHDOG);
    n = can_drain(&c, out, 32);
    {
        int saw_fault = 0;
        for (i = 0; i < n && i < 32u; ++i) saw_fault |= out[i].id == ECP_CAN_ID_FAULT;
        CHECK(saw_fault);
    }
    /* clear over CAN, then enable again */
    ecp_can_pack_control(ECP_CAN_OP_CLEAR_FAULT, 2, 0xFFFF, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    CHECK_EQ(ecpfw_faults(&c), 0);
    m.answers = (uint16_t)(c.sample - 1u);
    ecp_can_pack_force_cmd(&m, 11, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    tick(&c);
    CHECK_EQ(ecpfw_amp_enabled(&c), 1);
    /* CONFIG pages: staged, refused while enabled, applied by COMMIT when disabled */
    ecp_can_pack_config(ECP_CAN_CFG_FORCE_LIMIT_MN, 2000u, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    ecp_can_pack_config(ECP_CAN_CFG_COMMIT, 0u, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    CHECK_EQ(ecpfw_config(&c)->force_limit_mn, 10000);
    m.flags = 0;
    ecp_can_pack_force_cmd(&m, 12, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    tick(&c);
    CHECK_EQ(ecpfw_amp_enabled(&c), 0);
    ecp_can_pack_config(ECP_CAN_CFG_FORCE_LIMIT_MN, 2000u, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    ecp_can_pack_config(ECP_CAN_CFG_WATCHDOG_US, 100u, &f); /* invalid */
    CHECK_EQ(can_send(&c, &f), 1);
    ecp_can_pack_config(ECP_CAN_CFG_COMMIT, 0u, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    CHECK_EQ(ecpfw_config(&c)->force_limit_mn, 10000); /* whole commit refused */
    ecp_can_pack_config(ECP_CAN_CFG_FORCE_LIMIT_MN, 2000u, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    ecp_can_pack_config(ECP_CAN_CFG_COMMIT, 0u, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    CHECK_EQ(ecpfw_config(&c)->force_limit_mn, 2000);
    /* ACKs come out one per tick */
    {
        size_t acks = 0, k;
        for (i = 0; i < 12; ++i) {
            tick(&c);
            n = can_drain(&c, out, 32);
            CHECK(n <= 3u);
            for (k = 2; k < n; ++k) acks += out[k].id == ECP_CAN_ID_ACK;
        }
        CHECK(acks >= 7u);
    }
}

/* The ACK frames among out[0..n): count those of `kind` with `code` (and ref, unless ref < 0). */
static size_t count_acks(const canf_t *out, size_t n, uint8_t kind, uint8_t code, int ref)
{
    size_t i, hits = 0;
    for (i = 0; i < n; ++i) {
        if (out[i].id == ECP_CAN_ID_ACK && out[i].data[0] == kind && out[i].data[1] == code && (ref < 0 || out[i].data[2] == ref)) {
            hits++;
        }
    }
    return hits;
}

/* Sporadic frames of the next `ticks` ticks (telemetry left out). */
static size_t can_sporadic(ecpfw_ctx_t *c, canf_t *out, size_t max, unsigned ticks)
{
    size_t n = 0;
    canf_t buf[8];
    unsigned t;
    for (t = 0; t < ticks; ++t) {
        size_t k, m;
        tick(c);
        m = can_drain(c, buf, 8);
        for (k = 0; k < m && k < 8u; ++k) {
            if (buf[k].id != ECP_CAN_ID_TELEM_A && buf[k].id != ECP_CAN_ID_TELEM_B && n < max) {
                out[n++] = buf[k];
            }
        }
    }
    return n;
}

TEST(can_config_refuses_values_it_cannot_hold)
{
    ecpfw_ctx_t c;
    ecpfw_board_t bd;
    ecp_can_frame_t f;
    canf_t out[32];
    size_t n;
    ecpfw_board_defaults(&bd);
    CHECK_EQ(ecpfw_init(&c, &bd), 0);
    now = 0;
    raw[0] = raw[1] = 0;
    ecp_can_pack_control(ECP_CAN_OP_HELLO, 1, ECP_PROTO_MAJOR, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    can_sporadic(&c, out, 32, 15);
    /* enc_jump_max = 0x10000 does not fit its 16 bits: NACK(MALFORMED), and the COMMIT after it is
     * refused, so the jump check can never be switched off by truncation */
    ecp_can_pack_config(ECP_CAN_CFG_ENC_JUMP_MAX, 0x10000u, &f);
    CHECK_EQ(can_send(&c, &f), -1);
    ecp_can_pack_config(ECP_CAN_CFG_COMMIT, 0u, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    n = can_sporadic(&c, out, 32, 4);
    CHECK_EQ(count_acks(out, n, ECP_MSG_CONFIG, ECP_NACK_MALFORMED, ECP_CAN_CFG_ENC_JUMP_MAX), 1);
    CHECK_EQ(count_acks(out, n, ECP_MSG_CONFIG, ECP_NACK_BAD_VALUE, ECP_CAN_CFG_COMMIT), 1);
    CHECK_EQ(ecpfw_config(&c)->enc_jump_max, 2000);
    CHECK_EQ(c.configured, 0);
    /* undefined flag bits, a COMMIT value other than 0: refused the same way */
    ecp_can_pack_config(ECP_CAN_CFG_FLAGS, 0x2u, &f);
    CHECK_EQ(can_send(&c, &f), -1);
    ecp_can_pack_config(ECP_CAN_CFG_COMMIT, 1u, &f);
    CHECK_EQ(can_send(&c, &f), -1);
    n = can_sporadic(&c, out, 32, 4);
    CHECK_EQ(count_acks(out, n, ECP_MSG_CONFIG, ECP_NACK_MALFORMED, -1), 2);
    CHECK_EQ(ecpfw_config(&c)->flags, 0);
    /* the malformed COMMIT spoiled the staging as well: the next COMMIT is refused, the one after
     * that applies a clean set */
    ecp_can_pack_config(ECP_CAN_CFG_ENC_JUMP_MAX, 0xFFFFu, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    ecp_can_pack_config(ECP_CAN_CFG_COMMIT, 0u, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    n = can_sporadic(&c, out, 32, 4);
    CHECK_EQ(count_acks(out, n, ECP_MSG_CONFIG, ECP_NACK_BAD_VALUE, ECP_CAN_CFG_COMMIT), 1);
    CHECK_EQ(ecpfw_config(&c)->enc_jump_max, 2000);
    ecp_can_pack_config(ECP_CAN_CFG_ENC_JUMP_MAX, 0xFFFFu, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    ecp_can_pack_config(ECP_CAN_CFG_COMMIT, 0u, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    n = can_sporadic(&c, out, 32, 6);
    CHECK_EQ(count_acks(out, n, ECP_MSG_CONFIG, ECP_ACK_OK, ECP_CAN_CFG_COMMIT), 1);
    CHECK_EQ(ecpfw_config(&c)->enc_jump_max, 0xFFFF);
    /* a ZERO with an undefined mask bit: NACK(ZERO, MALFORMED), the counts untouched */
    ecp_can_pack_control(ECP_CAN_OP_ZERO, 9, 0x4u, &f);
    CHECK_EQ(can_send(&c, &f), -1);
    n = can_sporadic(&c, out, 32, 2);
    CHECK_EQ(count_acks(out, n, ECP_MSG_ZERO, ECP_NACK_MALFORMED, 9), 1);
    CHECK_EQ(ecpfw_take_events(&c) & ECPFW_EV_ZERO, 0);
    /* an incompatible CAN HELLO: NACK(VERSION), the INFO pages still follow */
    ecp_can_pack_control(ECP_CAN_OP_HELLO, 3, ECP_PROTO_MAJOR + 1u, &f);
    CHECK_EQ(can_send(&c, &f), 1);
    n = can_sporadic(&c, out, 32, 14);
    CHECK_EQ(count_acks(out, n, ECP_MSG_HELLO, ECP_NACK_VERSION, 3), 1);
    CHECK_EQ(out[0].id, ECP_CAN_ID_ACK);
    CHECK_EQ(n, 1u + ECP_CAN_INFO_PAGES);
    CHECK((ecpfw_status(&c) & ECP_ST_SESSION) == 0);
}

/* ---- deterministic random-frame stress ---------------------------------------------- */

/* Feed a mixture of valid host frames, mutated frames and random bytes. Every valid frame is
 * preceded by a delimiter (as the host library does), so exactly the valid frames must be
 * accepted; whatever arrives, the output stays within the limits and is zero when disabled. */
TEST(stress_random_frames)
{
    ecpfw_ctx_t c;
    uint32_t iter, valid = 0, accepted = 0;
    setup(&c);
    accepted = 0;
    rng_state = 0xC0FFEEu;
    for (iter = 0; iter < 20000u; ++iter) {
        uint8_t buf[ECP_MAX_WIRE + 80];
        size_t len = 0, i;
        uint32_t kind = rnd() % 8u;
        if (kind <= 3u) { /* a valid command or clear */
            uint8_t p[ECP_LEN_FORCE_COMMAND];
            ecp_force_command_t m;
            m.force_mn = (int32_t)(rnd() % 60001u) - 30000;
            m.answers = (uint16_t)rnd();
            m.flags = (uint8_t)(rnd() & 1u);
            ecp_pack_force_command(&m, p);
            buf[len++] = 0;
            if (kind == 3u) {
                ecp_clear_fault_t cl = {0xFFFF};
                uint8_t q[ECP_LEN_CLEAR_FAULT];
                ecp_pack_clear_fault(&cl, q);
                len += ecp_frame_encode(ECP_MSG_CLEAR_FAULT, ++host_seq, q, sizeof q, buf + len, sizeof buf - len);
            } else {
                len += ecp_frame_encode(ECP_MSG_FORCE_COMMAND, ++host_seq, p, sizeof p, buf + len, sizeof buf - len);
            }
            valid++;
        } else if (kind <= 5u) { /* a mutated valid frame: 1..4 random byte changes */
            uint8_t p[ECP_LEN_FORCE_COMMAND];
            ecp_force_command_t m = {30000, 0, ECP_CMD_ENABLE};
            size_t flips = 1u + rnd() % 4u, k;
            uint8_t orig[ECP_MAX_WIRE + 1];
            ecp_pack_force_command(&m, p);
            buf[len++] = 0;
            len += ecp_frame_encode(ECP_MSG_FORCE_COMMAND, ++host_seq, p, sizeof p, buf + len, sizeof buf - len);
            memcpy(orig, buf, len);
            for (k = 0; k < flips; ++k) {
                size_t at = 1u + rnd() % (len - 2u);
                buf[at] = (uint8_t)rnd();
            }
            if (memcmp(orig, buf, len) == 0) {
                valid++; /* the mutations cancelled out: still a valid frame */
            }
        } else { /* random bytes */
            size_t k, m = rnd() % 80u;
            for (k = 0; k < m; ++k) buf[len++] = (uint8_t)rnd();
        }
        /* deliver in random chunks */
        i = 0;
        while (i < len) {
            size_t chunk = 1u + rnd() % 16u;
            if (chunk > len - i) chunk = len - i;
            accepted += (uint32_t)ecpfw_rx_bytes(&c, buf + i, chunk);
            i += chunk;
        }
        if (rnd() % 2u == 0u) {
            raw[0] = (uint16_t)(raw[0] + (rnd() % 41u) - 20u);
            tick_in(&c, rnd() % 16u == 0u ? (rnd() & ECP_IN_KNOWN_MASK & ~(uint32_t)(ECP_IN_LSW1_NEG | ECP_IN_LSW2_NEG)) : 0u);
            CHECK(ecpfw_force_output_mn(&c) <= ecpfw_config(&c)->force_limit_mn);
            CHECK(ecpfw_force_output_mn(&c) >= -ecpfw_config(&c)->force_limit_mn);
            if (!ecpfw_amp_enabled(&c)) {
                CHECK_EQ(ecpfw_force_output_mn(&c), 0);
            }
            if (ecpfw_faults(&c) & ECP_FLT_DISABLING_MASK) {
                CHECK(!ecpfw_amp_enabled(&c));
            }
            drain_discard(&c);
        }
    }
    /* mutated frames are counted as bad, and exactly the valid frames were accepted: a
     * mutation never turned into an accepted frame. A mutated frame's payload is 30 N enable;
     * valid ones never exceed 30 N either, so the bound check above covers both. */
    CHECK_EQ(accepted, valid);
    CHECK(ecpfw_stats(&c)->rx_bad > 1000u);
}

TEST(stress_random_can)
{
    ecpfw_ctx_t c;
    uint32_t iter;
    canf_t out[32];
    setup(&c);
    rng_state = 0xBADC0DEu;
    for (iter = 0; iter < 20000u; ++iter) {
        uint8_t d[8];
        uint8_t dlc = (uint8_t)(rnd() % 10u); /* includes invalid DLCs 9 */
        static const uint16_t ids[] = {ECP_CAN_ID_FORCE_CMD, ECP_CAN_ID_CONTROL, ECP_CAN_ID_CONFIG, ECP_CAN_ID_TELEM_A, 0x7FF, 0x000};
        uint16_t id = ids[rnd() % 6u];
        size_t k, n;
        for (k = 0; k < 8u; ++k) d[k] = (uint8_t)rnd();
        (void)ecpfw_rx_can(&c, id, d, dlc);
        if (rnd() % 3u == 0u) {
            tick(&c);
            n = can_drain(&c, out, 32);
            CHECK(n <= 3u);
            CHECK(ecpfw_force_output_mn(&c) <= ecpfw_config(&c)->force_limit_mn);
            CHECK(ecpfw_force_output_mn(&c) >= -ecpfw_config(&c)->force_limit_mn);
            CHECK(ecpfw_config_check(&c.board, ecpfw_config(&c)) == 0);
            drain_discard(&c);
        }
    }
}

int main(void)
{
    RUN(crc_check_value);
    RUN(cobs_vectors);
    RUN(cobs_roundtrips);
    RUN(cobs_errors);
    RUN(codec_roundtrip_all_messages);
    RUN(codec_rejects_corruption);
    RUN(deframer_resync);
    RUN(encoder_wraparound);
    RUN(core_encoder_counts_through_tick);
    RUN(core_init_and_silence_before_hello);
    RUN(core_hello_reply);
    RUN(core_enable_and_telemetry);
    RUN(core_status_fault_means_a_disabling_fault);
    RUN(core_cmd_lag_none_before_the_first_command_of_a_session);
    RUN(core_watchdog_trip_and_explicit_reenable);
    RUN(core_duplicate_commands_do_not_feed_watchdog);
    RUN(core_force_clamp);
    RUN(core_limit_switches);
    RUN(core_travel_limits);
    RUN(core_config_validation);
    RUN(core_estop_paths);
    RUN(core_encoder_jump_and_late_tick);
    RUN(core_bad_frames_counted_never_acted_upon);
    RUN(core_tx_overflow_drops_whole_frames);
    RUN(core_tx_frames_start_with_delimiter);
    RUN(core_zero_command);
    RUN(can_pack_unpack);
    RUN(can_session_commands_and_budget);
    RUN(can_config_refuses_values_it_cannot_hold);
    RUN(stress_random_frames);
    RUN(stress_random_can);
    return harness_report("ecpfw");
}
