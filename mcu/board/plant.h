/* The plant records (docs/protocol.md "Plant port"): what the simulator and the host and QEMU boards
 * exchange in place of pins. PLANT_IN carries encoder counts and battery voltage to the MCU,
 * PLANT_OUT the motor outputs back. One layout for both boards (tests/hil_sim packs the same). */
#ifndef AINS_PLANT_H
#define AINS_PLANT_H

#include <stdint.h>
#include <string.h>

#include "../protocol.h"

#define PLANT_IN_LEN        32u   /* simulator -> MCU */
#define PLANT_OUT_LEN       24u   /* MCU -> simulator */
#define PLANT_KIND_STEP     1u    /* PLANT_IN kind */
#define PLANT_KIND_OUTPUTS  2u    /* PLANT_OUT kind */

/* PLANT_IN field offsets */
#define PLANT_IN_KIND       0u    /* u8 */
#define PLANT_IN_ENC_A      4u    /* i32: cumulative count, left wheel (Ackermann: drive wheel) */
#define PLANT_IN_ENC_B      8u    /* i32: right wheel */
#define PLANT_IN_BATTERY    12u   /* u16 mV */
#define PLANT_IN_TIME_US    16u   /* u64: lockstep target time; QEMU: the counts' sample time */
#define PLANT_IN_LINK_RX    24u   /* u32: lockstep: link bytes to wait for */
#define PLANT_IN_HOLD_MS    28u   /* u32: QEMU: the clock stops there (0 = runs free) */

/* PLANT_OUT field offsets */
#define PLANT_OUT_KIND      0u    /* u8 */
#define PLANT_OUT_STATE     1u    /* u8 MCU state */
#define PLANT_OUT_FAULTS    2u    /* u16 latched fault bits */
#define PLANT_OUT_A         4u    /* i16 as TELEMETRY out_a */
#define PLANT_OUT_B         6u    /* i16 as TELEMETRY out_b */
#define PLANT_OUT_UART_TX   12u   /* u32: host build: bytes written to the UART so far (QEMU: 0) */
#define PLANT_OUT_TIME_US   16u   /* u64: the MCU clock when the outputs were written */

/* One PLANT_IN record, unpacked. */
typedef struct {
    uint8_t kind;
    int32_t enc_a;
    int32_t enc_b;
    uint16_t battery_mv;
    uint64_t time_us;
    uint32_t link_rx_total;
    uint32_t hold_ms;
} plant_in_t;

/* One PLANT_OUT record, before packing. */
typedef struct {
    uint8_t state;
    uint16_t faults;
    int16_t out_a;
    int16_t out_b;
    uint32_t uart_tx_total;
    uint64_t time_us;
} plant_out_t;

static inline uint64_t plant_get_u64(const uint8_t *p)
{
    return (uint64_t)proto_get_u32(p) | ((uint64_t)proto_get_u32(p + 4) << 32);
}

/* Unpack a PLANT_IN record (PLANT_IN_LEN bytes). */
static inline void plant_in_parse(const uint8_t *p, plant_in_t *r)
{
    r->kind = p[PLANT_IN_KIND];
    r->enc_a = (int32_t)proto_get_u32(&p[PLANT_IN_ENC_A]);
    r->enc_b = (int32_t)proto_get_u32(&p[PLANT_IN_ENC_B]);
    r->battery_mv = proto_get_u16(&p[PLANT_IN_BATTERY]);
    r->time_us = plant_get_u64(&p[PLANT_IN_TIME_US]);
    r->link_rx_total = proto_get_u32(&p[PLANT_IN_LINK_RX]);
    r->hold_ms = proto_get_u32(&p[PLANT_IN_HOLD_MS]);
}

/* Pack a PLANT_OUT record into p (PLANT_OUT_LEN bytes; reserved bytes zero). */
static inline void plant_out_pack(uint8_t *p, const plant_out_t *r)
{
    memset(p, 0, PLANT_OUT_LEN);
    p[PLANT_OUT_KIND] = PLANT_KIND_OUTPUTS;
    p[PLANT_OUT_STATE] = r->state;
    proto_put_u16(&p[PLANT_OUT_FAULTS], r->faults);
    proto_put_u16(&p[PLANT_OUT_A], (uint16_t)r->out_a);
    proto_put_u16(&p[PLANT_OUT_B], (uint16_t)r->out_b);
    proto_put_u32(&p[PLANT_OUT_UART_TX], r->uart_tx_total);
    proto_put_u32(&p[PLANT_OUT_TIME_US], (uint32_t)r->time_us);
    proto_put_u32(&p[PLANT_OUT_TIME_US + 4u], (uint32_t)(r->time_us >> 32));
}

#endif
