/* proto.c - serial frame codec and payload pack/unpack, see proto.h and docs/protocol.md. */
#include "proto.h"

#include "crc.h"
#include "ecp_wire.h"

/* The codec assumes IEEE 754 binary32 floats for the counts-per-metre capability fields. */
ECP_STATIC_ASSERT(sizeof(float) == 4u, float_is_32_bits);
/* The de-framer's block buffer is indexed by a uint16_t length. */
ECP_STATIC_ASSERT(ECP_MAX_ENCODED <= 0xFFFFu, deframer_indexed_by_uint16);

int ecp_payload_len(uint8_t type)
{
    switch (type) {
    case ECP_MSG_HELLO: return (int)ECP_LEN_HELLO;
    case ECP_MSG_FORCE_COMMAND: return (int)ECP_LEN_FORCE_COMMAND;
    case ECP_MSG_CONFIG: return (int)ECP_LEN_CONFIG;
    case ECP_MSG_CLEAR_FAULT: return (int)ECP_LEN_CLEAR_FAULT;
    case ECP_MSG_ESTOP: return (int)ECP_LEN_ESTOP;
    case ECP_MSG_ZERO: return (int)ECP_LEN_ZERO;
    case ECP_MSG_HELLO_REPLY: return (int)ECP_LEN_HELLO_REPLY;
    case ECP_MSG_TELEMETRY: return (int)ECP_LEN_TELEMETRY;
    case ECP_MSG_FAULT: return (int)ECP_LEN_FAULT;
    case ECP_MSG_ACK: return (int)ECP_LEN_ACK;
    case ECP_MSG_NACK: return (int)ECP_LEN_ACK;
    default: return -1;
    }
}

/* ---- pack ---------------------------------------------------------------------------- */

size_t ecp_pack_hello(const ecp_hello_t *m, uint8_t *p)
{
    p[0] = m->proto_major;
    p[1] = m->proto_minor;
    ecp_put_u16(p + 2, 0u);
    return ECP_LEN_HELLO;
}

size_t ecp_pack_force_command(const ecp_force_command_t *m, uint8_t *p)
{
    ecp_put_i32(p + 0, m->force_mn);
    ecp_put_u16(p + 4, m->answers);
    p[6] = m->flags;
    p[7] = 0u;
    return ECP_LEN_FORCE_COMMAND;
}

size_t ecp_pack_config(const ecp_config_t *m, uint8_t *p)
{
    ecp_put_u32(p + 0, m->watchdog_us);
    ecp_put_i32(p + 4, m->force_limit_mn);
    ecp_put_i32(p + 8, m->travel_min[0]);
    ecp_put_i32(p + 12, m->travel_max[0]);
    ecp_put_i32(p + 16, m->travel_min[1]);
    ecp_put_i32(p + 20, m->travel_max[1]);
    ecp_put_u16(p + 24, m->flags);
    ecp_put_u16(p + 26, m->enc_jump_max);
    return ECP_LEN_CONFIG;
}

size_t ecp_pack_clear_fault(const ecp_clear_fault_t *m, uint8_t *p)
{
    ecp_put_u16(p + 0, m->mask);
    ecp_put_u16(p + 2, 0u);
    return ECP_LEN_CLEAR_FAULT;
}

size_t ecp_pack_zero(const ecp_zero_t *m, uint8_t *p)
{
    p[0] = m->mask;
    p[1] = 0u;
    ecp_put_u16(p + 2, 0u);
    return ECP_LEN_ZERO;
}

size_t ecp_pack_hello_reply(const ecp_hello_reply_t *m, uint8_t *p)
{
    p[0] = m->proto_major;
    p[1] = m->proto_minor;
    p[2] = m->fw_major;
    p[3] = m->fw_minor;
    p[4] = m->fw_patch;
    p[5] = m->dac_bits;
    ecp_put_u16(p + 6, m->caps);
    ecp_put_u32(p + 8, m->sample_period_us);
    ecp_put_f32(p + 12, m->counts_per_m[0]);
    ecp_put_f32(p + 16, m->counts_per_m[1]);
    ecp_put_i32(p + 20, m->force_limit_max_mn);
    ecp_put_i32(p + 24, m->force_limit_mn);
    ecp_put_i32(p + 28, m->dac_full_scale_mn);
    ecp_put_u32(p + 32, m->watchdog_min_us);
    ecp_put_u32(p + 36, m->watchdog_max_us);
    ecp_put_u32(p + 40, m->watchdog_us);
    return ECP_LEN_HELLO_REPLY;
}

size_t ecp_pack_telemetry(const ecp_telemetry_t *m, uint8_t *p)
{
    ecp_put_u32(p + 0, m->time_us);
    ecp_put_i32(p + 4, m->enc[0]);
    ecp_put_i32(p + 8, m->enc[1]);
    ecp_put_i32(p + 12, m->force_mn);
    ecp_put_u16(p + 16, m->status);
    ecp_put_u16(p + 18, m->faults);
    ecp_put_u16(p + 20, m->cmd_seq);
    p[22] = m->cmd_lag;
    p[23] = m->inputs;
    ecp_put_u16(p + 24, m->rx_bad);
    ecp_put_u16(p + 26, 0u);
    return ECP_LEN_TELEMETRY;
}

size_t ecp_pack_fault(const ecp_fault_t *m, uint8_t *p)
{
    ecp_put_u32(p + 0, m->time_us);
    ecp_put_u16(p + 4, m->faults);
    ecp_put_u16(p + 6, m->new_faults);
    ecp_put_u16(p + 8, m->status);
    ecp_put_u16(p + 10, m->sample);
    return ECP_LEN_FAULT;
}

size_t ecp_pack_ack(const ecp_ack_t *m, uint8_t *p)
{
    p[0] = m->type;
    p[1] = m->code;
    ecp_put_u16(p + 2, m->seq);
    return ECP_LEN_ACK;
}

/* ---- unpack -------------------------------------------------------------------------- */

int ecp_unpack_hello(const uint8_t *p, size_t n, ecp_hello_t *m)
{
    if (n != ECP_LEN_HELLO || ecp_get_u16(p + 2) != 0u) {
        return -1;
    }
    m->proto_major = p[0];
    m->proto_minor = p[1];
    return 0;
}

int ecp_unpack_force_command(const uint8_t *p, size_t n, ecp_force_command_t *m)
{
    if (n != ECP_LEN_FORCE_COMMAND || (p[6] & (uint8_t)~ECP_CMD_ENABLE) != 0u || p[7] != 0u) {
        return -1;
    }
    m->force_mn = ecp_get_i32(p + 0);
    m->answers = ecp_get_u16(p + 4);
    m->flags = p[6];
    return 0;
}

int ecp_unpack_config(const uint8_t *p, size_t n, ecp_config_t *m)
{
    if (n != ECP_LEN_CONFIG || (ecp_get_u16(p + 24) & (uint16_t)~ECP_CFG_TRAVEL_LIMITS) != 0u) {
        return -1;
    }
    m->watchdog_us = ecp_get_u32(p + 0);
    m->force_limit_mn = ecp_get_i32(p + 4);
    m->travel_min[0] = ecp_get_i32(p + 8);
    m->travel_max[0] = ecp_get_i32(p + 12);
    m->travel_min[1] = ecp_get_i32(p + 16);
    m->travel_max[1] = ecp_get_i32(p + 20);
    m->flags = ecp_get_u16(p + 24);
    m->enc_jump_max = ecp_get_u16(p + 26);
    return 0;
}

int ecp_unpack_clear_fault(const uint8_t *p, size_t n, ecp_clear_fault_t *m)
{
    if (n != ECP_LEN_CLEAR_FAULT || ecp_get_u16(p + 2) != 0u) {
        return -1;
    }
    m->mask = ecp_get_u16(p + 0);
    return 0;
}

int ecp_unpack_zero(const uint8_t *p, size_t n, ecp_zero_t *m)
{
    if (n != ECP_LEN_ZERO || (p[0] & (uint8_t)~(ECP_ZERO_ENC1 | ECP_ZERO_ENC2)) != 0u || p[1] != 0u || ecp_get_u16(p + 2) != 0u) {
        return -1;
    }
    m->mask = p[0];
    return 0;
}

int ecp_unpack_hello_reply(const uint8_t *p, size_t n, ecp_hello_reply_t *m)
{
    if (n != ECP_LEN_HELLO_REPLY) {
        return -1;
    }
    m->proto_major = p[0];
    m->proto_minor = p[1];
    m->fw_major = p[2];
    m->fw_minor = p[3];
    m->fw_patch = p[4];
    m->dac_bits = p[5];
    m->caps = ecp_get_u16(p + 6);
    m->sample_period_us = ecp_get_u32(p + 8);
    m->counts_per_m[0] = ecp_get_f32(p + 12);
    m->counts_per_m[1] = ecp_get_f32(p + 16);
    m->force_limit_max_mn = ecp_get_i32(p + 20);
    m->force_limit_mn = ecp_get_i32(p + 24);
    m->dac_full_scale_mn = ecp_get_i32(p + 28);
    m->watchdog_min_us = ecp_get_u32(p + 32);
    m->watchdog_max_us = ecp_get_u32(p + 36);
    m->watchdog_us = ecp_get_u32(p + 40);
    return (m->caps & (uint16_t)~ECP_CAP_KNOWN_MASK) != 0u ? ECP_UNPACK_UNDEFINED_BITS : 0;
}

int ecp_unpack_telemetry(const uint8_t *p, size_t n, ecp_telemetry_t *m)
{
    if (n != ECP_LEN_TELEMETRY || ecp_get_u16(p + 26) != 0u) {
        return -1;
    }
    m->time_us = ecp_get_u32(p + 0);
    m->enc[0] = ecp_get_i32(p + 4);
    m->enc[1] = ecp_get_i32(p + 8);
    m->force_mn = ecp_get_i32(p + 12);
    m->status = ecp_get_u16(p + 16);
    m->faults = ecp_get_u16(p + 18);
    m->cmd_seq = ecp_get_u16(p + 20);
    m->cmd_lag = p[22];
    m->inputs = p[23];
    m->rx_bad = ecp_get_u16(p + 24);
    if ((m->status & (uint16_t)~ECP_ST_KNOWN_MASK) != 0u || (m->faults & (uint16_t)~ECP_FLT_KNOWN_MASK) != 0u ||
        (m->inputs & (uint8_t)~ECP_IN_KNOWN_MASK) != 0u) {
        return ECP_UNPACK_UNDEFINED_BITS;
    }
    return 0;
}

int ecp_unpack_fault(const uint8_t *p, size_t n, ecp_fault_t *m)
{
    if (n != ECP_LEN_FAULT) {
        return -1;
    }
    m->time_us = ecp_get_u32(p + 0);
    m->faults = ecp_get_u16(p + 4);
    m->new_faults = ecp_get_u16(p + 6);
    m->status = ecp_get_u16(p + 8);
    m->sample = ecp_get_u16(p + 10);
    if (((m->faults | m->new_faults) & (uint16_t)~ECP_FLT_KNOWN_MASK) != 0u || (m->status & (uint16_t)~ECP_ST_KNOWN_MASK) != 0u) {
        return ECP_UNPACK_UNDEFINED_BITS;
    }
    return 0;
}

int ecp_unpack_ack(const uint8_t *p, size_t n, ecp_ack_t *m)
{
    if (n != ECP_LEN_ACK) {
        return -1;
    }
    m->type = p[0];
    m->code = p[1];
    m->seq = ecp_get_u16(p + 2);
    return 0;
}

/* ---- frames -------------------------------------------------------------------------- */

size_t ecp_frame_encode(uint8_t type, uint16_t seq, const uint8_t *payload, size_t plen, uint8_t *out, size_t cap)
{
    uint8_t raw[ECP_MAX_RAW];
    size_t rawlen;
    size_t enc;
    uint32_t crc;

    if (plen > ECP_MAX_PAYLOAD) {
        return 0;
    }
    raw[0] = type;
    raw[1] = 0u;
    ecp_put_u16(raw + 2, seq);
    if (plen > 0u) {
        memcpy(raw + ECP_HEADER_LEN, payload, plen);
    }
    rawlen = ECP_HEADER_LEN + plen;
    crc = ecp_crc32c(raw, rawlen);
    ecp_put_u32(raw + rawlen, crc);
    rawlen += ECP_CRC_LEN;
    if (cap < 2u) {
        return 0;
    }
    enc = ecp_cobs_encode(raw, rawlen, out, cap - 1u);
    if (enc == 0u) {
        return 0;
    }
    out[enc] = 0u;
    return enc + 1u;
}

ecp_frame_status_t ecp_frame_decode(uint8_t *buf, size_t n, ecp_frame_t *f)
{
    size_t len = 0;
    int expect;

    if (n > ECP_MAX_ENCODED) {
        return ECP_FRAME_ERR_OVERSIZE;
    }
    if (ecp_cobs_decode(buf, n, buf, n, &len) != ECP_COBS_OK) {
        return ECP_FRAME_ERR_COBS;
    }
    if (len < ECP_HEADER_LEN + ECP_CRC_LEN) {
        return ECP_FRAME_ERR_SHORT;
    }
    if (len > ECP_MAX_RAW) {
        return ECP_FRAME_ERR_OVERSIZE;
    }
    if (ecp_crc32c(buf, len - ECP_CRC_LEN) != ecp_get_u32(buf + len - ECP_CRC_LEN)) {
        return ECP_FRAME_ERR_CRC;
    }
    f->type = buf[0];
    f->seq = ecp_get_u16(buf + 2);
    f->payload = buf + ECP_HEADER_LEN;
    f->len = len - ECP_HEADER_LEN - ECP_CRC_LEN;
    if (buf[1] != 0u) {
        return ECP_FRAME_ERR_HEADER;
    }
    expect = ecp_payload_len(f->type);
    if (expect < 0) {
        return ECP_FRAME_ERR_TYPE;
    }
    if ((size_t)expect != f->len) {
        return ECP_FRAME_ERR_LENGTH;
    }
    return ECP_FRAME_OK;
}

void ecp_deframer_reset(ecp_deframer_t *d)
{
    d->len = 0;
    d->overflow = 0;
}

ecp_deframe_result_t ecp_deframer_push(ecp_deframer_t *d, uint8_t byte, uint8_t **block, size_t *n)
{
    if (byte == 0u) {
        ecp_deframe_result_t r;
        if (d->overflow) {
            r = ECP_DEFRAME_OVERSIZE;
        } else if (d->len == 0u) {
            r = ECP_DEFRAME_EMPTY;
        } else {
            *block = d->buf;
            *n = d->len;
            r = ECP_DEFRAME_BLOCK;
        }
        d->len = 0;
        d->overflow = 0;
        return r;
    }
    if (d->overflow) {
        return ECP_DEFRAME_MORE;
    }
    if (d->len >= sizeof d->buf) {
        d->overflow = 1;
        return ECP_DEFRAME_MORE;
    }
    d->buf[d->len++] = byte;
    return ECP_DEFRAME_MORE;
}
