/* The MCU program's portable core: state machine, command watchdog, command handling, 1 kHz
 * control tick, telemetry. A board's main() calls mc_init once, then mc_poll often and mc_tick
 * once per millisecond. */
#ifndef AINS_MOTOR_CTRL_H
#define AINS_MOTOR_CTRL_H

#include <stddef.h>
#include <stdint.h>

#define FW_MAJOR 0u
#define FW_MINOR 1u
#define FW_PATCH 0u

#ifndef BUILD_ID
#define BUILD_ID 0u   /* the Makefile passes -DBUILD_ID=0x... */
#endif

extern const uint32_t mc_build_id;  /* = BUILD_ID, reported in HELLO */

enum { ST_DISARMED = 0, ST_ARMED = 1, ST_STOPPING = 2, ST_FAULT = 3, ST_ESTOP = 4 };

#define FAULT_COMMAND_TIMEOUT 0x0001u
#define FAULT_ESTOP           0x0002u
#define FAULT_UNDERVOLTAGE    0x0004u
#define FAULT_IWDG_RESET      0x0008u
#define FAULT_CAN_BUS_OFF     0x0010u
#define FAULT_PLANT_LOST      0x0020u

#define UNDERVOLTAGE_TICKS 50u  /* battery below the limit this many ticks in a row raises the fault */

/* Reset all state (boots DISARMED), apply the board's drive type, send HELLO. */
void mc_init(uint8_t board, uint8_t drive_type);
/* Read the link bytes waiting on the UART and handle every complete frame. */
void mc_poll(void);
/* Handle link bytes given directly (same path as mc_poll; the fuzzer and tests use it). */
void mc_rx(const uint8_t *data, size_t len);
/* One 1 kHz control tick at the board's current clock. */
void mc_tick(void);
/* Turn the CAN link on for node_id (1..15; 0 or out of range = off); call before mc_init. */
void mc_can_enable(uint8_t node_id);
/* Raise a fault from the board (e.g. PLANT_LOST): latch it, outputs zero at once, state FAULT. */
void mc_fault_now(uint16_t fault_bit);
/* Outputs to zero and state DISARMED (SIGTERM on the host board). */
void mc_shutdown(void);

/* Observers for boards and tests. */
uint8_t mc_state(void);
uint16_t mc_faults(void);
void mc_outputs(int16_t *out_a, int16_t *out_b);
float mc_speed_cmd(void);   /* the rate-limited speed command, mm/s */
float mc_wheel_target(uint8_t side);   /* differential: rate-limited wheel target, mm/s (0 left) */
uint32_t mc_refused(void);  /* commands refused (ARM with faults, ENTER_BOOTLOADER not allowed) */
uint32_t mc_tx_dropped(void);

#endif
