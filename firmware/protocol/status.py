"""What the MCU reports about itself: its states, fault bits, telemetry flags and board ids.

Mirror of mcu/motor_ctrl.h; these are MCU states, not the vehicle states of firmware/vehicle_state.py.
"""
from __future__ import annotations

__all__ = ["STATE_DISARMED", "STATE_ARMED", "STATE_STOPPING", "STATE_FAULT", "STATE_ESTOP",
           "MCU_STATE_NAMES", "FAULT_COMMAND_TIMEOUT", "FAULT_ESTOP", "FAULT_UNDERVOLTAGE",
           "FAULT_IWDG_RESET", "FAULT_CAN_BUS_OFF", "FAULT_PLANT_LOST", "FAULT_NAMES", "fault_names",
           "TELEM_FLAG_WATCHDOG_FED", "TELEM_FLAG_IWDG_BOOT", "BOARD_HOST", "BOARD_STM32F405",
           "BOARD_NETDUINOPLUS2", "BOARD_STM32F405_HIL", "BOARD_NAMES"]

STATE_DISARMED = 0
STATE_ARMED = 1
STATE_STOPPING = 2
STATE_FAULT = 3
STATE_ESTOP = 4
MCU_STATE_NAMES = {0: "DISARMED", 1: "ARMED", 2: "STOPPING", 3: "FAULT", 4: "ESTOP"}

FAULT_COMMAND_TIMEOUT = 0x0001
FAULT_ESTOP = 0x0002
FAULT_UNDERVOLTAGE = 0x0004
FAULT_IWDG_RESET = 0x0008
FAULT_CAN_BUS_OFF = 0x0010
FAULT_PLANT_LOST = 0x0020
FAULT_NAMES = {
    FAULT_COMMAND_TIMEOUT: "COMMAND_TIMEOUT", FAULT_ESTOP: "ESTOP",
    FAULT_UNDERVOLTAGE: "UNDERVOLTAGE", FAULT_IWDG_RESET: "IWDG_RESET",
    FAULT_CAN_BUS_OFF: "CAN_BUS_OFF", FAULT_PLANT_LOST: "PLANT_LOST",
}

TELEM_FLAG_WATCHDOG_FED = 0x01     # a fresh SETPOINT fed the command watchdog since the last TELEMETRY
TELEM_FLAG_IWDG_BOOT = 0x02

BOARD_HOST = 0
BOARD_STM32F405 = 1
BOARD_NETDUINOPLUS2 = 2
BOARD_STM32F405_HIL = 3
BOARD_NAMES = {0: "host", 1: "stm32f405", 2: "netduinoplus2", 3: "stm32f405-hil"}


def fault_names(bits: int, sep: str = "|", none: str = "-") -> str:
    """'COMMAND_TIMEOUT|ESTOP' for a fault bit set (`none` when zero); unknown bits kept in hex.
    The vehicle program's log and status line spell it `fault_names(bits, "+", "none")`."""
    names = [name for bit, name in FAULT_NAMES.items() if bits & bit]
    rest = bits & ~sum(FAULT_NAMES)
    if rest:
        names.append("0x%04x" % rest)
    return sep.join(names) or none
