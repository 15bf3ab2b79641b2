/*
 * encoder.h - extend a 16-bit hardware quadrature counter to a signed 32-bit position.
 *
 * The timer counts up and down modulo 2^16. Each tick the new raw value is compared with the
 * previous one; the difference taken modulo 2^16 and read as a signed 16-bit number is the
 * motion since the last tick, which is exact as long as the cart moves less than 32767 counts
 * per tick (about 145 m/s at 226600 counts/m and 1 kHz). The accumulated count saturates at the
 * int32 range instead of overflowing (signed overflow is undefined behaviour in C).
 */
#ifndef ECP_ENCODER_H
#define ECP_ENCODER_H

#include <stdint.h>

typedef struct {
    int32_t count;     /* extended position, counts */
    uint16_t last_raw; /* raw timer value at the previous update */
    uint8_t primed;    /* 0 until the first update has latched a reference */
    uint8_t saturated; /* set when count hit the int32 range */
} ecp_encoder_t;

void ecp_encoder_init(ecp_encoder_t *e);

/* Wrap-safe difference b - a of two 16-bit counter readings, in [-32768, 32767]. */
int32_t ecp_wrap_delta16(uint16_t a, uint16_t b);

/* Feed a new raw reading; returns the delta applied (0 on the first, priming call). */
int32_t ecp_encoder_update(ecp_encoder_t *e, uint16_t raw);

/* Set the extended position to zero (keeps the raw reference). */
void ecp_encoder_zero(ecp_encoder_t *e);

#endif /* ECP_ENCODER_H */
