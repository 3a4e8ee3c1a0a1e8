/* The board interface: everything the portable core (motor_ctrl.c, protocol.c, control.c, params.c)
 * needs from a board. One board file (board/<name>.c) implements all of it; interrupt handlers only
 * push into ring buffers, the work runs in the main context. */
#ifndef AINS_HAL_H
#define AINS_HAL_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

/* Board ids as reported in HELLO. */
#define BOARD_HOST          0u
#define BOARD_STM32F405     1u
#define BOARD_NETDUINOPLUS2 2u
#define BOARD_STM32F405_HIL 3u   /* a real STM32F405 with the plant port on USART2 (make hil) */

void hal_init(void);                                          /* clocks, pins, peripherals; outputs off */
size_t hal_uart_read(uint8_t *buf, size_t cap);               /* link bytes received so far (non-blocking) */
size_t hal_uart_write(const uint8_t *buf, size_t len);        /* queue link bytes; returns bytes accepted */
bool hal_can_send(uint32_t id, const uint8_t *data, uint8_t len); /* queue one standard CAN frame (len <= 8) */
bool hal_can_recv(uint32_t *id, uint8_t *data, uint8_t *len); /* pop one received frame (data[8]; id | CAN_ID_EXT/RTR_FLAG) */
bool hal_can_bus_off(void);                                   /* the CAN controller is bus-off */
void hal_can_counters(uint8_t *tec, uint8_t *rec, uint16_t *bus_offs); /* error counters, bus-off entries */
void hal_outputs_config(uint8_t drive_type);                  /* 0: 20 kHz H-bridge PWM, 1: 50 Hz servo+ESC */
void hal_outputs_write(int16_t out_a, int16_t out_b);         /* duty in permille (signed) or pulse us; 0 = off */
void hal_encoders_read(int32_t *enc_a, int32_t *enc_b);       /* cumulative encoder counts, left/right */
uint16_t hal_battery_mv(void);                                /* battery voltage from the ADC, mV */
uint32_t hal_millis(void);                                    /* milliseconds since boot (wraps) */
uint64_t hal_micros(void);                                    /* microseconds since boot */
void hal_iwdg_kick(void);                                     /* reload the hardware watchdog (control tick only) */
bool hal_reset_was_iwdg(void);                                /* this boot followed a hardware-watchdog reset */
void hal_enter_bootloader(void);                              /* outputs off, jump to the ROM bootloader; no return */

#endif
