/*
 * proto.h - ECP-210 bridge serial protocol v2.0: frame codec and message payloads.
 *
 * Normative description: docs/protocol.md. Summary:
 *
 *   wire frame  = COBS(raw) 0x00
 *   raw         = header(4) | payload(0..ECP_MAX_PAYLOAD) | crc32c(4)
 *   header      = type u8 | reserved u8 (= 0) | seq u16
 *   crc32c      = CRC-32C over header and payload, little-endian
 *
 * Every payload has one exact length per message type and reserved bytes/bits that must be zero;
 * a frame that violates any rule is rejected with a reason (ecp_frame_status_t) and never acted
 * upon. All functions are pure (no hidden state); the streaming de-framer keeps its state in a
 * caller-owned ecp_deframer_t.
 */
#ifndef ECP_PROTO_H
#define ECP_PROTO_H

#include <stddef.h>
#include <stdint.h>

#include "ecp_compiler.h"

#include "cobs.h"

#define ECP_PROTO_MAJOR 2u
#define ECP_PROTO_MINOR 0u

#define ECP_HEADER_LEN 4u
#define ECP_CRC_LEN 4u
#define ECP_MAX_PAYLOAD 48u
#define ECP_MAX_RAW (ECP_HEADER_LEN + ECP_MAX_PAYLOAD + ECP_CRC_LEN)   /* 56 */
#define ECP_MAX_ENCODED ECP_COBS_MAX_ENCODED(ECP_MAX_RAW)             /* 57 */
#define ECP_MAX_WIRE (ECP_MAX_ENCODED + 1u)                           /* 58, with the 0x00 */

/* ---- message types -------------------------------------------------------------------- */
/* host -> board */
#define ECP_MSG_HELLO 0x01u
#define ECP_MSG_FORCE_COMMAND 0x02u
#define ECP_MSG_CONFIG 0x03u
#define ECP_MSG_CLEAR_FAULT 0x04u
#define ECP_MSG_ESTOP 0x05u
#define ECP_MSG_ZERO 0x06u
/* board -> host */
#define ECP_MSG_HELLO_REPLY 0x81u
#define ECP_MSG_TELEMETRY 0x82u
#define ECP_MSG_FAULT 0x83u
#define ECP_MSG_ACK 0x84u
#define ECP_MSG_NACK 0x85u

/* payload lengths (exact) */
#define ECP_LEN_HELLO 4u
#define ECP_LEN_FORCE_COMMAND 8u
#define ECP_LEN_CONFIG 28u
#define ECP_LEN_CLEAR_FAULT 4u
#define ECP_LEN_ESTOP 0u
#define ECP_LEN_ZERO 4u
#define ECP_LEN_HELLO_REPLY 44u
#define ECP_LEN_TELEMETRY 28u
#define ECP_LEN_FAULT 12u
#define ECP_LEN_ACK 4u /* ACK and NACK share one layout */

/* Expected payload length of a message type, or -1 for an unknown type. */
int ecp_payload_len(uint8_t type);

/* ---- status bits (telemetry "status": the state in this sample, not latched) ----------- */
#define ECP_ST_ENABLED (1u << 0)        /* amplifier enabled, force applied */
#define ECP_ST_SESSION (1u << 1)        /* a compatible HELLO was received */
#define ECP_ST_CLAMPED (1u << 2)        /* setpoint exceeded the force limit, clamped */
#define ECP_ST_LIMIT_BLOCK (1u << 3)    /* force toward a reached limit was refused (zeroed) */
#define ECP_ST_AT_SWITCH (1u << 4)      /* some limit switch input is active */
#define ECP_ST_PAST_TRAVEL (1u << 5)    /* some cart is at or past a soft travel limit */
#define ECP_ST_ENABLE_REFUSED (1u << 6) /* the last command asked for enable and was refused */
#define ECP_ST_FAULT (1u << 7)          /* a disabling fault is latched: the amplifier is held off */
#define ECP_ST_CONFIGURED (1u << 8)     /* a host CONFIG is in force (else board defaults) */
#define ECP_ST_WARNING (1u << 9)        /* a warning bit is latched (LIMIT_HIT, TRAVEL_HIT, TICK_LATE) */
#define ECP_ST_KNOWN_MASK 0x03FFu

/* ---- fault bits (latched until CLEAR_FAULT and the cause is gone) ----------------------- */
#define ECP_FLT_WATCHDOG (1u << 0)   /* no valid force command within the timeout while enabled */
#define ECP_FLT_ESTOP (1u << 1)      /* ESTOP message or e-stop input */
#define ECP_FLT_ENC_JUMP (1u << 2)   /* encoder moved more than enc_jump_max counts in one tick */
#define ECP_FLT_AMP_FAULT (1u << 3)  /* amplifier fault input active */
#define ECP_FLT_LSW_WIRING (1u << 4) /* both limit switches of one cart active (broken NC wire) */
#define ECP_FLT_LIMIT_HIT (1u << 5)  /* warning: a limit switch became active */
#define ECP_FLT_TRAVEL_HIT (1u << 6) /* warning: a cart reached a soft travel limit */
#define ECP_FLT_TICK_LATE (1u << 7)  /* warning: a board tick came later than 1.5 periods */
#define ECP_FLT_ENC_RANGE (1u << 8)  /* an encoder count saturated at the int32 range */
/* Faults that disable the amplifier and refuse enable until cleared. Others are warnings. */
#define ECP_FLT_DISABLING_MASK (ECP_FLT_WATCHDOG | ECP_FLT_ESTOP | ECP_FLT_ENC_JUMP | ECP_FLT_AMP_FAULT | ECP_FLT_LSW_WIRING | ECP_FLT_ENC_RANGE)
#define ECP_FLT_WARNING_MASK (ECP_FLT_LIMIT_HIT | ECP_FLT_TRAVEL_HIT | ECP_FLT_TICK_LATE)
#define ECP_FLT_KNOWN_MASK 0x01FFu

/* ---- input bits (ecpfw_tick, telemetry "inputs"); 1 = active, the board layer normalises
 * polarity (normally-closed switches read an open circuit as active) ----------------------- */
#define ECP_IN_LSW1_NEG (1u << 0) /* cart 1 at its negative end of travel */
#define ECP_IN_LSW1_POS (1u << 1)
#define ECP_IN_LSW2_NEG (1u << 2)
#define ECP_IN_LSW2_POS (1u << 3)
#define ECP_IN_AMP_FAULT (1u << 4)
#define ECP_IN_ESTOP (1u << 5) /* local e-stop button (optional) */
#define ECP_IN_KNOWN_MASK 0x3Fu

/* FORCE_COMMAND flags */
#define ECP_CMD_ENABLE (1u << 0)
/* CONFIG flags */
#define ECP_CFG_TRAVEL_LIMITS (1u << 0) /* enforce travel_min/travel_max */
/* HELLO_REPLY capability bits */
#define ECP_CAP_SERIAL (1u << 0)
#define ECP_CAP_CAN (1u << 1)
#define ECP_CAP_LIMIT_SWITCHES (1u << 2)
#define ECP_CAP_AMP_FAULT_IN (1u << 3)
#define ECP_CAP_ESTOP_IN (1u << 4)
#define ECP_CAP_KNOWN_MASK 0x001Fu
/* ZERO mask */
#define ECP_ZERO_ENC1 (1u << 0)
#define ECP_ZERO_ENC2 (1u << 1)

/* ACK/NACK codes (ACK carries ECP_ACK_OK) */
#define ECP_ACK_OK 0u
#define ECP_NACK_BAD_VALUE 1u    /* a field is out of range */
#define ECP_NACK_BUSY 2u         /* refused while the amplifier is enabled */
#define ECP_NACK_VERSION 3u      /* protocol major version not supported */
#define ECP_NACK_STILL_ACTIVE 4u /* a fault could not be cleared: its cause persists */
#define ECP_NACK_UNKNOWN_TYPE 5u /* CRC-valid frame of an unknown message type */
#define ECP_NACK_MALFORMED 6u    /* CRC-valid frame with a wrong length or reserved bits set */

/* ---- payloads ------------------------------------------------------------------------ */
typedef struct {
    uint8_t proto_major;
    uint8_t proto_minor;
} ecp_hello_t;

typedef struct {
    int32_t force_mn; /* setpoint, millinewtons; > 0 pushes cart 1 toward increasing counts */
    uint16_t answers; /* seq of the TELEMETRY sample this command was computed from */
    uint8_t flags;    /* ECP_CMD_ENABLE */
} ecp_force_command_t;

typedef struct {
    uint32_t watchdog_us;
    int32_t force_limit_mn;
    int32_t travel_min[2]; /* counts, cart 1 and cart 2 */
    int32_t travel_max[2];
    uint16_t flags;        /* ECP_CFG_TRAVEL_LIMITS */
    uint16_t enc_jump_max; /* counts per tick; 0 disables the check */
} ecp_config_t;

typedef struct {
    uint16_t mask; /* fault bits to clear */
} ecp_clear_fault_t;

typedef struct {
    uint8_t mask; /* ECP_ZERO_ENC1 | ECP_ZERO_ENC2 */
} ecp_zero_t;

typedef struct {
    uint8_t proto_major, proto_minor;
    uint8_t fw_major, fw_minor, fw_patch;
    uint8_t dac_bits;
    uint16_t caps;
    uint32_t sample_period_us;
    float counts_per_m[2];
    int32_t force_limit_max_mn;
    int32_t force_limit_mn;
    int32_t dac_full_scale_mn;
    uint32_t watchdog_min_us, watchdog_max_us, watchdog_us;
} ecp_hello_reply_t;

typedef struct {
    uint32_t time_us;
    int32_t enc[2];
    int32_t force_mn; /* force actually commanded to the amplifier */
    uint16_t status;
    uint16_t faults;
    uint16_t cmd_seq; /* header seq of the last accepted FORCE_COMMAND */
    uint8_t cmd_lag;  /* samples between the one answered by that command and this one */
    uint8_t inputs;
    uint16_t rx_bad;  /* bad frames received so far, modulo 2^16 */
} ecp_telemetry_t;

typedef struct {
    uint32_t time_us;
    uint16_t faults;     /* all latched faults */
    uint16_t new_faults; /* the bits that latched since the last report */
    uint16_t status;
    uint16_t sample;     /* telemetry seq of the tick that latched them */
} ecp_fault_t;

typedef struct {
    uint8_t type; /* message type acknowledged */
    uint8_t code; /* ECP_ACK_OK or ECP_NACK_* */
    uint16_t seq; /* header seq of the acknowledged frame */
} ecp_ack_t;

/* Pack into p (>= the message's ECP_LEN_* bytes); return the payload length. */
size_t ecp_pack_hello(const ecp_hello_t *m, uint8_t *p);
size_t ecp_pack_force_command(const ecp_force_command_t *m, uint8_t *p);
size_t ecp_pack_config(const ecp_config_t *m, uint8_t *p);
size_t ecp_pack_clear_fault(const ecp_clear_fault_t *m, uint8_t *p);
size_t ecp_pack_zero(const ecp_zero_t *m, uint8_t *p);
size_t ecp_pack_hello_reply(const ecp_hello_reply_t *m, uint8_t *p);
size_t ecp_pack_telemetry(const ecp_telemetry_t *m, uint8_t *p);
size_t ecp_pack_fault(const ecp_fault_t *m, uint8_t *p);
size_t ecp_pack_ack(const ecp_ack_t *m, uint8_t *p);

/* Unpack n bytes. Return 0 for a valid payload; -1 if n is not the exact length, a reserved field
 * is not zero or (host->board types) an undefined bit is set: the frame is malformed, never acted
 * upon. The board->host unpackers (HELLO_REPLY, TELEMETRY, FAULT) return ECP_UNPACK_UNDEFINED_BITS
 * when the layout is valid but a flag word (caps, status, faults, new_faults, inputs) has a bit
 * this protocol version does not define: the fields are filled, and the receiver must fail closed
 * (stop applying force, name the bits), not ignore them (docs/protocol.md section 1). */
#define ECP_UNPACK_UNDEFINED_BITS 1
ECP_MUST_CHECK int ecp_unpack_hello(const uint8_t *p, size_t n, ecp_hello_t *m);
ECP_MUST_CHECK int ecp_unpack_force_command(const uint8_t *p, size_t n, ecp_force_command_t *m);
ECP_MUST_CHECK int ecp_unpack_config(const uint8_t *p, size_t n, ecp_config_t *m);
ECP_MUST_CHECK int ecp_unpack_clear_fault(const uint8_t *p, size_t n, ecp_clear_fault_t *m);
ECP_MUST_CHECK int ecp_unpack_zero(const uint8_t *p, size_t n, ecp_zero_t *m);
ECP_MUST_CHECK int ecp_unpack_hello_reply(const uint8_t *p, size_t n, ecp_hello_reply_t *m);
ECP_MUST_CHECK int ecp_unpack_telemetry(const uint8_t *p, size_t n, ecp_telemetry_t *m);
ECP_MUST_CHECK int ecp_unpack_fault(const uint8_t *p, size_t n, ecp_fault_t *m);
ECP_MUST_CHECK int ecp_unpack_ack(const uint8_t *p, size_t n, ecp_ack_t *m);

/* ---- frames -------------------------------------------------------------------------- */
typedef enum {
    ECP_FRAME_OK = 0,
    ECP_FRAME_ERR_COBS = 1,     /* COBS structure broken */
    ECP_FRAME_ERR_SHORT = 2,    /* fewer than header + CRC bytes */
    ECP_FRAME_ERR_OVERSIZE = 3, /* longer than the longest valid frame */
    ECP_FRAME_ERR_CRC = 4,      /* CRC-32C mismatch */
    ECP_FRAME_ERR_HEADER = 5,   /* reserved header byte not zero */
    ECP_FRAME_ERR_TYPE = 6,     /* unknown message type (CRC was valid) */
    ECP_FRAME_ERR_LENGTH = 7    /* payload length wrong for its type (CRC was valid) */
} ecp_frame_status_t;

typedef struct {
    uint8_t type;
    uint16_t seq;
    const uint8_t *payload; /* points into the decoded buffer */
    size_t len;
} ecp_frame_t;

/* Build a complete wire frame (COBS-encoded, 0x00-terminated) into out. Returns its length, or
 * 0 if plen > ECP_MAX_PAYLOAD or out is too small (ECP_MAX_WIRE always suffices). */
ECP_MUST_CHECK size_t ecp_frame_encode(uint8_t type, uint16_t seq, const uint8_t *payload, size_t plen, uint8_t *out, size_t cap);

/* Decode one COBS block (the bytes between two delimiters, delimiter excluded) in place and
 * validate it. On ECP_FRAME_OK, f describes the frame (payload points into buf). For
 * ECP_FRAME_ERR_TYPE and ECP_FRAME_ERR_LENGTH, f->type and f->seq are valid (the CRC matched),
 * so the receiver may answer with a NACK. */
ECP_MUST_CHECK ecp_frame_status_t ecp_frame_decode(uint8_t *buf, size_t n, ecp_frame_t *f);

/* Streaming de-framer: accumulates bytes up to a 0x00 delimiter. */
typedef struct {
    uint8_t buf[ECP_MAX_ENCODED];
    uint16_t len;
    uint8_t overflow; /* the current block outgrew buf: drop it at the next delimiter */
} ecp_deframer_t;

void ecp_deframer_reset(ecp_deframer_t *d);

typedef enum {
    ECP_DEFRAME_MORE = 0,     /* byte consumed, no block complete */
    ECP_DEFRAME_BLOCK = 1,    /* a block is complete: *block, *n describe it */
    ECP_DEFRAME_OVERSIZE = 2, /* an oversize block ended and was dropped */
    ECP_DEFRAME_EMPTY = 3     /* a delimiter with nothing before it (ignored, not an error) */
} ecp_deframe_result_t;

/* Feed one byte. On ECP_DEFRAME_BLOCK the block (without delimiter) is buf[0..n); it stays
 * valid until the next call. */
ECP_MUST_CHECK ecp_deframe_result_t ecp_deframer_push(ecp_deframer_t *d, uint8_t byte, uint8_t **block, size_t *n);

#endif /* ECP_PROTO_H */
