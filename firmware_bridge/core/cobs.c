/* cobs.c - COBS encoder/decoder, see cobs.h. */
#include "cobs.h"

size_t ecp_cobs_encode(const uint8_t *src, size_t n, uint8_t *dst, size_t cap)
{
    size_t code_pos = 0; /* where the current block's code byte goes */
    size_t out = 1;      /* next free output position */
    uint8_t code = 1;    /* 1 + length of the current run of non-zero bytes */
    size_t i;

    if (cap < 1u) {
        return 0;
    }
    for (i = 0; i < n; ++i) {
        if (src[i] == 0u) {
            dst[code_pos] = code;
            code = 1;
            code_pos = out;
            if (out >= cap) {
                return 0;
            }
            ++out;
        } else {
            if (out >= cap) {
                return 0;
            }
            dst[out++] = src[i];
            ++code;
            if (code == 0xFFu) {
                dst[code_pos] = code;
                code = 1;
                if (i + 1u == n) {
                    return out; /* input ends on a full run: no trailing code byte */
                }
                code_pos = out;
                if (out >= cap) {
                    return 0;
                }
                ++out;
            }
        }
    }
    dst[code_pos] = code;
    return out;
}

ecp_cobs_result_t ecp_cobs_decode(const uint8_t *src, size_t n, uint8_t *dst, size_t cap, size_t *out_len)
{
    size_t i = 0;
    size_t o = 0;

    if (n == 0u) {
        return ECP_COBS_ERR_EMPTY;
    }
    while (i < n) {
        uint8_t code = src[i++];
        size_t k;
        if (code == 0u) {
            return ECP_COBS_ERR_ZERO;
        }
        if ((size_t)(code - 1u) > n - i) {
            return ECP_COBS_ERR_TRUNCATED;
        }
        for (k = 1; k < code; ++k) {
            uint8_t b = src[i++];
            if (b == 0u) {
                return ECP_COBS_ERR_ZERO;
            }
            if (o >= cap) {
                return ECP_COBS_ERR_OVERFLOW;
            }
            dst[o++] = b;
        }
        if (code != 0xFFu && i < n) {
            if (o >= cap) {
                return ECP_COBS_ERR_OVERFLOW;
            }
            dst[o++] = 0u;
        }
    }
    *out_len = o;
    return ECP_COBS_OK;
}
