/* Framing for the computer <-> MCU link: COBS + CRC-16/CCITT-FALSE (docs/protocol.md). */
#include "protocol.h"

#include <string.h>

#include "cobs.h"

/* the receive buffer holds the largest valid encoded frame */
_Static_assert(PROTO_MAX_ENCODED >= COBS_ENCODE_MAX(PROTO_MAX_CONTENT), "PROTO_MAX_ENCODED too small");

/* CRC-16/CCITT-FALSE table (poly 0x1021, MSB first); 512 bytes of flash buys byte-at-a-time speed. */
static const uint16_t crc_table[256] = {
    0x0000, 0x1021, 0x2042, 0x3063, 0x4084, 0x50A5, 0x60C6, 0x70E7,
    0x8108, 0x9129, 0xA14A, 0xB16B, 0xC18C, 0xD1AD, 0xE1CE, 0xF1EF,
    0x1231, 0x0210, 0x3273, 0x2252, 0x52B5, 0x4294, 0x72F7, 0x62D6,
    0x9339, 0x8318, 0xB37B, 0xA35A, 0xD3BD, 0xC39C, 0xF3FF, 0xE3DE,
    0x2462, 0x3443, 0x0420, 0x1401, 0x64E6, 0x74C7, 0x44A4, 0x5485,
    0xA56A, 0xB54B, 0x8528, 0x9509, 0xE5EE, 0xF5CF, 0xC5AC, 0xD58D,
    0x3653, 0x2672, 0x1611, 0x0630, 0x76D7, 0x66F6, 0x5695, 0x46B4,
    0xB75B, 0xA77A, 0x9719, 0x8738, 0xF7DF, 0xE7FE, 0xD79D, 0xC7BC,
    0x48C4, 0x58E5, 0x6886, 0x78A7, 0x0840, 0x1861, 0x2802, 0x3823,
    0xC9CC, 0xD9ED, 0xE98E, 0xF9AF, 0x8948, 0x9969, 0xA90A, 0xB92B,
    0x5AF5, 0x4AD4, 0x7AB7, 0x6A96, 0x1A71, 0x0A50, 0x3A33, 0x2A12,
    0xDBFD, 0xCBDC, 0xFBBF, 0xEB9E, 0x9B79, 0x8B58, 0xBB3B, 0xAB1A,
    0x6CA6, 0x7C87, 0x4CE4, 0x5CC5, 0x2C22, 0x3C03, 0x0C60, 0x1C41,
    0xEDAE, 0xFD8F, 0xCDEC, 0xDDCD, 0xAD2A, 0xBD0B, 0x8D68, 0x9D49,
    0x7E97, 0x6EB6, 0x5ED5, 0x4EF4, 0x3E13, 0x2E32, 0x1E51, 0x0E70,
    0xFF9F, 0xEFBE, 0xDFDD, 0xCFFC, 0xBF1B, 0xAF3A, 0x9F59, 0x8F78,
    0x9188, 0x81A9, 0xB1CA, 0xA1EB, 0xD10C, 0xC12D, 0xF14E, 0xE16F,
    0x1080, 0x00A1, 0x30C2, 0x20E3, 0x5004, 0x4025, 0x7046, 0x6067,
    0x83B9, 0x9398, 0xA3FB, 0xB3DA, 0xC33D, 0xD31C, 0xE37F, 0xF35E,
    0x02B1, 0x1290, 0x22F3, 0x32D2, 0x4235, 0x5214, 0x6277, 0x7256,
    0xB5EA, 0xA5CB, 0x95A8, 0x8589, 0xF56E, 0xE54F, 0xD52C, 0xC50D,
    0x34E2, 0x24C3, 0x14A0, 0x0481, 0x7466, 0x6447, 0x5424, 0x4405,
    0xA7DB, 0xB7FA, 0x8799, 0x97B8, 0xE75F, 0xF77E, 0xC71D, 0xD73C,
    0x26D3, 0x36F2, 0x0691, 0x16B0, 0x6657, 0x7676, 0x4615, 0x5634,
    0xD94C, 0xC96D, 0xF90E, 0xE92F, 0x99C8, 0x89E9, 0xB98A, 0xA9AB,
    0x5844, 0x4865, 0x7806, 0x6827, 0x18C0, 0x08E1, 0x3882, 0x28A3,
    0xCB7D, 0xDB5C, 0xEB3F, 0xFB1E, 0x8BF9, 0x9BD8, 0xABBB, 0xBB9A,
    0x4A75, 0x5A54, 0x6A37, 0x7A16, 0x0AF1, 0x1AD0, 0x2AB3, 0x3A92,
    0xFD2E, 0xED0F, 0xDD6C, 0xCD4D, 0xBDAA, 0xAD8B, 0x9DE8, 0x8DC9,
    0x7C26, 0x6C07, 0x5C64, 0x4C45, 0x3CA2, 0x2C83, 0x1CE0, 0x0CC1,
    0xEF1F, 0xFF3E, 0xCF5D, 0xDF7C, 0xAF9B, 0xBFBA, 0x8FD9, 0x9FF8,
    0x6E17, 0x7E36, 0x4E55, 0x5E74, 0x2E93, 0x3EB2, 0x0ED1, 0x1EF0,
};

uint16_t proto_crc16(uint16_t crc, const uint8_t *data, size_t len)
{
    for (size_t i = 0; i < len; i++) {
        crc = (uint16_t)((crc << 8) ^ crc_table[((crc >> 8) ^ data[i]) & 0xFFu]);
    }
    return crc;
}

int proto_payload_len(uint8_t type)
{
    switch (type) {
    case MSG_SETPOINT:         return (int)LEN_SETPOINT;
    case MSG_ARM:
    case MSG_DISARM:
    case MSG_ESTOP:
    case MSG_CLEAR_FAULTS:
    case MSG_HELLO_REQUEST:    return 0;
    case MSG_PARAM_SET:        return (int)LEN_PARAM_SET;
    case MSG_PARAM_GET:        return (int)LEN_PARAM_GET;
    case MSG_ENTER_BOOTLOADER: return (int)LEN_BOOTLOADER;
    case MSG_HELLO:            return (int)LEN_HELLO;
    case MSG_TELEMETRY:        return (int)LEN_TELEMETRY;
    case MSG_PARAM_ACK:        return (int)LEN_PARAM_ACK;
    case MSG_FAULT:            return (int)LEN_FAULT;
    default:                   return -1;
    }
}

void proto_decoder_reset(proto_decoder_t *d)
{
    d->n = 0;
    d->overflow = false;
}

static proto_verdict_t finish_frame(proto_decoder_t *d, proto_frame_t *frame)
{
    uint8_t content[PROTO_MAX_CONTENT];
    cobs_result_t r = cobs_decode(content, sizeof content, d->buf, d->n);
    if (r.status & COBS_MALFORMED) {
        return PROTO_COBS;
    }
    if (r.status != COBS_OK || r.len < PROTO_MIN_CONTENT || r.len > PROTO_MAX_CONTENT) {
        return PROTO_LENGTH;
    }
    size_t body = r.len - 2u;
    uint16_t crc = proto_get_u16(&content[body]);
    if (proto_crc16(0xFFFFu, content, body) != crc) {
        return PROTO_CRC;
    }
    if (content[0] != PROTO_VERSION) {
        return PROTO_VERSION_ERR;
    }
    size_t len = body - PROTO_HEADER;
    int want = proto_payload_len(content[1]);
    if (want >= 0 && (size_t)want != len) {
        return PROTO_LENGTH;
    }
    frame->type = content[1];
    frame->seq = proto_get_u16(&content[2]);
    frame->len = (uint8_t)len;
    memcpy(frame->payload, &content[PROTO_HEADER], len);
    return want < 0 ? PROTO_UNKNOWN : PROTO_OK;
}

proto_verdict_t proto_decode_byte(proto_decoder_t *d, uint8_t byte, proto_frame_t *frame)
{
    if (byte != 0u) {
        if (d->n < sizeof d->buf) {
            d->buf[d->n++] = byte;
        } else {
            d->overflow = true;
        }
        return PROTO_NONE;
    }
    proto_verdict_t v;
    if (d->overflow) {
        v = PROTO_LENGTH;
    } else if (d->n == 0u) {
        v = PROTO_NONE; /* empty frame: a flush, not counted */
    } else {
        v = finish_frame(d, frame);
    }
    proto_decoder_reset(d);
    return v;
}

size_t proto_build(uint8_t *wire, size_t cap, uint8_t type, uint16_t seq,
                   const uint8_t *payload, size_t len)
{
    uint8_t content[PROTO_MAX_CONTENT];
    if (len > PROTO_MAX_PAYLOAD || cap < PROTO_MAX_WIRE) {
        return 0;
    }
    content[0] = PROTO_VERSION;
    content[1] = type;
    proto_put_u16(&content[2], seq);
    if (len > 0u) {
        memcpy(&content[PROTO_HEADER], payload, len);
    }
    size_t body = PROTO_HEADER + len;
    proto_put_u16(&content[body], proto_crc16(0xFFFFu, content, body));
    cobs_result_t r = cobs_encode(wire, cap - 1u, content, body + 2u);
    if (r.status != COBS_OK) {
        return 0;
    }
    wire[r.len] = 0u;
    return r.len + 1u;
}
