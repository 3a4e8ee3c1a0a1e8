/* The CAN mapping of the wire protocol (docs/protocol.md, "CAN mapping"): 11-bit ids
 * node_id << 5 | msg, little-endian payloads of at most 8 bytes, seq first in every computer->MCU
 * frame. Portable and allocation-free: the caller owns every buffer. */
#ifndef AINS_CAN_MAP_H
#define AINS_CAN_MAP_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "protocol.h"

#define CAN_MSG_BITS      5u
#define CAN_MSG_MASK      0x1Fu
#define CAN_NODE_MASK_ID  0x7E0u          /* acceptance mask: the node bits of the 11-bit id */
#define CAN_NODE_MIN      1u
#define CAN_NODE_MAX      15u
#define CAN_ID(node, msg) ((uint32_t)(((uint32_t)(node) << CAN_MSG_BITS) | (uint32_t)(msg)))
/* Flags a board ORs into a received frame's id (the SocketCAN convention). */
#define CAN_ID_EXT_FLAG   0x80000000u     /* 29-bit identifier */
#define CAN_ID_RTR_FLAG   0x40000000u     /* remote frame */

/* MCU -> computer message numbers (computer -> MCU numbers are the UART types 0x01..0x09). */
#define CANM_HEARTBEAT   0x10u
#define CANM_HELLO       0x11u
#define CANM_HELLO_BUILD 0x12u
#define CANM_PARAM_ACK   0x13u
#define CANM_FAULT       0x14u
#define CANM_TEL_STATE   0x15u
#define CANM_TEL_MOTION  0x16u
#define CANM_TEL_POWER   0x17u
#define CANM_TEL_RX      0x18u
#define CANM_TEL_ERRORS  0x19u
#define CANM_TEL_SAFETY  0x1Au

#define CAN_HEARTBEAT_MS   100u
#define CAN_MAP_MAX_FRAMES 6u             /* TELEMETRY: six frames */

typedef struct {
    uint32_t id;
    uint8_t len;
    uint8_t data[8];
} can_frame_t;

typedef enum {
    CAN_RX_OK = 0,      /* frame filled: hand it to the message handler */
    CAN_RX_IGNORED,     /* extended, remote or another node's frame: not counted */
    CAN_RX_UNKNOWN,     /* unknown message number for this direction: count as unknown type */
    CAN_RX_LENGTH       /* DLC wrong for the message: count as a length error, drop */
} can_rx_verdict_t;

/* DLC of a computer->MCU message number, or -1 when it is not one. */
int can_map_cmd_dlc(uint8_t msg);
/* MCU side: judge one received frame; on CAN_RX_OK fill f (type, seq, payload, len). */
can_rx_verdict_t can_map_decode(uint8_t node, uint32_t id, const uint8_t *data, uint8_t len,
                                proto_frame_t *f);
/* MCU side: the CAN frames of one outgoing message (HELLO, TELEMETRY, PARAM_ACK, FAULT) into
 * out[CAN_MAP_MAX_FRAMES]; returns how many (0: wrong payload length or no CAN form). */
size_t can_map_encode(uint8_t node, uint8_t type, uint16_t seq, const uint8_t *payload, size_t len,
                      can_frame_t *out);
/* MCU side: the HEARTBEAT frame. */
void can_map_heartbeat(uint8_t node, uint8_t state, uint16_t faults, uint8_t tec, uint8_t rec,
                       uint16_t bus_offs, can_frame_t *out);
/* bxCAN BTR register value for bitrate from the APB1 clock: 1 + 11 + 2 = 14 tq per bit (sample
 * point 85.7 %), SJW 1; 0 when the clock is not an exact multiple (no bit-rate error allowed). */
uint32_t can_map_btr(uint32_t apb1_hz, uint32_t bitrate);
/* Computer side (tests, tools): one computer->MCU message as a frame; false if it has no CAN form. */
bool can_map_encode_cmd(uint8_t node, uint8_t type, uint16_t seq, const uint8_t *payload, size_t len,
                        can_frame_t *out);

#endif
