/* proto_can.c - CAN frame pack/unpack, see proto_can.h and firmware_bridge/ecp210.dbc. */
#include "proto_can.h"

#include "ecp_wire.h"

static void frame_init(ecp_can_frame_t *f, uint16_t id, uint8_t dlc)
{
    memset(f, 0, sizeof *f);
    f->id = id;
    f->dlc = dlc;
}

static int32_t sat_i24(int32_t v)
{
    return v > ECP_CAN_ENC_MAX ? ECP_CAN_ENC_MAX : (v < ECP_CAN_ENC_MIN ? ECP_CAN_ENC_MIN : v);
}

static int16_t sat_i16(int32_t v)
{
    return (int16_t)(v > INT16_MAX ? INT16_MAX : (v < -INT16_MAX ? -INT16_MAX : v));
}

void ecp_can_pack_force_cmd(const ecp_force_command_t *m, uint8_t seq, ecp_can_frame_t *f)
{
    frame_init(f, ECP_CAN_ID_FORCE_CMD, ECP_CAN_DLC_FORCE_CMD);
    ecp_put_i16(f->data + 0, sat_i16(m->force_mn));
    f->data[2] = seq;
    f->data[3] = (uint8_t)(m->answers & 0xFFu);
    f->data[4] = m->flags;
}

int ecp_can_unpack_force_cmd(const ecp_can_frame_t *f, ecp_force_command_t *m, uint8_t *seq)
{
    if (f->id != ECP_CAN_ID_FORCE_CMD || f->dlc != ECP_CAN_DLC_FORCE_CMD || (f->data[4] & (uint8_t)~ECP_CMD_ENABLE) != 0u) {
        return -1;
    }
    m->force_mn = ecp_get_i16(f->data + 0);
    *seq = f->data[2];
    m->answers = f->data[3];
    m->flags = f->data[4];
    return 0;
}

void ecp_can_pack_telem(const ecp_telemetry_t *m, uint8_t seq, ecp_can_frame_t *a, ecp_can_frame_t *b)
{
    frame_init(a, ECP_CAN_ID_TELEM_A, ECP_CAN_DLC_TELEM);
    ecp_put_i24(a->data + 0, sat_i24(m->enc[0]));
    ecp_put_i24(a->data + 3, sat_i24(m->enc[1]));
    a->data[6] = (uint8_t)(m->cmd_seq & 0xFFu);
    a->data[7] = seq;
    frame_init(b, ECP_CAN_ID_TELEM_B, ECP_CAN_DLC_TELEM);
    ecp_put_u24(b->data + 0, m->time_us & 0xFFFFFFu);
    b->data[3] = (uint8_t)(m->status & 0xFFu);
    b->data[4] = (uint8_t)(m->faults & 0xFFu);
    ecp_put_i16(b->data + 5, sat_i16(m->force_mn));
    b->data[7] = seq;
}

int ecp_can_unpack_telem_a(const ecp_can_frame_t *f, int32_t enc[2], uint8_t *cmd_seq, uint8_t *seq)
{
    if (f->id != ECP_CAN_ID_TELEM_A || f->dlc != ECP_CAN_DLC_TELEM) {
        return -1;
    }
    enc[0] = ecp_get_i24(f->data + 0);
    enc[1] = ecp_get_i24(f->data + 3);
    *cmd_seq = f->data[6];
    *seq = f->data[7];
    return 0;
}

int ecp_can_unpack_telem_b(const ecp_can_frame_t *f, uint32_t *time_us24, uint8_t *status, uint8_t *faults, int16_t *force_mn, uint8_t *seq)
{
    if (f->id != ECP_CAN_ID_TELEM_B || f->dlc != ECP_CAN_DLC_TELEM) {
        return -1;
    }
    *time_us24 = ecp_get_u24(f->data + 0);
    *status = f->data[3];
    *faults = f->data[4];
    *force_mn = ecp_get_i16(f->data + 5);
    *seq = f->data[7];
    return 0;
}

void ecp_can_pack_control(uint8_t op, uint8_t seq, uint16_t arg, ecp_can_frame_t *f)
{
    frame_init(f, ECP_CAN_ID_CONTROL, ECP_CAN_DLC_CONTROL);
    f->data[0] = op;
    f->data[1] = seq;
    ecp_put_u16(f->data + 2, arg);
}

int ecp_can_unpack_control(const ecp_can_frame_t *f, uint8_t *op, uint8_t *seq, uint16_t *arg)
{
    uint16_t a;
    if (f->id != ECP_CAN_ID_CONTROL || f->dlc != ECP_CAN_DLC_CONTROL) {
        return -1;
    }
    a = ecp_get_u16(f->data + 2);
    switch (f->data[0]) {
    case ECP_CAN_OP_HELLO:
    case ECP_CAN_OP_CLEAR_FAULT:
    case ECP_CAN_OP_ZERO:
        break;
    default:
        return -1;
    }
    *op = f->data[0];
    *seq = f->data[1];
    *arg = a;
    if (*op == ECP_CAN_OP_ZERO && (a & (uint16_t)~(ECP_ZERO_ENC1 | ECP_ZERO_ENC2)) != 0u) {
        return ECP_UNPACK_UNDEFINED_BITS;
    }
    return 0;
}

void ecp_can_pack_config(uint8_t page, uint32_t value, ecp_can_frame_t *f)
{
    frame_init(f, ECP_CAN_ID_CONFIG, ECP_CAN_DLC_CONFIG);
    f->data[0] = page;
    ecp_put_u32(f->data + 1, value);
}

int ecp_can_config_value_ok(uint8_t page, uint32_t value)
{
    switch (page) {
    case ECP_CAN_CFG_COMMIT: return value == 0u;
    case ECP_CAN_CFG_FLAGS: return (value & ~(uint32_t)ECP_CFG_TRAVEL_LIMITS) == 0u;
    case ECP_CAN_CFG_ENC_JUMP_MAX: return value <= 0xFFFFu;
    case ECP_CAN_CFG_WATCHDOG_US:
    case ECP_CAN_CFG_FORCE_LIMIT_MN:
    case ECP_CAN_CFG_TRAVEL_MIN1:
    case ECP_CAN_CFG_TRAVEL_MAX1:
    case ECP_CAN_CFG_TRAVEL_MIN2:
    case ECP_CAN_CFG_TRAVEL_MAX2: return 1; /* 32-bit fields: every value fits */
    default: return 0;
    }
}

int ecp_can_unpack_config(const ecp_can_frame_t *f, uint8_t *page, uint32_t *value)
{
    if (f->id != ECP_CAN_ID_CONFIG || f->dlc != ECP_CAN_DLC_CONFIG || f->data[0] >= ECP_CAN_CFG_PAGES) {
        return -1;
    }
    *page = f->data[0];
    *value = ecp_get_u32(f->data + 1);
    return ecp_can_config_value_ok(*page, *value) ? 0 : ECP_UNPACK_UNDEFINED_BITS;
}

void ecp_can_pack_ack(uint8_t kind, uint8_t code, uint8_t ref, ecp_can_frame_t *f)
{
    frame_init(f, ECP_CAN_ID_ACK, ECP_CAN_DLC_ACK);
    f->data[0] = kind;
    f->data[1] = code;
    f->data[2] = ref;
}

int ecp_can_unpack_ack(const ecp_can_frame_t *f, uint8_t *kind, uint8_t *code, uint8_t *ref)
{
    if (f->id != ECP_CAN_ID_ACK || f->dlc != ECP_CAN_DLC_ACK) {
        return -1;
    }
    *kind = f->data[0];
    *code = f->data[1];
    *ref = f->data[2];
    return 0;
}

void ecp_can_pack_fault(uint16_t faults, uint16_t new_faults, uint8_t sample, ecp_can_frame_t *f)
{
    frame_init(f, ECP_CAN_ID_FAULT, ECP_CAN_DLC_FAULT);
    ecp_put_u16(f->data + 0, faults);
    ecp_put_u16(f->data + 2, new_faults);
    f->data[4] = sample;
}

int ecp_can_unpack_fault(const ecp_can_frame_t *f, uint16_t *faults, uint16_t *new_faults, uint8_t *sample)
{
    if (f->id != ECP_CAN_ID_FAULT || f->dlc != ECP_CAN_DLC_FAULT) {
        return -1;
    }
    *faults = ecp_get_u16(f->data + 0);
    *new_faults = ecp_get_u16(f->data + 2);
    *sample = f->data[4];
    return ((*faults | *new_faults) & (uint16_t)~ECP_FLT_KNOWN_MASK) != 0u ? ECP_UNPACK_UNDEFINED_BITS : 0;
}

void ecp_can_pack_estop(uint8_t reason, ecp_can_frame_t *f)
{
    frame_init(f, ECP_CAN_ID_ESTOP, ECP_CAN_DLC_ESTOP);
    f->data[0] = reason;
}

int ecp_can_pack_info(const ecp_hello_reply_t *m, uint8_t page, ecp_can_frame_t *f)
{
    uint8_t *v;
    frame_init(f, ECP_CAN_ID_INFO, ECP_CAN_DLC_INFO);
    f->data[0] = page;
    v = f->data + 1;
    switch (page) {
    case ECP_CAN_INFO_VERSIONS:
        v[0] = m->proto_major;
        v[1] = m->proto_minor;
        v[2] = m->fw_major;
        v[3] = m->fw_minor;
        break;
    case ECP_CAN_INFO_BOARD:
        v[0] = m->fw_patch;
        v[1] = m->dac_bits;
        ecp_put_u16(v + 2, m->caps);
        break;
    case ECP_CAN_INFO_SAMPLE_PERIOD_US: ecp_put_u32(v, m->sample_period_us); break;
    case ECP_CAN_INFO_COUNTS_PER_M1: ecp_put_f32(v, m->counts_per_m[0]); break;
    case ECP_CAN_INFO_COUNTS_PER_M2: ecp_put_f32(v, m->counts_per_m[1]); break;
    case ECP_CAN_INFO_FORCE_LIMIT_MAX_MN: ecp_put_i32(v, m->force_limit_max_mn); break;
    case ECP_CAN_INFO_FORCE_LIMIT_MN: ecp_put_i32(v, m->force_limit_mn); break;
    case ECP_CAN_INFO_DAC_FULL_SCALE_MN: ecp_put_i32(v, m->dac_full_scale_mn); break;
    case ECP_CAN_INFO_WATCHDOG_MIN_US: ecp_put_u32(v, m->watchdog_min_us); break;
    case ECP_CAN_INFO_WATCHDOG_MAX_US: ecp_put_u32(v, m->watchdog_max_us); break;
    case ECP_CAN_INFO_WATCHDOG_US: ecp_put_u32(v, m->watchdog_us); break;
    default: return -1;
    }
    return 0;
}

int ecp_can_unpack_info(const ecp_can_frame_t *f, ecp_hello_reply_t *m)
{
    const uint8_t *v = f->data + 1;
    if (f->id != ECP_CAN_ID_INFO || f->dlc != ECP_CAN_DLC_INFO) {
        return -1;
    }
    switch (f->data[0]) {
    case ECP_CAN_INFO_VERSIONS:
        m->proto_major = v[0];
        m->proto_minor = v[1];
        m->fw_major = v[2];
        m->fw_minor = v[3];
        break;
    case ECP_CAN_INFO_BOARD:
        m->fw_patch = v[0];
        m->dac_bits = v[1];
        m->caps = ecp_get_u16(v + 2);
        break;
    case ECP_CAN_INFO_SAMPLE_PERIOD_US: m->sample_period_us = ecp_get_u32(v); break;
    case ECP_CAN_INFO_COUNTS_PER_M1: m->counts_per_m[0] = ecp_get_f32(v); break;
    case ECP_CAN_INFO_COUNTS_PER_M2: m->counts_per_m[1] = ecp_get_f32(v); break;
    case ECP_CAN_INFO_FORCE_LIMIT_MAX_MN: m->force_limit_max_mn = ecp_get_i32(v); break;
    case ECP_CAN_INFO_FORCE_LIMIT_MN: m->force_limit_mn = ecp_get_i32(v); break;
    case ECP_CAN_INFO_DAC_FULL_SCALE_MN: m->dac_full_scale_mn = ecp_get_i32(v); break;
    case ECP_CAN_INFO_WATCHDOG_MIN_US: m->watchdog_min_us = ecp_get_u32(v); break;
    case ECP_CAN_INFO_WATCHDOG_MAX_US: m->watchdog_max_us = ecp_get_u32(v); break;
    case ECP_CAN_INFO_WATCHDOG_US: m->watchdog_us = ecp_get_u32(v); break;
    default: return -1;
    }
    return (int)f->data[0];
}
