/* Host board: the MCU's CAN side as a Lawicel/slcan adapter on a pty (docs/protocol.md, "Host board:
 * slcan adapter on a pty"). host.c owns the event loop; this file owns the pty, the ASCII commands,
 * the emulated bus between the "adapter" and the MCU, and the hal_can_* functions. */
#ifndef AINS_HOST_SLCAN_H
#define AINS_HOST_SLCAN_H

#include <stdbool.h>
#include <stdint.h>

void slcan_open_pty(const char *link);   /* create the pty, symlink LINK, print "can <slave>" */
int slcan_fd(void);                      /* the pty master, -1 when there is no CAN channel */
void slcan_pump(void);                   /* read what the computer wrote; answer and queue frames */
void slcan_flush(void);                  /* write queued output to the pty (non-blocking) */
bool slcan_tx_pending(void);
uint64_t slcan_rx_total(void);           /* bytes received from the computer since start */
void slcan_bus_off(uint32_t now_ms, uint32_t for_ms); /* simulate a bus-off (SIGUSR1) */
void slcan_service(uint32_t now_ms);     /* recovery from a simulated bus-off */

#endif
