/*
 * cobs.h - Consistent Overhead Byte Stuffing (Cheshire & Baker, 1999), allocation-free.
 *
 * A COBS-encoded block contains no 0x00 byte, so 0x00 can delimit frames on a byte stream and a
 * receiver resynchronises at the next 0x00 after any corruption. Overhead: at most one byte per
 * 254 bytes of input, plus one: ECP_COBS_MAX_ENCODED(n) = n + n / 254 + 1.
 *
 * Encoding convention: a run of 254 non-zero bytes is emitted as code 0xFF followed by the run,
 * with no trailing code byte when the input ends exactly there (as in the reference paper and the
 * Python `cobs` package). The decoder also accepts a redundant trailing 0x01 code.
 */
#ifndef ECP_COBS_H
#define ECP_COBS_H

#include <stddef.h>
#include <stdint.h>

#include "ecp_compiler.h"

#define ECP_COBS_MAX_ENCODED(n) ((n) + (n) / 254u + 1u)

/* Encode n bytes of src into dst (capacity cap). Returns the encoded length (>= 1), or 0 if the
 * output would not fit. No delimiter is written. src and dst must not overlap. */
ECP_MUST_CHECK size_t ecp_cobs_encode(const uint8_t *src, size_t n, uint8_t *dst, size_t cap);

typedef enum {
    ECP_COBS_OK = 0,
    ECP_COBS_ERR_ZERO = -1,      /* a 0x00 byte inside the encoded block */
    ECP_COBS_ERR_TRUNCATED = -2, /* a code byte points past the end of the block */
    ECP_COBS_ERR_OVERFLOW = -3,  /* decoded data does not fit in cap bytes */
    ECP_COBS_ERR_EMPTY = -4      /* zero-length block */
} ecp_cobs_result_t;

/* Decode the n encoded bytes of src (without the delimiter) into dst (capacity cap). dst may
 * equal src (in-place decoding is safe: the write position never passes the read position).
 * On success stores the decoded length in *out_len and returns ECP_COBS_OK. */
ECP_MUST_CHECK ecp_cobs_result_t ecp_cobs_decode(const uint8_t *src, size_t n, uint8_t *dst, size_t cap, size_t *out_len);

#endif /* ECP_COBS_H */
