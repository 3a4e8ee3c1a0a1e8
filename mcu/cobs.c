/* COBS encoder and decoder over caller-owned buffers (cobs.h). */
#include "cobs.h"

#include <string.h>

cobs_result_t cobs_encode(uint8_t *dst, size_t cap, const uint8_t *src, size_t n)
{
    cobs_result_t r = {0u, COBS_OK};
    if (cap < COBS_ENCODE_MAX(n)) {
        r.status = COBS_OVERFLOW;
        return r;
    }
    size_t out = 1;
    size_t code_at = 0;
    uint8_t code = 1;
    for (size_t i = 0; i < n; i++) {
        if (src[i] == 0u) {
            dst[code_at] = code;
            code_at = out++;
            code = 1;
            continue;
        }
        dst[out++] = src[i];
        code++;
        if (code == 0xFFu && i + 1u < n) {   /* a full block; none opens after the last byte */
            dst[code_at] = code;
            code_at = out++;
            code = 1;
        }
    }
    dst[code_at] = code;
    r.len = out;
    return r;
}

/* Well-formed COBS: no 0x00 anywhere, and every code byte's block ends inside src. Checked in
 * full before decoding, so MALFORMED wins over OVERFLOW (the "cobs" verdict comes first). */
static int well_formed(const uint8_t *src, size_t n)
{
    for (size_t i = 0; i < n; i++) {
        if (src[i] == 0u) {
            return 0;
        }
    }
    for (size_t i = 0; i < n; i += src[i]) {
        if (src[i] > n - i) {
            return 0;
        }
    }
    return 1;
}

cobs_result_t cobs_decode(uint8_t *dst, size_t cap, const uint8_t *src, size_t n)
{
    cobs_result_t r = {0u, COBS_OK};
    if (!well_formed(src, n)) {
        r.status = COBS_MALFORMED;
        return r;
    }
    size_t in = 0;
    size_t out = 0;
    while (in < n) {
        uint8_t code = src[in++];
        size_t run = (size_t)code - 1u;
        if (run > cap - out) {
            r.status = COBS_OVERFLOW;
            return r;
        }
        memcpy(&dst[out], &src[in], run);
        out += run;
        in += run;
        if (code != 0xFFu && in < n) {
            if (out >= cap) {
                r.status = COBS_OVERFLOW;
                return r;
            }
            dst[out++] = 0u;
        }
    }
    r.len = out;
    return r;
}
