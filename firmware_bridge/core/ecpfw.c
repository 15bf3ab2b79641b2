/* ecpfw.c - ECP-210 board firmware core: command handling, watchdog, limits, telemetry.
 * See ecpfw.h for the API and docs/protocol.md for the protocol and the board behaviour. */
#include "ecpfw.h"

#include <string.h>

#include "ecp_compiler.h"
#include "ecp_wire.h"

/* The buffers and the counters that index them fit each other. */
ECP_STATIC_ASSERT(ECPFW_TX_RING <= 0xFFFFu, tx_ring_indexed_by_uint16);   /* tx_head, tx_len */
ECP_STATIC_ASSERT(ECPFW_TX_RING >= 1u + ECP_MAX_WIRE, tx_ring_holds_a_frame); /* + leading 0x00 */
ECP_STATIC_ASSERT(ECPFW_CAN_TXQ <= 0xFFu, can_queue_indexed_by_uint8);    /* can_q_head, can_q_len */
ECP_STATIC_ASSERT(ECP_CAN_INFO_PAGES <= 0xFFu, info_pages_counted_by_uint8); /* can_info_next */
ECP_STATIC_ASSERT(ECP_LEN_HELLO_REPLY <= ECP_MAX_PAYLOAD, hello_reply_fits_a_frame);
ECP_STATIC_ASSERT(ECP_LEN_TELEMETRY <= ECP_MAX_PAYLOAD, telemetry_fits_a_frame);
ECP_STATIC_ASSERT(ECP_LEN_CONFIG <= ECP_MAX_PAYLOAD, config_fits_a_frame);

#define LSW_POS_MASK (ECP_IN_LSW1_POS | ECP_IN_LSW2_POS)
#define LSW_NEG_MASK (ECP_IN_LSW1_NEG | ECP_IN_LSW2_NEG)
#define LSW_ANY_MASK (LSW_POS_MASK | LSW_NEG_MASK)
#define LINK_BIT(link) ((uint8_t)(1u << (link)))

/* ---- small helpers ------------------------------------------------------------------- */

static uint16_t dac_mid(const ecpfw_board_t *b)
{
    return (uint16_t)(1u << (b->dac_bits - 1u));
}

static uint16_t dac_code_for(const ecpfw_board_t *b, int32_t f_mn)
{
    int64_t mid = (int64_t)1 << (b->dac_bits - 1u);
    int64_t span = mid - 1;
    int64_t fs = b->dac_full_scale_mn;
    int64_t num = (int64_t)f_mn * span;
    int64_t q = num >= 0 ? (num + fs / 2) / fs : -((-num + fs / 2) / fs);
    int64_t code = mid + q;
    if (code < 0) {
        code = 0;
    } else if (code > 2 * mid - 1) {
        code = 2 * mid - 1;
    }
    return (uint16_t)code;
}

static void output_zero(ecpfw_ctx_t *ctx)
{
    ctx->force_out_mn = 0;
    ctx->dac_code = dac_mid(&ctx->board);
}

static void set_enabled(ecpfw_ctx_t *ctx, uint8_t on)
{
    if (on && !ctx->enabled) {
        ctx->events |= ECPFW_EV_ENABLED;
    } else if (!on && ctx->enabled) {
        ctx->events |= ECPFW_EV_DISABLED;
    }
    ctx->enabled = on;
    if (!on) {
        output_zero(ctx);
    }
}

static void latch(ecpfw_ctx_t *ctx, uint16_t bits)
{
    if ((bits & (uint16_t)~ctx->faults) != 0u) {
        ctx->events |= ECPFW_EV_FAULT;
    }
    ctx->faults |= bits;
    if ((bits & ECP_FLT_DISABLING_MASK) != 0u) {
        set_enabled(ctx, 0); /* zero at once, not at the next tick */
    }
}

static uint16_t compose_status(const ecpfw_ctx_t *ctx)
{
    uint16_t st = ctx->tick_status;
    if (ctx->enabled) {
        st |= ECP_ST_ENABLED;
    } else {
        st &= (uint16_t)~(ECP_ST_CLAMPED | ECP_ST_LIMIT_BLOCK);
    }
    if (ctx->session != 0u) {
        st |= ECP_ST_SESSION;
    }
    if (ctx->enable_refused) {
        st |= ECP_ST_ENABLE_REFUSED;
    }
    if ((ctx->faults & ECP_FLT_DISABLING_MASK) != 0u) {
        st |= ECP_ST_FAULT;
    }
    if ((ctx->faults & ECP_FLT_WARNING_MASK) != 0u) {
        st |= ECP_ST_WARNING;
    }
    if (ctx->configured) {
        st |= ECP_ST_CONFIGURED;
    }
    return st;
}

/* Faults whose cause is still present right now (cannot be cleared). */
static uint16_t persistent_faults(const ecpfw_ctx_t *ctx)
{
    uint16_t p = 0;
    uint8_t in = ctx->inputs;
    if (in & ECP_IN_AMP_FAULT) {
        p |= ECP_FLT_AMP_FAULT;
    }
    if (in & ECP_IN_ESTOP) {
        p |= ECP_FLT_ESTOP;
    }
    if ((in & (ECP_IN_LSW1_NEG | ECP_IN_LSW1_POS)) == (ECP_IN_LSW1_NEG | ECP_IN_LSW1_POS) ||
        (in & (ECP_IN_LSW2_NEG | ECP_IN_LSW2_POS)) == (ECP_IN_LSW2_NEG | ECP_IN_LSW2_POS)) {
        p |= ECP_FLT_LSW_WIRING;
    }
    if (ctx->enc[0].saturated || ctx->enc[1].saturated) {
        p |= ECP_FLT_ENC_RANGE;
    }
    return p;
}

/* ---- serial TX ----------------------------------------------------------------------- */

static void tx_queue(ecpfw_ctx_t *ctx, uint8_t type, uint16_t seq, const uint8_t *payload, size_t plen)
{
    /* A leading 0x00 ends whatever line noise preceded the frame, so a noise byte costs at most
     * that noise, never the next frame (docs/protocol.md, framing). */
    uint8_t wire[1u + ECP_MAX_WIRE];
    size_t n = ecp_frame_encode(type, seq, payload, plen, wire + 1, sizeof wire - 1u);
    size_t i;
    size_t pos;
    if (n == 0u || n + 1u > ECPFW_TX_RING - ctx->tx_len) {
        ctx->stats.tx_dropped++;
        return;
    }
    wire[0] = 0u;
    n += 1u;
    pos = ((size_t)ctx->tx_head + ctx->tx_len) % ECPFW_TX_RING;
    for (i = 0; i < n; ++i) {
        ctx->tx[pos] = wire[i];
        pos = (pos + 1u) % ECPFW_TX_RING;
    }
    ctx->tx_len = (uint16_t)(ctx->tx_len + n);
    ctx->stats.tx_frames++;
}

static void tx_event(ecpfw_ctx_t *ctx, uint8_t type, const uint8_t *payload, size_t plen)
{
    tx_queue(ctx, type, ctx->event_seq, payload, plen);
    ctx->event_seq++;
}

static void tx_ack(ecpfw_ctx_t *ctx, uint8_t type, uint16_t seq, uint8_t code)
{
    uint8_t p[ECP_LEN_ACK];
    ecp_ack_t a;
    a.type = type;
    a.code = code;
    a.seq = seq;
    ecp_pack_ack(&a, p);
    if (code != ECP_ACK_OK) {
        ctx->stats.nacks++;
    }
    tx_event(ctx, code == ECP_ACK_OK ? ECP_MSG_ACK : ECP_MSG_NACK, p, sizeof p);
}

/* ---- CAN TX -------------------------------------------------------------------------- */

static void can_queue(ecpfw_ctx_t *ctx, const ecp_can_frame_t *f)
{
    if (ctx->can_q_len >= ECPFW_CAN_TXQ) {
        ctx->stats.can_tx_dropped++;
        return;
    }
    ctx->can_q[(ctx->can_q_head + ctx->can_q_len) % ECPFW_CAN_TXQ] = *f;
    ctx->can_q_len++;
}

static void can_ack(ecpfw_ctx_t *ctx, uint8_t kind, uint8_t code, uint8_t ref)
{
    ecp_can_frame_t f;
    ecp_can_pack_ack(kind, code, ref, &f);
    if (code != ECP_ACK_OK) {
        ctx->stats.nacks++;
    }
    can_queue(ctx, &f);
}

/* ---- shared request handling (both links) ------------------------------------------- */

static void hello_reply_fill(const ecpfw_ctx_t *ctx, ecp_hello_reply_t *r)
{
    const ecpfw_board_t *b = &ctx->board;
    r->proto_major = ECP_PROTO_MAJOR;
    r->proto_minor = ECP_PROTO_MINOR;
    r->fw_major = b->fw_version[0];
    r->fw_minor = b->fw_version[1];
    r->fw_patch = b->fw_version[2];
    r->dac_bits = b->dac_bits;
    r->caps = b->caps;
    r->sample_period_us = b->sample_period_us;
    r->counts_per_m[0] = b->counts_per_m[0];
    r->counts_per_m[1] = b->counts_per_m[1];
    r->force_limit_max_mn = b->force_limit_max_mn;
    r->force_limit_mn = ctx->cfg.force_limit_mn;
    r->dac_full_scale_mn = b->dac_full_scale_mn;
    r->watchdog_min_us = b->watchdog_min_us;
    r->watchdog_max_us = b->watchdog_max_us;
    r->watchdog_us = ctx->cfg.watchdog_us;
}

/* HELLO: (re)start a session on the link. Returns 1 if the version is compatible. */
static int do_hello(ecpfw_ctx_t *ctx, unsigned link, uint8_t major)
{
    set_enabled(ctx, 0); /* a new session starts disabled */
    ctx->have_seq &= (uint8_t)~LINK_BIT(link);
    ctx->cmd_valid = 0;  /* cmd_lag reads 255 (none) until this session's first command */
    ctx->events |= ECPFW_EV_HELLO;
    if (major != ECP_PROTO_MAJOR) {
        ctx->session &= (uint8_t)~LINK_BIT(link);
        return 0;
    }
    ctx->session |= LINK_BIT(link);
    return 1;
}

static uint8_t do_config(ecpfw_ctx_t *ctx, const ecp_config_t *c)
{
    if (ctx->enabled) {
        return ECP_NACK_BUSY;
    }
    if (ecpfw_config_check(&ctx->board, c) != 0) {
        return ECP_NACK_BAD_VALUE;
    }
    ctx->cfg = *c;
    ctx->cfg_staged = *c;
    ctx->configured = 1;
    ctx->stats.configs++;
    ctx->events |= ECPFW_EV_CONFIG;
    return ECP_ACK_OK;
}

static uint8_t do_clear(ecpfw_ctx_t *ctx, uint16_t mask)
{
    uint16_t sel = ctx->faults & mask;
    uint16_t keep = sel & persistent_faults(ctx);
    uint16_t clear = (uint16_t)(sel & (uint16_t)~keep);
    if (clear != 0u) {
        ctx->events |= ECPFW_EV_CLEARED;
    }
    ctx->faults &= (uint16_t)~clear;
    ctx->faults_reported &= ctx->faults;
    ctx->enable_refused = 0;
    return keep != 0u ? ECP_NACK_STILL_ACTIVE : ECP_ACK_OK;
}

static uint8_t do_zero(ecpfw_ctx_t *ctx, uint8_t mask)
{
    if (ctx->enabled) {
        return ECP_NACK_BUSY;
    }
    if (mask & ECP_ZERO_ENC1) {
        ecp_encoder_zero(&ctx->enc[0]);
    }
    if (mask & ECP_ZERO_ENC2) {
        ecp_encoder_zero(&ctx->enc[1]);
    }
    ctx->events |= ECPFW_EV_ZERO;
    return ECP_ACK_OK;
}

static void do_estop(ecpfw_ctx_t *ctx)
{
    ctx->stats.estops++;
    ctx->events |= ECPFW_EV_ESTOP;
    latch(ctx, ECP_FLT_ESTOP);
}

/* A decoded force command from either link; seq_mod is 2^16 (serial) or 2^8 (CAN). */
static void do_command(ecpfw_ctx_t *ctx, unsigned link, const ecp_force_command_t *m, uint16_t seq, uint32_t seq_mod)
{
    uint8_t bit = LINK_BIT(link);
    if (ctx->have_seq & bit) {
        uint32_t gap = ((uint32_t)seq - ctx->last_seq[link] + seq_mod) % seq_mod;
        if (gap == 0u) {
            ctx->stats.rx_dup_cmd++;
            return;
        }
        ctx->stats.cmd_gaps += gap - 1u;
    }
    ctx->have_seq |= bit;
    ctx->last_seq[link] = seq;
    if (ctx->cmd_fresh) {
        ctx->stats.cmd_superseded++;
    }
    ctx->cmd_force_mn = m->force_mn;
    ctx->cmd_answers = m->answers;
    ctx->cmd_flags = m->flags;
    ctx->cmd_seq = seq;
    ctx->cmd_link = (uint8_t)link;
    ctx->cmd_fresh = 1;
    ctx->cmd_valid = 1;
}

/* ---- serial RX ----------------------------------------------------------------------- */

static void count_bad_frame(ecpfw_ctx_t *ctx, ecp_frame_status_t st)
{
    ctx->stats.rx_bad++;
    switch (st) {
    case ECP_FRAME_ERR_COBS: ctx->stats.rx_bad_cobs++; break;
    case ECP_FRAME_ERR_SHORT: ctx->stats.rx_bad_short++; break;
    case ECP_FRAME_ERR_OVERSIZE: ctx->stats.rx_bad_oversize++; break;
    case ECP_FRAME_ERR_CRC: ctx->stats.rx_bad_crc++; break;
    case ECP_FRAME_ERR_HEADER: ctx->stats.rx_bad_header++; break;
    case ECP_FRAME_ERR_TYPE: ctx->stats.rx_bad_type++; break;
    case ECP_FRAME_ERR_LENGTH: ctx->stats.rx_bad_length++; break;
    case ECP_FRAME_OK: break;
    }
}

/* A CRC-valid frame that is malformed. Board->host types (bit 7) are never answered, so that
 * a TX->RX loopback or a second board on the line cannot start a NACK storm. */
static void reject_valid_crc(ecpfw_ctx_t *ctx, ecp_frame_status_t st, const ecp_frame_t *f)
{
    count_bad_frame(ctx, st);
    if ((f->type & 0x80u) == 0u) {
        tx_ack(ctx, f->type, f->seq, st == ECP_FRAME_ERR_TYPE ? ECP_NACK_UNKNOWN_TYPE : ECP_NACK_MALFORMED);
    }
}

/* Returns 1 if the frame was accepted. */
static int handle_frame(ecpfw_ctx_t *ctx, uint8_t *block, size_t n)
{
    ecp_frame_t f;
    ecp_frame_status_t st = ecp_frame_decode(block, n, &f);
    int bad = 0;

    if (st == ECP_FRAME_ERR_TYPE || st == ECP_FRAME_ERR_LENGTH) {
        reject_valid_crc(ctx, st, &f);
        return 0;
    }
    if (st != ECP_FRAME_OK) {
        count_bad_frame(ctx, st);
        return 0;
    }
    switch (f.type) {
    case ECP_MSG_HELLO: {
        ecp_hello_t h;
        uint8_t p[ECP_LEN_HELLO_REPLY];
        ecp_hello_reply_t r;
        int compatible;
        if (ecp_unpack_hello(f.payload, f.len, &h) != 0) {
            bad = 1;
            break;
        }
        ctx->stats.rx_frames++;
        compatible = do_hello(ctx, ECPFW_LINK_SERIAL, h.proto_major);
        hello_reply_fill(ctx, &r);
        ecp_pack_hello_reply(&r, p);
        tx_event(ctx, ECP_MSG_HELLO_REPLY, p, sizeof p); /* the reply first: it names our version */
        if (!compatible) {
            tx_ack(ctx, f.type, f.seq, ECP_NACK_VERSION);
        }
        return 1;
    }
    case ECP_MSG_FORCE_COMMAND: {
        ecp_force_command_t m;
        if (ecp_unpack_force_command(f.payload, f.len, &m) != 0) {
            bad = 1;
            break;
        }
        ctx->stats.rx_frames++;
        do_command(ctx, ECPFW_LINK_SERIAL, &m, f.seq, 65536u);
        return 1;
    }
    case ECP_MSG_CONFIG: {
        ecp_config_t c;
        if (ecp_unpack_config(f.payload, f.len, &c) != 0) {
            bad = 1;
            break;
        }
        ctx->stats.rx_frames++;
        tx_ack(ctx, f.type, f.seq, do_config(ctx, &c));
        return 1;
    }
    case ECP_MSG_CLEAR_FAULT: {
        ecp_clear_fault_t c;
        if (ecp_unpack_clear_fault(f.payload, f.len, &c) != 0) {
            bad = 1;
            break;
        }
        ctx->stats.rx_frames++;
        tx_ack(ctx, f.type, f.seq, do_clear(ctx, c.mask));
        return 1;
    }
    case ECP_MSG_ESTOP:
        ctx->stats.rx_frames++;
        do_estop(ctx);
        tx_ack(ctx, f.type, f.seq, ECP_ACK_OK);
        return 1;
    case ECP_MSG_ZERO: {
        ecp_zero_t z;
        if (ecp_unpack_zero(f.payload, f.len, &z) != 0) {
            bad = 1;
            break;
        }
        ctx->stats.rx_frames++;
        tx_ack(ctx, f.type, f.seq, do_zero(ctx, z.mask));
        return 1;
    }
    default:
        /* a valid board->host type sent to the board: not for us */
        count_bad_frame(ctx, ECP_FRAME_ERR_TYPE);
        return 0;
    }
    if (bad) {
        reject_valid_crc(ctx, ECP_FRAME_ERR_LENGTH, &f);
    }
    return 0;
}

int ecpfw_rx_bytes(ecpfw_ctx_t *ctx, const uint8_t *buf, size_t n)
{
    int accepted = 0;
    size_t i;
    if (!ctx->initialised) {
        return 0;
    }
    for (i = 0; i < n; ++i) {
        uint8_t *block = NULL;
        size_t len = 0;
        switch (ecp_deframer_push(&ctx->rx, buf[i], &block, &len)) {
        case ECP_DEFRAME_BLOCK:
            accepted += handle_frame(ctx, block, len);
            break;
        case ECP_DEFRAME_OVERSIZE:
            count_bad_frame(ctx, ECP_FRAME_ERR_OVERSIZE);
            break;
        case ECP_DEFRAME_MORE:
        case ECP_DEFRAME_EMPTY:
            break;
        }
    }
    return accepted;
}

/* ---- CAN RX -------------------------------------------------------------------------- */

static void can_stage(ecp_config_t *c, uint8_t page, uint32_t v)
{
    switch (page) {
    case ECP_CAN_CFG_WATCHDOG_US: c->watchdog_us = v; break;
    case ECP_CAN_CFG_FORCE_LIMIT_MN: c->force_limit_mn = ecp_u32_to_i32(v); break;
    case ECP_CAN_CFG_TRAVEL_MIN1: c->travel_min[0] = ecp_u32_to_i32(v); break;
    case ECP_CAN_CFG_TRAVEL_MAX1: c->travel_max[0] = ecp_u32_to_i32(v); break;
    case ECP_CAN_CFG_TRAVEL_MIN2: c->travel_min[1] = ecp_u32_to_i32(v); break;
    case ECP_CAN_CFG_TRAVEL_MAX2: c->travel_max[1] = ecp_u32_to_i32(v); break;
    case ECP_CAN_CFG_FLAGS: c->flags = (uint16_t)(v & 0xFFFFu); break;
    case ECP_CAN_CFG_ENC_JUMP_MAX: c->enc_jump_max = (uint16_t)(v & 0xFFFFu); break;
    default: break;
    }
}

/* The serial message type a CAN CONTROL op stands for (the ACK's kind). */
static uint8_t can_op_kind(uint8_t op)
{
    switch (op) {
    case ECP_CAN_OP_HELLO: return ECP_MSG_HELLO;
    case ECP_CAN_OP_CLEAR_FAULT: return ECP_MSG_CLEAR_FAULT;
    default: return ECP_MSG_ZERO;
    }
}

static int can_bad(ecpfw_ctx_t *ctx)
{
    ctx->stats.can_rx_bad++;
    ctx->stats.rx_bad++;
    return -1;
}

int ecpfw_rx_can(ecpfw_ctx_t *ctx, uint16_t id, const uint8_t *data, uint8_t dlc)
{
    ecp_can_frame_t f;
    if (!ctx->initialised) {
        return 0;
    }
    if (id == ECP_CAN_ID_ESTOP) { /* honoured whatever the DLC and data */
        ctx->stats.can_rx_frames++;
        do_estop(ctx);
        can_ack(ctx, ECP_MSG_ESTOP, ECP_ACK_OK, 0u);
        return 1;
    }
    switch (id) {
    case ECP_CAN_ID_FORCE_CMD:
    case ECP_CAN_ID_CONTROL:
    case ECP_CAN_ID_CONFIG:
        break;
    case ECP_CAN_ID_FAULT:
    case ECP_CAN_ID_TELEM_A:
    case ECP_CAN_ID_TELEM_B:
    case ECP_CAN_ID_ACK:
    case ECP_CAN_ID_INFO:
        return can_bad(ctx); /* another node is using this board's IDs */
    default:
        ctx->stats.can_rx_ignored++;
        return 0;
    }
    if (dlc > 8u || (dlc > 0u && data == NULL)) {
        return can_bad(ctx);
    }
    memset(&f, 0, sizeof f);
    f.id = id;
    f.dlc = dlc;
    if (dlc > 0u) {
        memcpy(f.data, data, dlc);
    }
    if (id == ECP_CAN_ID_FORCE_CMD) {
        ecp_force_command_t m;
        uint8_t seq;
        if (ecp_can_unpack_force_cmd(&f, &m, &seq) != 0) {
            return can_bad(ctx);
        }
        ctx->stats.can_rx_frames++;
        do_command(ctx, ECPFW_LINK_CAN, &m, seq, 256u);
        return 1;
    }
    if (id == ECP_CAN_ID_CONTROL) {
        uint8_t op, seq;
        uint16_t arg;
        int r = ecp_can_unpack_control(&f, &op, &seq, &arg);
        if (r < 0) {
            return can_bad(ctx);
        }
        if (r != 0) { /* a known op with an argument it cannot take: refused, never acted upon */
            can_ack(ctx, can_op_kind(op), ECP_NACK_MALFORMED, seq);
            return can_bad(ctx);
        }
        ctx->stats.can_rx_frames++;
        if (op == ECP_CAN_OP_HELLO) {
            int compatible = do_hello(ctx, ECPFW_LINK_CAN, (uint8_t)(arg & 0xFFu));
            can_ack(ctx, ECP_MSG_HELLO, compatible ? ECP_ACK_OK : ECP_NACK_VERSION, seq);
            ctx->can_info_next = 0; /* then all INFO pages, which name our version */
        } else if (op == ECP_CAN_OP_CLEAR_FAULT) {
            can_ack(ctx, ECP_MSG_CLEAR_FAULT, do_clear(ctx, arg), seq);
        } else {
            can_ack(ctx, ECP_MSG_ZERO, do_zero(ctx, (uint8_t)arg), seq);
        }
        return 1;
    }
    {
        uint8_t page;
        uint32_t value;
        int r = ecp_can_unpack_config(&f, &page, &value);
        if (r < 0) {
            return can_bad(ctx);
        }
        if (r != 0) {
            /* a value its field cannot hold: refused, and the staged set is spoiled, so that a
             * COMMIT cannot apply what the host did not ask for */
            ctx->can_cfg_poisoned = 1;
            can_ack(ctx, ECP_MSG_CONFIG, ECP_NACK_MALFORMED, page);
            return can_bad(ctx);
        }
        ctx->stats.can_rx_frames++;
        if (page == ECP_CAN_CFG_COMMIT) {
            ecp_config_t staged = ctx->cfg_staged;
            uint8_t code = ctx->can_cfg_poisoned ? ECP_NACK_BAD_VALUE : do_config(ctx, &staged);
            if (code != ECP_ACK_OK) {
                ctx->cfg_staged = ctx->cfg; /* a refused commit discards the staged pages */
            }
            ctx->can_cfg_poisoned = 0;
            can_ack(ctx, ECP_MSG_CONFIG, code, page);
        } else {
            can_stage(&ctx->cfg_staged, page, value);
            can_ack(ctx, ECP_MSG_CONFIG, ECP_ACK_OK, page);
        }
        return 1;
    }
}

/* ---- tick ---------------------------------------------------------------------------- */

static void report_faults(ecpfw_ctx_t *ctx)
{
    uint16_t fresh = (uint16_t)(ctx->faults & (uint16_t)~ctx->faults_reported);
    if (fresh == 0u) {
        return;
    }
    ctx->faults_reported = ctx->faults;
    if (ctx->session & LINK_BIT(ECPFW_LINK_SERIAL)) {
        ecp_fault_t m;
        uint8_t p[ECP_LEN_FAULT];
        m.time_us = ctx->now_us;
        m.faults = ctx->faults;
        m.new_faults = fresh;
        m.status = compose_status(ctx);
        m.sample = (uint16_t)(ctx->sample & 0xFFFFu);
        ecp_pack_fault(&m, p);
        tx_event(ctx, ECP_MSG_FAULT, p, sizeof p);
    }
    if (ctx->session & LINK_BIT(ECPFW_LINK_CAN)) {
        /* one slot ahead of the ACK queue: a newer report replaces an unsent one, merging the
         * new bits, so fault reports are never stuck behind acknowledgements */
        uint16_t merged = fresh;
        if (ctx->can_fault_pending) {
            merged |= ecp_get_u16(ctx->can_fault.data + 2);
        }
        ecp_can_pack_fault(ctx->faults, merged, (uint8_t)(ctx->sample & 0xFFu), &ctx->can_fault);
        ctx->can_fault_pending = 1;
    }
}

void ecpfw_tick(ecpfw_ctx_t *ctx, uint32_t now_us, const uint16_t enc_raw[2], uint32_t inputs)
{
    const ecp_config_t *cfg = &ctx->cfg;
    uint16_t st = 0;
    uint8_t in = (uint8_t)(inputs & ECP_IN_KNOWN_MASK);
    uint8_t rising = (uint8_t)(in & (uint8_t)~ctx->inputs);
    uint8_t block_pos, block_neg, past = 0;
    unsigned i;
    int32_t f;

    if (!ctx->initialised) {
        return;
    }
    /* 1. timing */
    if (ctx->ticked && (uint32_t)(now_us - ctx->now_us) > ctx->board.sample_period_us + ctx->board.sample_period_us / 2u) {
        ctx->stats.late_ticks++;
        latch(ctx, ECP_FLT_TICK_LATE);
    }
    ctx->now_us = now_us;
    ctx->ticked = 1;
    ctx->stats.ticks++;

    /* 2. encoders */
    for (i = 0; i < 2u; ++i) {
        int32_t d = ecp_encoder_update(&ctx->enc[i], enc_raw[i]);
        if (cfg->enc_jump_max != 0u && (d > (int32_t)cfg->enc_jump_max || d < -(int32_t)cfg->enc_jump_max)) {
            ctx->stats.enc_jumps++;
            latch(ctx, ECP_FLT_ENC_JUMP);
        }
        if (ctx->enc[i].saturated) {
            latch(ctx, ECP_FLT_ENC_RANGE);
        }
    }

    /* 3. inputs: switches, amplifier fault, local e-stop */
    ctx->inputs = in;
    if (in & LSW_ANY_MASK) {
        st |= ECP_ST_AT_SWITCH;
    }
    if (rising & LSW_ANY_MASK) {
        latch(ctx, ECP_FLT_LIMIT_HIT);
    }
    if (rising & ECP_IN_ESTOP) {
        ctx->stats.estops++;
        ctx->events |= ECPFW_EV_ESTOP;
    }
    {
        uint16_t p = persistent_faults(ctx) & (uint16_t)~ECP_FLT_ENC_RANGE;
        if (p != 0u) {
            latch(ctx, p);
        }
    }
    block_pos = (uint8_t)((in & LSW_POS_MASK) != 0u);
    block_neg = (uint8_t)((in & LSW_NEG_MASK) != 0u);
    if (cfg->flags & ECP_CFG_TRAVEL_LIMITS) {
        for (i = 0; i < 2u; ++i) {
            if (ctx->enc[i].count >= cfg->travel_max[i]) {
                block_pos = 1;
                past = 1;
            }
            if (ctx->enc[i].count <= cfg->travel_min[i]) {
                block_neg = 1;
                past = 1;
            }
        }
    }
    if (past) {
        st |= ECP_ST_PAST_TRAVEL;
        if (!ctx->past_travel) {
            latch(ctx, ECP_FLT_TRAVEL_HIT);
        }
    }
    ctx->past_travel = past;

    /* 4. command */
    if (ctx->cmd_fresh) {
        ctx->cmd_fresh = 0;
        ctx->last_cmd_us = now_us;
        if (ctx->cmd_flags & ECP_CMD_ENABLE) {
            if ((ctx->faults & ECP_FLT_DISABLING_MASK) != 0u || (ctx->session & LINK_BIT(ctx->cmd_link)) == 0u) {
                if (!ctx->enable_refused) {
                    ctx->stats.enable_refused++;
                }
                ctx->enable_refused = 1;
            } else {
                ctx->enable_refused = 0;
                set_enabled(ctx, 1);
            }
        } else {
            ctx->enable_refused = 0;
            set_enabled(ctx, 0);
        }
    }

    /* 5. watchdog */
    if (ctx->enabled && (uint32_t)(now_us - ctx->last_cmd_us) > cfg->watchdog_us) {
        ctx->stats.watchdog_trips++;
        latch(ctx, ECP_FLT_WATCHDOG);
    }

    /* 6. force: clamp, then refuse force into a reached limit */
    f = 0;
    if (ctx->enabled) {
        f = ctx->cmd_force_mn;
        if (f > cfg->force_limit_mn) {
            f = cfg->force_limit_mn;
            st |= ECP_ST_CLAMPED;
        } else if (f < -cfg->force_limit_mn) {
            f = -cfg->force_limit_mn;
            st |= ECP_ST_CLAMPED;
        }
        if ((f > 0 && block_pos) || (f < 0 && block_neg)) {
            f = 0;
            st |= ECP_ST_LIMIT_BLOCK;
        }
        if (st & ECP_ST_CLAMPED) {
            ctx->stats.clamps++;
        }
        if (st & ECP_ST_LIMIT_BLOCK) {
            ctx->stats.limit_blocks++;
        }
    }
    ctx->force_out_mn = f;
    ctx->dac_code = dac_code_for(&ctx->board, f);
    ctx->tick_status = st;

    /* 7. telemetry on every link with a session */
    if (ctx->session != 0u) {
        ecp_telemetry_t t;
        uint32_t lag;
        t.time_us = now_us;
        t.enc[0] = ctx->enc[0].count;
        t.enc[1] = ctx->enc[1].count;
        t.force_mn = f;
        t.status = compose_status(ctx);
        t.faults = ctx->faults;
        t.cmd_seq = ctx->cmd_seq;
        if (!ctx->cmd_valid) {
            lag = 255u; /* none yet in this session */
        } else if (ctx->cmd_link == ECPFW_LINK_CAN) {
            lag = (uint32_t)((ctx->sample - ctx->cmd_answers) & 0xFFu);
        } else {
            lag = (uint32_t)((ctx->sample - ctx->cmd_answers) & 0xFFFFu);
        }
        t.cmd_lag = (uint8_t)(lag > 255u ? 255u : lag);
        t.inputs = in;
        t.rx_bad = (uint16_t)(ctx->stats.rx_bad & 0xFFFFu);
        if (ctx->session & LINK_BIT(ECPFW_LINK_SERIAL)) {
            uint8_t p[ECP_LEN_TELEMETRY];
            ecp_pack_telemetry(&t, p);
            tx_queue(ctx, ECP_MSG_TELEMETRY, (uint16_t)(ctx->sample & 0xFFFFu), p, sizeof p);
        }
        if (ctx->session & LINK_BIT(ECPFW_LINK_CAN)) {
            if (ctx->can_tel_pending != 0u) {
                ctx->stats.can_tx_dropped += ctx->can_tel_pending;
            }
            ecp_can_pack_telem(&t, (uint8_t)(ctx->sample & 0xFFu), &ctx->can_tel[0], &ctx->can_tel[1]);
            ctx->can_tel_pending = 2;
        }
    }

    /* 8. fault reports, CAN budget, next sample */
    report_faults(ctx);
    ctx->can_credit = 1;
    ctx->sample++;
}

/* ---- TX fetch ------------------------------------------------------------------------ */

size_t ecpfw_tx(ecpfw_ctx_t *ctx, uint8_t *out, size_t cap)
{
    size_t n = ctx->tx_len < cap ? ctx->tx_len : cap;
    size_t i;
    for (i = 0; i < n; ++i) {
        out[i] = ctx->tx[ctx->tx_head];
        ctx->tx_head = (uint16_t)((ctx->tx_head + 1u) % ECPFW_TX_RING);
    }
    ctx->tx_len = (uint16_t)(ctx->tx_len - n);
    return n;
}

size_t ecpfw_tx_pending(const ecpfw_ctx_t *ctx)
{
    return ctx->tx_len;
}

int ecpfw_tx_can(ecpfw_ctx_t *ctx, uint16_t *id, uint8_t data[8], uint8_t *dlc)
{
    ecp_can_frame_t f;
    if (ctx->can_tel_pending != 0u) {
        f = ctx->can_tel[2u - ctx->can_tel_pending];
        ctx->can_tel_pending--;
    } else if (ctx->can_credit == 0u) {
        return 0;
    } else if (ctx->can_fault_pending) {
        f = ctx->can_fault;
        ctx->can_fault_pending = 0;
        ctx->can_credit--;
    } else if (ctx->can_q_len != 0u) {
        f = ctx->can_q[ctx->can_q_head];
        ctx->can_q_head = (uint8_t)((ctx->can_q_head + 1u) % ECPFW_CAN_TXQ);
        ctx->can_q_len--;
        ctx->can_credit--;
    } else if (ctx->can_info_next < ECP_CAN_INFO_PAGES) {
        ecp_hello_reply_t r;
        hello_reply_fill(ctx, &r);
        if (ecp_can_pack_info(&r, ctx->can_info_next, &f) != 0) { /* cannot happen: page < PAGES */
            ctx->can_info_next = ECP_CAN_INFO_PAGES;
            return 0;
        }
        ctx->can_info_next++;
        ctx->can_credit--;
    } else {
        return 0;
    }
    *id = f.id;
    *dlc = f.dlc;
    memcpy(data, f.data, 8u);
    ctx->stats.can_tx_frames++;
    return 1;
}

/* ---- setup and accessors -------------------------------------------------------------- */

void ecpfw_board_defaults(ecpfw_board_t *b)
{
    memset(b, 0, sizeof *b);
    b->sample_period_us = 1000u;
    b->counts_per_m[0] = 226600.0f;
    b->counts_per_m[1] = 226600.0f;
    b->force_limit_max_mn = 15000;
    b->dac_full_scale_mn = 20000;
    b->watchdog_min_us = 3000u;
    b->watchdog_max_us = 1000000u;
    b->caps = ECP_CAP_SERIAL | ECP_CAP_CAN | ECP_CAP_LIMIT_SWITCHES | ECP_CAP_AMP_FAULT_IN | ECP_CAP_ESTOP_IN;
    b->dac_bits = 12u;
    b->fw_version[0] = ECPFW_VERSION_MAJOR;
    b->fw_version[1] = ECPFW_VERSION_MINOR;
    b->fw_version[2] = ECPFW_VERSION_PATCH;
    b->defaults.watchdog_us = 20000u;
    b->defaults.force_limit_mn = 10000;
    b->defaults.travel_min[0] = -30000;
    b->defaults.travel_max[0] = 30000;
    b->defaults.travel_min[1] = -30000;
    b->defaults.travel_max[1] = 30000;
    b->defaults.flags = 0u;
    b->defaults.enc_jump_max = 2000u;
}

int ecpfw_config_check(const ecpfw_board_t *b, const ecp_config_t *c)
{
    unsigned i;
    if (c->watchdog_us < b->watchdog_min_us || c->watchdog_us > b->watchdog_max_us) {
        return -1;
    }
    if (c->force_limit_mn <= 0 || c->force_limit_mn > b->force_limit_max_mn) {
        return -1;
    }
    if ((c->flags & (uint16_t)~ECP_CFG_TRAVEL_LIMITS) != 0u) {
        return -1;
    }
    if (c->flags & ECP_CFG_TRAVEL_LIMITS) {
        for (i = 0; i < 2u; ++i) {
            if (c->travel_min[i] >= c->travel_max[i]) {
                return -1;
            }
        }
    }
    return 0;
}

static int board_check(const ecpfw_board_t *b)
{
    unsigned i;
    if (b->sample_period_us == 0u || b->sample_period_us > ECPFW_MAX_SAMPLE_PERIOD_US) {
        return -1;
    }
    for (i = 0; i < 2u; ++i) {
        if (!(b->counts_per_m[i] > 0.0f) || b->counts_per_m[i] > ECPFW_MAX_COUNTS_PER_M) { /* also rejects NaN */
            return -1;
        }
    }
    if (b->dac_bits < 2u || b->dac_bits > 16u) {
        return -1;
    }
    if (b->force_limit_max_mn <= 0 || b->force_limit_max_mn > INT16_MAX) {
        return -1;
    }
    if (b->dac_full_scale_mn < b->force_limit_max_mn || b->dac_full_scale_mn > ECPFW_MAX_DAC_FULL_SCALE_MN) {
        return -1; /* the ceiling must be reachable without DAC saturation */
    }
    if (b->watchdog_min_us < 2u * b->sample_period_us || b->watchdog_max_us < b->watchdog_min_us ||
        b->watchdog_max_us > ECPFW_MAX_WATCHDOG_US) {
        return -1;
    }
    if ((b->caps & (uint16_t)~ECP_CAP_KNOWN_MASK) != 0u) {
        return -1;
    }
    return ecpfw_config_check(b, &b->defaults);
}

int ecpfw_init(ecpfw_ctx_t *ctx, const ecpfw_board_t *b)
{
    memset(ctx, 0, sizeof *ctx);
    ctx->board = *b;
    if (board_check(b) != 0) {
        ctx->board.dac_bits = 12u; /* keep dac_code meaningful (mid-scale) */
        output_zero(ctx);
        return -1;
    }
    ctx->cfg = b->defaults;
    ctx->cfg_staged = b->defaults;
    ecp_encoder_init(&ctx->enc[0]);
    ecp_encoder_init(&ctx->enc[1]);
    ecp_deframer_reset(&ctx->rx);
    ctx->can_credit = 1;
    ctx->can_info_next = ECP_CAN_INFO_PAGES;
    output_zero(ctx);
    ctx->initialised = 1;
    return 0;
}

float ecpfw_force_output(const ecpfw_ctx_t *ctx) { return (float)ctx->force_out_mn / 1000.0f; }
int32_t ecpfw_force_output_mn(const ecpfw_ctx_t *ctx) { return ctx->force_out_mn; }
uint16_t ecpfw_dac_code(const ecpfw_ctx_t *ctx) { return ctx->dac_code; }
int ecpfw_amp_enabled(const ecpfw_ctx_t *ctx) { return ctx->enabled ? 1 : 0; }
uint16_t ecpfw_status(const ecpfw_ctx_t *ctx) { return compose_status(ctx); }
uint16_t ecpfw_faults(const ecpfw_ctx_t *ctx) { return ctx->faults; }
const ecpfw_stats_t *ecpfw_stats(const ecpfw_ctx_t *ctx) { return &ctx->stats; }
const ecp_config_t *ecpfw_config(const ecpfw_ctx_t *ctx) { return &ctx->cfg; }

int32_t ecpfw_counts(const ecpfw_ctx_t *ctx, unsigned cart)
{
    return cart < 2u ? ctx->enc[cart].count : 0;
}

uint32_t ecpfw_take_events(ecpfw_ctx_t *ctx)
{
    uint32_t e = ctx->events;
    ctx->events = 0;
    return e;
}

void ecpfw_estop(ecpfw_ctx_t *ctx)
{
    if (ctx->initialised) {
        do_estop(ctx);
    }
}

size_t ecpfw_ctx_size(void) { return sizeof(ecpfw_ctx_t); }
size_t ecpfw_board_size(void) { return sizeof(ecpfw_board_t); }
size_t ecpfw_stats_size(void) { return sizeof(ecpfw_stats_t); }
size_t ecpfw_config_size(void) { return sizeof(ecp_config_t); }
