/*
 * proto_can.h - ECP-210 bridge CAN mapping (classic CAN, 11-bit IDs, 1 Mbit/s).
 *
 * The normative signal list is firmware_bridge/ecp210.dbc; docs/protocol.md explains it and
 * shows the bus-load arithmetic. All signals are byte-aligned little-endian (DBC "@1").
 *
 *   ID     name       dir          DLC  cyclic?
 *   0x010  ESTOP      host->board  1    no   (any DLC is honoured)
 *   0x020  FAULT      board->host  5    no
 *   0x100  FORCE_CMD  host->board  5    every sample
 *   0x180  TELEM_A    board->host  8    every sample
 *   0x181  TELEM_B    board->host  8    every sample
 *   0x200  CONTROL    host->board  4    no   (multiplexed by op: HELLO, CLEAR_FAULT, ZERO)
 *   0x280  ACK        board->host  3    no
 *   0x300  CONFIG     host->board  5    no   (multiplexed by page, staged, applied by COMMIT)
 *   0x380  INFO       board->host  5    no   (multiplexed by page: the HELLO reply)
 *
 * CAN has no room for 32-bit fields in the two telemetry frames, so on CAN the encoder counts
 * are int24 (saturated, +-8388607 counts = +-37 m at 226600 counts/m), the board time is the low
 * 24 bits of the microsecond clock, status and faults are their low bytes, the force is int16
 * millinewtons, and sequence numbers are 8 bits. The serial link carries the full widths.
 */
#ifndef ECP_PROTO_CAN_H
#define ECP_PROTO_CAN_H

#include <stdint.h>

#include "ecp_compiler.h"

#include "proto.h"

#define ECP_CAN_ID_ESTOP 0x010u
#define ECP_CAN_ID_FAULT 0x020u
#define ECP_CAN_ID_FORCE_CMD 0x100u
#define ECP_CAN_ID_TELEM_A 0x180u
#define ECP_CAN_ID_TELEM_B 0x181u
#define ECP_CAN_ID_CONTROL 0x200u
#define ECP_CAN_ID_ACK 0x280u
#define ECP_CAN_ID_CONFIG 0x300u
#define ECP_CAN_ID_INFO 0x380u

#define ECP_CAN_DLC_ESTOP 1u
#define ECP_CAN_DLC_FAULT 5u
#define ECP_CAN_DLC_FORCE_CMD 5u
#define ECP_CAN_DLC_TELEM 8u
#define ECP_CAN_DLC_CONTROL 4u
#define ECP_CAN_DLC_ACK 3u
#define ECP_CAN_DLC_CONFIG 5u
#define ECP_CAN_DLC_INFO 5u

/* CONTROL ops (byte 0) */
#define ECP_CAN_OP_HELLO 1u
#define ECP_CAN_OP_CLEAR_FAULT 2u
#define ECP_CAN_OP_ZERO 3u

/* CONFIG pages (byte 0); value in bytes 1..4 */
#define ECP_CAN_CFG_COMMIT 0u
#define ECP_CAN_CFG_WATCHDOG_US 1u
#define ECP_CAN_CFG_FORCE_LIMIT_MN 2u
#define ECP_CAN_CFG_TRAVEL_MIN1 3u
#define ECP_CAN_CFG_TRAVEL_MAX1 4u
#define ECP_CAN_CFG_TRAVEL_MIN2 5u
#define ECP_CAN_CFG_TRAVEL_MAX2 6u
#define ECP_CAN_CFG_FLAGS 7u
#define ECP_CAN_CFG_ENC_JUMP_MAX 8u
#define ECP_CAN_CFG_PAGES 9u

/* INFO pages (byte 0); see ecp_can_pack_info */
#define ECP_CAN_INFO_VERSIONS 0u
#define ECP_CAN_INFO_BOARD 1u
#define ECP_CAN_INFO_SAMPLE_PERIOD_US 2u
#define ECP_CAN_INFO_COUNTS_PER_M1 3u
#define ECP_CAN_INFO_COUNTS_PER_M2 4u
#define ECP_CAN_INFO_FORCE_LIMIT_MAX_MN 5u
#define ECP_CAN_INFO_FORCE_LIMIT_MN 6u
#define ECP_CAN_INFO_DAC_FULL_SCALE_MN 7u
#define ECP_CAN_INFO_WATCHDOG_MIN_US 8u
#define ECP_CAN_INFO_WATCHDOG_MAX_US 9u
#define ECP_CAN_INFO_WATCHDOG_US 10u
#define ECP_CAN_INFO_PAGES 11u

#define ECP_CAN_ENC_MAX 8388607
#define ECP_CAN_ENC_MIN (-8388607)

typedef struct {
    uint16_t id;
    uint8_t dlc;
    uint8_t data[8];
} ecp_can_frame_t;

/* Cyclic frames. The CAN seq fields are 8 bits: the low byte of the serial-width counters. */
void ecp_can_pack_force_cmd(const ecp_force_command_t *m, uint8_t seq, ecp_can_frame_t *f);
ECP_MUST_CHECK int ecp_can_unpack_force_cmd(const ecp_can_frame_t *f, ecp_force_command_t *m, uint8_t *seq);
/* Telemetry: m->enc saturated to int24, m->force_mn to int16, time/status/faults truncated.
 * seq is the low byte of the sample number; both frames carry it so the host can pair them. */
void ecp_can_pack_telem(const ecp_telemetry_t *m, uint8_t seq, ecp_can_frame_t *a, ecp_can_frame_t *b);
ECP_MUST_CHECK int ecp_can_unpack_telem_a(const ecp_can_frame_t *f, int32_t enc[2], uint8_t *cmd_seq, uint8_t *seq);
ECP_MUST_CHECK int ecp_can_unpack_telem_b(const ecp_can_frame_t *f, uint32_t *time_us24, uint8_t *status, uint8_t *faults, int16_t *force_mn, uint8_t *seq);

/* Sporadic frames. The unpackers return 0, -1 for a malformed frame (wrong id or DLC, unknown op
 * or page), or ECP_UNPACK_UNDEFINED_BITS when op/page are known but the argument or value has
 * undefined bits or does not fit its field (a ZERO mask above bit 1, CONFIG flags above bit 0, an
 * enc_jump_max above 16 bits, a COMMIT value other than 0): the fields are filled so that the
 * board can answer NACK(MALFORMED) for that op or page. FAULT: ECP_UNPACK_UNDEFINED_BITS when a
 * fault word has an undefined bit (the receiver fails closed). */
void ecp_can_pack_control(uint8_t op, uint8_t seq, uint16_t arg, ecp_can_frame_t *f);
ECP_MUST_CHECK int ecp_can_unpack_control(const ecp_can_frame_t *f, uint8_t *op, uint8_t *seq, uint16_t *arg);
void ecp_can_pack_config(uint8_t page, uint32_t value, ecp_can_frame_t *f);
ECP_MUST_CHECK int ecp_can_unpack_config(const ecp_can_frame_t *f, uint8_t *page, uint32_t *value);
/* 1 if value fits CONFIG page `page` (0..ECP_CAN_CFG_PAGES-1) without truncation or undefined bits. */
int ecp_can_config_value_ok(uint8_t page, uint32_t value);
void ecp_can_pack_ack(uint8_t kind, uint8_t code, uint8_t ref, ecp_can_frame_t *f);
ECP_MUST_CHECK int ecp_can_unpack_ack(const ecp_can_frame_t *f, uint8_t *kind, uint8_t *code, uint8_t *ref);
void ecp_can_pack_fault(uint16_t faults, uint16_t new_faults, uint8_t sample, ecp_can_frame_t *f);
ECP_MUST_CHECK int ecp_can_unpack_fault(const ecp_can_frame_t *f, uint16_t *faults, uint16_t *new_faults, uint8_t *sample);
void ecp_can_pack_estop(uint8_t reason, ecp_can_frame_t *f);
/* INFO page `page` (0..ECP_CAN_INFO_PAGES-1) of a HELLO reply. Returns -1 for a bad page. */
ECP_MUST_CHECK int ecp_can_pack_info(const ecp_hello_reply_t *m, uint8_t page, ecp_can_frame_t *f);
/* Fill the fields of m carried by one INFO frame; returns the page, or -1 if malformed. */
ECP_MUST_CHECK int ecp_can_unpack_info(const ecp_can_frame_t *f, ecp_hello_reply_t *m);

#endif /* ECP_PROTO_CAN_H */
