/*
 * crc.h - CRC-32C (Castagnoli), the checksum of every serial frame.
 *
 * Parameters (Rocksoft model / reveng "CRC-32/ISCSI"): width 32, poly 0x1EDC6F41 (reflected
 * 0x82F63B78), init 0xFFFFFFFF, refin = refout = true, xorout 0xFFFFFFFF.
 * Check value: ecp_crc32c("123456789", 9) == 0xE3069283.
 * Table driven (1 KiB const table in flash), no state beyond the running value.
 */
#ifndef ECP_CRC_H
#define ECP_CRC_H

#include <stddef.h>
#include <stdint.h>

#define ECP_CRC32C_CHECK 0xE3069283u /* CRC-32C of the ASCII bytes "123456789" */

/* Start value for incremental use: crc = ECP_CRC32C_INIT; crc = ecp_crc32c_update(crc, ...);
 * result = crc ^ 0xFFFFFFFF. */
#define ECP_CRC32C_INIT 0xFFFFFFFFu

uint32_t ecp_crc32c_update(uint32_t crc, const uint8_t *data, size_t len);

/* One-shot CRC-32C of len bytes (data may be NULL when len == 0). */
uint32_t ecp_crc32c(const uint8_t *data, size_t len);

#endif /* ECP_CRC_H */
