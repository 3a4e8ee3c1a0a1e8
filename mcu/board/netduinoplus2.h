/* QEMU netduinoplus2 plant port (board/netduinoplus2.c): the motor outputs and encoder counts of the
 * emulated STM32F405 travel over USART2 (QEMU serial1) as COBS-framed PLANT_IN / PLANT_OUT records
 * (docs/qemu.md), since QEMU has no pins. board/stm32f405.c calls these under -DBOARD_QEMU. */
#ifndef AINS_NETDUINOPLUS2_H
#define AINS_NETDUINOPLUS2_H

#include <stdint.h>

#define QEMU_PLANT_TIMEOUT_MS 500u  /* no PLANT_IN for this long (after the first) -> PLANT_LOST */
#define QEMU_PLANT_EXTRAP_MAX_US 30000u /* encoder extrapolation from the last PLANT_IN, at most */

void qemu_plant_init(void);                                /* USART2 on, RX interrupt, TIM2 clock; battery 12 V */
uint64_t qemu_clock_us(void);                              /* microseconds since boot from TIM2 (1 MHz) */
void qemu_plant_poll(void);                                /* decode received PLANT_IN; plant-loss check */
void qemu_plant_outputs(int16_t out_a, int16_t out_b);     /* remember the outputs just written */
void qemu_plant_tick(uint32_t tick_ms);                   /* the control tick about to run (its ms) */
void qemu_plant_send(void);                                /* one PLANT_OUT (after every control tick) */
void qemu_plant_encoders(int32_t *enc_a, int32_t *enc_b);  /* latest PLANT_IN counts (0 before any) */
uint16_t qemu_plant_battery_mv(void);                      /* latest PLANT_IN battery (12000 before any) */

#endif
