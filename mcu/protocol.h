/* Computer <-> MCU wire protocol, version 1 (docs/protocol.md): COBS framing (cobs.h),
 * CRC-16/CCITT-FALSE, message types and payload sizes. No allocation: every buffer is caller-owned,
 * sized by the macros. */
#ifndef AINS_PROTOCOL_H
#define AINS_PROTOCOL_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#define PROTO_VERSION       1u
#define PROTO_MAX_PAYLOAD   64u
#define PROTO_HEADER        4u                                   /* version, type, seq:u16 */
#define PROTO_MIN_CONTENT   (PROTO_HEADER + 2u)                  /* header + crc */
#define PROTO_MAX_CONTENT   (PROTO_MIN_CONTENT + PROTO_MAX_PAYLOAD)  /* 70 */
#define PROTO_MAX_ENCODED   72u                                  /* COBS bytes before the 0x00 */
#define PROTO_MAX_WIRE      (PROTO_MAX_ENCODED + 1u)             /* 73, with the delimiter */

/* Computer -> MCU */
#define MSG_SETPOINT         0x01u
#define MSG_ARM              0x02u
#define MSG_DISARM           0x03u
#define MSG_ESTOP            0x04u
#define MSG_CLEAR_FAULTS     0x05u
#define MSG_PARAM_SET        0x06u
#define MSG_PARAM_GET        0x07u
#define MSG_HELLO_REQUEST    0x08u
#define MSG_ENTER_BOOTLOADER 0x09u
/* MCU -> computer */
#define MSG_HELLO            0x81u
#define MSG_TELEMETRY        0x82u
#define MSG_PARAM_ACK        0x83u
#define MSG_FAULT            0x84u

#define LEN_SETPOINT   4u
#define LEN_PARAM_SET  5u
#define LEN_PARAM_GET  1u
#define LEN_BOOTLOADER 4u
#define LEN_HELLO      10u
#define LEN_TELEMETRY  44u
#define LEN_PARAM_ACK  6u
#define LEN_FAULT      5u

#define BOOTLOADER_MAGIC 0x544F4F42u /* "BOOT" */

/* Receiver verdicts; names match the test vectors (tests/vectors/frames.txt). */
typedef enum {
    PROTO_NONE = 0,   /* no frame finished with this byte (or an empty frame, ignored) */
    PROTO_OK,
    PROTO_CRC,
    PROTO_LENGTH,
    PROTO_COBS,
    PROTO_VERSION_ERR,
    PROTO_UNKNOWN
} proto_verdict_t;

typedef struct {
    uint8_t type;
    uint16_t seq;
    uint8_t len;
    uint8_t payload[PROTO_MAX_PAYLOAD];
} proto_frame_t;

/* Streaming decoder state: encoded bytes of the frame in progress. Zero-initialise to start. */
typedef struct {
    uint8_t buf[PROTO_MAX_ENCODED];
    uint8_t n;
    bool overflow;
} proto_decoder_t;

/* CRC-16/CCITT-FALSE continued from crc (start with 0xFFFF). */
uint16_t proto_crc16(uint16_t crc, const uint8_t *data, size_t len);
/* Exact payload length of a known type, or -1 for an unknown type. */
int proto_payload_len(uint8_t type);
/* Reset a decoder to wait for the start of a frame. */
void proto_decoder_reset(proto_decoder_t *d);
/* Feed one received byte; on a 0x00 returns the frame's verdict (frame filled for OK and UNKNOWN). */
proto_verdict_t proto_decode_byte(proto_decoder_t *d, uint8_t byte, proto_frame_t *frame);
/* Build one wire frame (COBS + 0x00) into wire; returns its length, or 0 if it does not fit. */
size_t proto_build(uint8_t *wire, size_t cap, uint8_t type, uint16_t seq,
                   const uint8_t *payload, size_t len);

/* Little-endian field helpers (the wire is little-endian on every board). */
static inline uint16_t proto_get_u16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static inline uint32_t proto_get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}
static inline void proto_put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static inline void proto_put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);
}

#endif
