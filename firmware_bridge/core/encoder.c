/* encoder.c - 16 -> 32 bit quadrature count extension, see encoder.h. */
#include "encoder.h"

void ecp_encoder_init(ecp_encoder_t *e)
{
    e->count = 0;
    e->last_raw = 0;
    e->primed = 0;
    e->saturated = 0;
}

int32_t ecp_wrap_delta16(uint16_t a, uint16_t b)
{
    uint16_t d = (uint16_t)(b - a); /* modulo 2^16, well defined on unsigned */
    return d >= 0x8000u ? (int32_t)d - 0x10000 : (int32_t)d;
}

int32_t ecp_encoder_update(ecp_encoder_t *e, uint16_t raw)
{
    int32_t d;
    if (!e->primed) {
        e->last_raw = raw;
        e->primed = 1;
        return 0;
    }
    d = ecp_wrap_delta16(e->last_raw, raw);
    e->last_raw = raw;
    if (d > 0 && e->count > INT32_MAX - d) {
        e->count = INT32_MAX;
        e->saturated = 1;
    } else if (d < 0 && e->count < INT32_MIN - d) {
        e->count = INT32_MIN;
        e->saturated = 1;
    } else {
        e->count += d;
    }
    return d;
}

void ecp_encoder_zero(ecp_encoder_t *e)
{
    e->count = 0;
    e->saturated = 0;
}
