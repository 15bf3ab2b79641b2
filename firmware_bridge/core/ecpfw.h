/*
 * ecpfw.h - ECP-210 interface board firmware core: the portable, host-testable part.
 *
 * The core owns the protocol (serial COBS frames and CAN frames, docs/protocol.md), the command
 * handling, the command watchdog, the force clamp, the travel limits and limit switches, and the
 * 16 -> 32 bit encoder extension. It touches no hardware: a board layer (board/) or a host
 * simulation (hil/fwcore.py through build/libecpfw.so) moves bytes and samples in and out.
 *
 * C99, no dynamic allocation, no global mutable state: everything lives in one caller-owned
 * ecpfw_ctx_t. Functions on one context are not reentrant: call them from one thread / one
 * interrupt priority, or serialise them (on the STM32F4 board everything runs in the tick ISR
 * and the main loop with the tick ISR masked around rx calls, see board/main.c).
 *
 * Life cycle:
 *
 *     ecpfw_board_t b;  ecpfw_board_defaults(&b);  b.sample_period_us = 1000;  ...
 *     ecpfw_ctx_t ctx;  if (ecpfw_init(&ctx, &b) != 0) { refuse to run }
 *     every sample period:
 *         ecpfw_rx_bytes(&ctx, uart_bytes, n);          any time, as bytes arrive
 *         ecpfw_rx_can(&ctx, id, data, dlc);            any time, per received frame
 *         ecpfw_tick(&ctx, now_us, enc_raw16, inputs);  once per period, from the timer
 *         dac  <- ecpfw_dac_code(&ctx);  amp_enable <- ecpfw_amp_enabled(&ctx)
 *         n = ecpfw_tx(&ctx, buf, cap) -> UART;  while (ecpfw_tx_can(&ctx, &id, d, &dlc)) -> CAN
 *
 * Safety behaviour (docs/protocol.md section "Board behaviour"):
 *  - After init the amplifier is disabled and the force is zero. It is enabled only by a fresh
 *    FORCE_COMMAND with the enable bit, after a compatible HELLO, with no disabling fault latched.
 *  - Watchdog: while enabled, if no valid new FORCE_COMMAND arrived for more than watchdog_us
 *    (measured at ticks), the force is zeroed, the amplifier disabled and FLT_WATCHDOG latched
 *    and reported. Re-enabling needs CLEAR_FAULT and then a command with the enable bit.
 *    A repeated command sequence number is a duplicate: ignored, counted, does not feed it.
 *  - The commanded force is clamped to +-force_limit_mn (status CLAMPED). A force pushing
 *    toward an active limit switch or a reached travel limit (of either cart: they are coupled
 *    through the gear play in both directions) is refused, i.e. zeroed (status LIMIT_BLOCK,
 *    warning LIMIT_HIT / TRAVEL_HIT latched); force away from the limit is still applied.
 *  - ESTOP (message, CAN frame or input) and disabling faults zero the output at once, not at
 *    the next tick.
 */
#ifndef ECPFW_H
#define ECPFW_H

#include <stddef.h>
#include <stdint.h>

#include "ecp_compiler.h"

#include "encoder.h"
#include "proto.h"
#include "proto_can.h"

#define ECPFW_VERSION_MAJOR 2u
#define ECPFW_VERSION_MINOR 0u
#define ECPFW_VERSION_PATCH 0u

/* Bounds of the board facts that ecpfw_init accepts; the host checks HELLO_REPLY against the same. */
#define ECPFW_MAX_SAMPLE_PERIOD_US 100000u
#define ECPFW_MAX_COUNTS_PER_M 1.0e9f
#define ECPFW_MAX_DAC_FULL_SCALE_MN 1000000
#define ECPFW_MAX_WATCHDOG_US 10000000u

#define ECPFW_TX_RING 1024u /* serial TX buffer, bytes (about 26 telemetry frames) */
#define ECPFW_CAN_TXQ 16u   /* sporadic CAN TX queue, frames */

/* link indices / session bits */
#define ECPFW_LINK_SERIAL 0u
#define ECPFW_LINK_CAN 1u

/* events (ecpfw_take_events): edge-triggered, accumulate until taken */
#define ECPFW_EV_ENABLED (1u << 0)
#define ECPFW_EV_DISABLED (1u << 1)
#define ECPFW_EV_FAULT (1u << 2)     /* a fault bit latched */
#define ECPFW_EV_CLEARED (1u << 3)   /* CLEAR_FAULT cleared something */
#define ECPFW_EV_HELLO (1u << 4)
#define ECPFW_EV_CONFIG (1u << 5)    /* a configuration was applied */
#define ECPFW_EV_ESTOP (1u << 6)
#define ECPFW_EV_ZERO (1u << 7)

/* Static facts about the board, fixed at init (reported by HELLO_REPLY / CAN INFO). */
typedef struct {
    uint32_t sample_period_us;  /* nominal tick period */
    float counts_per_m[2];      /* encoder resolution of cart 1 and cart 2 */
    int32_t force_limit_max_mn; /* ceiling for CONFIG.force_limit_mn, 1..32767 */
    int32_t dac_full_scale_mn;  /* force at the full-scale amplifier command (+10 V) */
    uint32_t watchdog_min_us;   /* accepted CONFIG.watchdog_us range */
    uint32_t watchdog_max_us;
    uint16_t caps;              /* ECP_CAP_* */
    uint8_t dac_bits;           /* amplifier DAC resolution, 2..16 bits, mid-code = 0 V */
    uint8_t fw_version[3];      /* major, minor, patch */
    ecp_config_t defaults;      /* runtime configuration in force after init */
} ecpfw_board_t;

/* Counters; all wrap modulo 2^32. */
typedef struct {
    uint32_t rx_frames;       /* valid serial frames */
    uint32_t rx_bad;          /* all rejected serial frames and CAN frames, the sum below */
    uint32_t rx_bad_cobs;
    uint32_t rx_bad_short;
    uint32_t rx_bad_oversize;
    uint32_t rx_bad_crc;
    uint32_t rx_bad_header;
    uint32_t rx_bad_type;
    uint32_t rx_bad_length;   /* wrong length for the type or reserved bits set */
    uint32_t can_rx_frames;   /* valid CAN frames for this board */
    uint32_t can_rx_bad;      /* CAN frames on our IDs with a wrong DLC or content */
    uint32_t can_rx_ignored;  /* CAN frames with foreign IDs */
    uint32_t rx_dup_cmd;      /* FORCE_COMMANDs repeating the previous seq (ignored) */
    uint32_t cmd_gaps;        /* FORCE_COMMANDs missing, judged by seq */
    uint32_t cmd_superseded;  /* commands replaced by a newer one before a tick used them */
    uint32_t tx_frames;       /* serial frames queued */
    uint32_t tx_dropped;      /* serial frames dropped, TX buffer full */
    uint32_t can_tx_frames;   /* CAN frames handed out by ecpfw_tx_can */
    uint32_t can_tx_dropped;  /* CAN frames dropped: queue full or telemetry not fetched */
    uint32_t ticks;
    uint32_t late_ticks;
    uint32_t watchdog_trips;
    uint32_t estops;
    uint32_t enc_jumps;
    uint32_t clamps;          /* ticks where the force was clamped */
    uint32_t limit_blocks;    /* ticks where force into a limit was refused */
    uint32_t enable_refused;  /* enable requests refused (fault latched or no session) */
    uint32_t configs;         /* configurations applied */
    uint32_t nacks;           /* NACKs sent (serial and CAN) */
} ecpfw_stats_t;

/* The context. Caller-owned; treat the fields as private and use the functions below. */
typedef struct {
    ecpfw_board_t board;
    ecp_config_t cfg;        /* in force */
    ecp_config_t cfg_staged; /* CAN CONFIG pages before COMMIT */
    ecp_encoder_t enc[2];
    ecp_deframer_t rx;
    ecpfw_stats_t stats;
    uint32_t now_us;         /* time of the last tick */
    uint32_t last_cmd_us;    /* tick time at which the last fresh command was consumed */
    uint32_t sample;         /* ticks done: the telemetry seq of the next tick */
    int32_t cmd_force_mn;
    int32_t force_out_mn;
    uint16_t cmd_seq;        /* seq of the last accepted command (CAN: 8-bit seq) */
    uint16_t cmd_answers;
    uint16_t last_seq[2];    /* last accepted command seq per link */
    uint16_t tick_status;    /* per-tick status bits */
    uint16_t faults;
    uint16_t faults_reported;
    uint16_t event_seq;      /* header seq of non-telemetry board frames */
    uint16_t dac_code;
    uint16_t tx_head;        /* serial TX ring: first byte */
    uint16_t tx_len;         /* serial TX ring: bytes queued */
    uint32_t events;
    uint8_t initialised;
    uint8_t ticked;
    uint8_t enabled;
    uint8_t session;         /* bit per link: compatible HELLO received */
    uint8_t have_seq;        /* bit per link: last_seq is valid */
    uint8_t cmd_flags;
    uint8_t cmd_fresh;
    uint8_t cmd_valid;       /* a command arrived since the last HELLO: cmd_answers is meaningful */
    uint8_t cmd_link;
    uint8_t configured;
    uint8_t enable_refused;
    uint8_t inputs;          /* inputs at the last tick */
    uint8_t past_travel;     /* at the last tick */
    uint8_t can_tel_pending; /* telemetry frames not yet handed out (0..2) */
    uint8_t can_q_head;
    uint8_t can_q_len;
    uint8_t can_credit;      /* sporadic CAN frames allowed until the next tick */
    uint8_t can_info_next;   /* next INFO page to send, ECP_CAN_INFO_PAGES when none */
    uint8_t can_fault_pending; /* can_fault holds a FAULT report not yet handed out */
    uint8_t can_cfg_poisoned;  /* a CONFIG page was refused: the next COMMIT is refused too */
    ecp_can_frame_t can_fault;
    ecp_can_frame_t can_tel[2];
    ecp_can_frame_t can_q[ECPFW_CAN_TXQ];
    uint8_t tx[ECPFW_TX_RING];
} ecpfw_ctx_t;

/* Fill b with the nominal ECP-210 board: 1 kHz, 226600 counts/m, 12-bit DAC, 20 N full scale,
 * 15 N ceiling, 10 N limit, 20 ms watchdog (3 ms .. 1 s), travel limits off, jump check 2000
 * counts/tick, the inputs of the reference board (limit switches, amplifier fault, e-stop). The
 * amplifier scale is a placeholder: set it from the identified amplifier gain. */
void ecpfw_board_defaults(ecpfw_board_t *b);

/* Check a runtime configuration against the board: 0 if acceptable, -1 otherwise. */
ECP_MUST_CHECK int ecpfw_config_check(const ecpfw_board_t *b, const ecp_config_t *c);

/* Initialise ctx for board b. Returns 0, or -1 if b is inconsistent (then every output of the
 * context stays at zero force / disabled and every input is ignored). */
ECP_MUST_CHECK int ecpfw_init(ecpfw_ctx_t *ctx, const ecpfw_board_t *b);

/* Serial bytes from the host, any chunking. Returns the number of complete frames accepted. */
int ecpfw_rx_bytes(ecpfw_ctx_t *ctx, const uint8_t *buf, size_t n);

/* One received CAN frame (11-bit id). Returns 1 if accepted, 0 if not addressed to this board,
 * -1 if rejected as bad (counted). */
int ecpfw_rx_can(ecpfw_ctx_t *ctx, uint16_t id, const uint8_t *data, uint8_t dlc);

/* One sample: now_us is the board's free-running microsecond clock (wraps at 2^32), enc_raw
 * the two 16-bit hardware counters, inputs the ECP_IN_* bits (1 = active). Computes the force
 * and queues telemetry (and fault reports) on every link with a session. */
void ecpfw_tick(ecpfw_ctx_t *ctx, uint32_t now_us, const uint16_t enc_raw[2], uint32_t inputs);

/* Fetch up to cap serial bytes to send; returns the count. Whole frames are queued, so a
 * partial read simply continues at the next call. */
size_t ecpfw_tx(ecpfw_ctx_t *ctx, uint8_t *out, size_t cap);
size_t ecpfw_tx_pending(const ecpfw_ctx_t *ctx);

/* Fetch one CAN frame to send: returns 1 and fills id/data/dlc, or 0 when nothing is due.
 * Order: the two telemetry frames of the last tick, then at most one sporadic frame per tick,
 * which bounds the board's share of the bus (docs/protocol.md): a pending FAULT report first
 * (the latest one, with all latched bits), then ACKs in order, then INFO pages. */
ECP_MUST_CHECK int ecpfw_tx_can(ecpfw_ctx_t *ctx, uint16_t *id, uint8_t data[8], uint8_t *dlc);

/* Outputs of the last tick (or of an ESTOP/fault since). */
float ecpfw_force_output(const ecpfw_ctx_t *ctx);      /* N, after limits and watchdog */
int32_t ecpfw_force_output_mn(const ecpfw_ctx_t *ctx); /* mN */
uint16_t ecpfw_dac_code(const ecpfw_ctx_t *ctx);       /* amplifier DAC code, mid-scale = 0 N */
int ecpfw_amp_enabled(const ecpfw_ctx_t *ctx);         /* 1: drive the amplifier enable line */
uint16_t ecpfw_status(const ecpfw_ctx_t *ctx);         /* ECP_ST_* */
uint16_t ecpfw_faults(const ecpfw_ctx_t *ctx);         /* ECP_FLT_* */
int32_t ecpfw_counts(const ecpfw_ctx_t *ctx, unsigned cart); /* extended count, cart 0 or 1 */
const ecpfw_stats_t *ecpfw_stats(const ecpfw_ctx_t *ctx);
const ecp_config_t *ecpfw_config(const ecpfw_ctx_t *ctx);
uint32_t ecpfw_take_events(ecpfw_ctx_t *ctx);          /* ECPFW_EV_* since the last call */

/* Local requests from the board itself (e.g. a button), same effect as the messages. */
void ecpfw_estop(ecpfw_ctx_t *ctx);

/* Struct sizes, so that a foreign-function binding can check its layout. */
size_t ecpfw_ctx_size(void);
size_t ecpfw_board_size(void);
size_t ecpfw_stats_size(void);
size_t ecpfw_config_size(void);

#endif /* ECPFW_H */
