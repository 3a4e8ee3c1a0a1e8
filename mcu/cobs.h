/* COBS (consistent overhead byte stuffing): the zero-free encoding of every frame and plant record.
 * cobs-c shape: caller-owned buffers, worst-case sizes as macros, a result {len, status}; the
 * decoder never writes past its capacity. Mirror of firmware/protocol/cobs.py (ctypes tests compare). */
#ifndef AINS_COBS_H
#define AINS_COBS_H

#include <stddef.h>
#include <stdint.h>

/* Worst-case encoded size of n bytes, without the 0x00 delimiter: n + max(1, ceil(n / 254)). */
#define COBS_ENCODE_MAX(n) ((size_t)(n) + ((size_t)(n) == 0u ? 1u : ((size_t)(n) + 253u) / 254u))
/* The same with the 0x00 delimiter that ends a frame on the wire. */
#define COBS_WIRE_MAX(n)   (COBS_ENCODE_MAX(n) + 1u)
/* Decoding never grows the data: n encoded bytes give at most n - 1 bytes. */
#define COBS_DECODE_MAX(n) ((size_t)(n) == 0u ? 0u : (size_t)(n) - 1u)

/* Status flags of a result (0 = ok). */
#define COBS_OK         0u
#define COBS_OVERFLOW   1u   /* the output did not fit in dst: nothing usable was written */
#define COBS_MALFORMED  2u   /* decode: a 0x00 inside, or a code byte pointing past the end */

typedef struct {
    size_t len;      /* bytes written to dst (0 unless status is COBS_OK) */
    uint8_t status;  /* COBS_OK or flags */
} cobs_result_t;

/* Encode src[0..n) into dst (capacity cap >= COBS_ENCODE_MAX(n)); no delimiter written. */
cobs_result_t cobs_encode(uint8_t *dst, size_t cap, const uint8_t *src, size_t n);
/* Decode src[0..n) (no delimiter) into dst (capacity cap); MALFORMED is judged before OVERFLOW. */
cobs_result_t cobs_decode(uint8_t *dst, size_t cap, const uint8_t *src, size_t n);

#endif
