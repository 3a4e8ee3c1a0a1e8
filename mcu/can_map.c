/* The CAN mapping of the wire protocol (docs/protocol.md, "CAN mapping"). */
#include "can_map.h"

#include <string.h>

int can_map_cmd_dlc(uint8_t msg)
{
    switch (msg) {
    case MSG_SETPOINT:
    case MSG_ARM:
    case MSG_DISARM:
    case MSG_ESTOP:
    case MSG_CLEAR_FAULTS:
    case MSG_PARAM_SET:
    case MSG_PARAM_GET:
    case MSG_HELLO_REQUEST:
    case MSG_ENTER_BOOTLOADER: return 2 + proto_payload_len(msg);
    default:                   return -1;
    }
}

can_rx_verdict_t can_map_decode(uint8_t node, uint32_t id, const uint8_t *data, uint8_t len,
                                proto_frame_t *f)
{
    if ((id & (CAN_ID_EXT_FLAG | CAN_ID_RTR_FLAG)) != 0u || id > 0x7FFu ||
        (id >> CAN_MSG_BITS) != node) {
        return CAN_RX_IGNORED;
    }
    uint8_t msg = (uint8_t)(id & CAN_MSG_MASK);
    int want = can_map_cmd_dlc(msg);
    if (want < 0) {
        return CAN_RX_UNKNOWN;       /* incl. the MCU->computer numbers (a loopback) */
    }
    if (len != (uint8_t)want) {
        return CAN_RX_LENGTH;
    }
    f->type = msg;
    f->seq = proto_get_u16(data);
    f->len = (uint8_t)(len - 2u);
    memcpy(f->payload, data + 2, f->len);
    return CAN_RX_OK;
}

static void put(can_frame_t *fr, uint8_t node, uint8_t msg, const uint8_t *seq2,
                const uint8_t *a, size_t na, const uint8_t *b, size_t nb)
{
    size_t n = 0;
    fr->id = CAN_ID(node, msg);
    if (seq2 != NULL) {
        fr->data[n++] = seq2[0];
        fr->data[n++] = seq2[1];
    }
    memcpy(fr->data + n, a, na);
    n += na;
    if (nb) {
        memcpy(fr->data + n, b, nb);
        n += nb;
    }
    fr->len = (uint8_t)n;
}

size_t can_map_encode(uint8_t node, uint8_t type, uint16_t seq, const uint8_t *p, size_t len,
                      can_frame_t *out)
{
    uint8_t s[2];
    proto_put_u16(s, seq);
    if (proto_payload_len(type) != (int)len) {
        return 0;
    }
    switch (type) {
    case MSG_HELLO:
        put(&out[0], node, CANM_HELLO, s, p, 4, p + 8, 2);
        put(&out[1], node, CANM_HELLO_BUILD, s, p + 4, 4, NULL, 0);
        return 2;
    case MSG_PARAM_ACK:
        put(&out[0], node, CANM_PARAM_ACK, s, p, LEN_PARAM_ACK, NULL, 0);
        return 1;
    case MSG_FAULT:
        put(&out[0], node, CANM_FAULT, s, p, LEN_FAULT, NULL, 0);
        return 1;
    case MSG_TELEMETRY:
        put(&out[0], node, CANM_TEL_STATE, s, p, 6, NULL, 0);
        put(&out[1], node, CANM_TEL_MOTION, NULL, p + 6, 8, NULL, 0);
        put(&out[2], node, CANM_TEL_POWER, NULL, p + 14, 6, NULL, 0);
        put(&out[3], node, CANM_TEL_RX, NULL, p + 20, 8, NULL, 0);
        put(&out[4], node, CANM_TEL_ERRORS, NULL, p + 28, 8, NULL, 0);
        put(&out[5], node, CANM_TEL_SAFETY, NULL, p + 36, 8, NULL, 0);
        return 6;
    default:
        return 0;
    }
}

void can_map_heartbeat(uint8_t node, uint8_t state, uint16_t faults, uint8_t tec, uint8_t rec,
                       uint16_t bus_offs, can_frame_t *out)
{
    out->id = CAN_ID(node, CANM_HEARTBEAT);
    out->len = 8;
    out->data[0] = PROTO_VERSION;
    out->data[1] = state;
    proto_put_u16(&out->data[2], faults);
    out->data[4] = tec;
    out->data[5] = rec;
    proto_put_u16(&out->data[6], bus_offs);
}

bool can_map_encode_cmd(uint8_t node, uint8_t type, uint16_t seq, const uint8_t *payload, size_t len,
                        can_frame_t *out)
{
    int dlc = can_map_cmd_dlc(type);
    if (dlc < 0 || (size_t)dlc != len + 2u) {
        return false;
    }
    uint8_t s[2];
    proto_put_u16(s, seq);
    put(out, node, type, s, payload, len, NULL, 0);
    return true;
}

uint32_t can_map_btr(uint32_t apb1_hz, uint32_t bitrate)
{
    const uint32_t tq = 1u + 11u + 2u;
    if (bitrate == 0u || apb1_hz % (tq * bitrate) != 0u) {
        return 0u;
    }
    uint32_t brp = apb1_hz / (tq * bitrate);
    if (brp < 1u || brp > 1024u) {
        return 0u;
    }
    return (brp - 1u) | ((11u - 1u) << 16) | ((2u - 1u) << 20) | ((1u - 1u) << 24);
}
