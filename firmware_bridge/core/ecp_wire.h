/*
 * ecp_wire.h - little-endian load/store helpers for the ECP-210 bridge wire formats.
 *
 * Every multi-byte field on the wire (serial and CAN) is little-endian. These helpers do the
 * byte shuffling explicitly so that the codec is independent of the CPU's byte order and never
 * performs an unaligned access. Signed conversions avoid implementation-defined casts of
 * out-of-range unsigned values (C99 6.3.1.3), so the result is the same on every compiler.
 */
#ifndef ECP_WIRE_H
#define ECP_WIRE_H

#include <stdint.h>
#include <string.h>

static inline void ecp_put_u8(uint8_t *p, uint8_t v) { p[0] = v; }

static inline void ecp_put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

static inline void ecp_put_u24(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
    p[2] = (uint8_t)((v >> 16) & 0xFFu);
}

static inline void ecp_put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
    p[2] = (uint8_t)((v >> 16) & 0xFFu);
    p[3] = (uint8_t)(v >> 24);
}

static inline uint16_t ecp_get_u16(const uint8_t *p)
{
    return (uint16_t)((uint16_t)p[0] | ((uint16_t)p[1] << 8));
}

static inline uint32_t ecp_get_u24(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16);
}

static inline uint32_t ecp_get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

/* Two's-complement reinterpretation. Signed -> unsigned is defined by C (reduction modulo 2^N);
 * unsigned -> signed is written out so that it never relies on implementation-defined casts. */
static inline uint32_t ecp_i32_to_u32(int32_t v) { return (uint32_t)v; }

static inline int32_t ecp_u32_to_i32(uint32_t v)
{
    return v <= 0x7FFFFFFFu ? (int32_t)v : (int32_t)(v - 0x80000000u) + INT32_MIN;
}

static inline uint16_t ecp_i16_to_u16(int16_t v) { return (uint16_t)v; }

static inline int16_t ecp_u16_to_i16(uint16_t v)
{
    return v <= 0x7FFFu ? (int16_t)v : (int16_t)((int32_t)v - 65536);
}

/* Sign-extend a 24-bit two's-complement field. */
static inline int32_t ecp_u24_to_i32(uint32_t v)
{
    v &= 0xFFFFFFu;
    return v <= 0x7FFFFFu ? (int32_t)v : (int32_t)v - 0x1000000;
}

static inline void ecp_put_i16(uint8_t *p, int16_t v) { ecp_put_u16(p, ecp_i16_to_u16(v)); }
static inline void ecp_put_i32(uint8_t *p, int32_t v) { ecp_put_u32(p, ecp_i32_to_u32(v)); }
static inline int16_t ecp_get_i16(const uint8_t *p) { return ecp_u16_to_i16(ecp_get_u16(p)); }
static inline int32_t ecp_get_i32(const uint8_t *p) { return ecp_u32_to_i32(ecp_get_u32(p)); }
static inline int32_t ecp_get_i24(const uint8_t *p) { return ecp_u24_to_i32(ecp_get_u24(p)); }
static inline void ecp_put_i24(uint8_t *p, int32_t v) { ecp_put_u24(p, ecp_i32_to_u32(v) & 0xFFFFFFu); }

/* IEEE 754 binary32, little-endian. The build asserts sizeof(float) == 4 (see proto.c). */
static inline void ecp_put_f32(uint8_t *p, float f)
{
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    ecp_put_u32(p, u);
}

static inline float ecp_get_f32(const uint8_t *p)
{
    uint32_t u = ecp_get_u32(p);
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

#endif /* ECP_WIRE_H */
