"""STM32 ROM UART bootloader (ST AN3155) client and the parts of `tools/flash.py`.

errors   the exception family (each message is one line for the user)
chip     the STM32F405's flash map and id
image    firmware images (.bin/.elf/.hex) as address-ordered segments
elf, ihex  the two structured loaders
port     the serial line (pyserial), its timeouts and modem lines
session  the AN3155 conversation: sync, GET, GET_ID, erase, write, read, GO
entry    how the chip gets into its bootloader: via-app, dtr-rts, manual
plan     what a run will do (sectors, blocks), also printed by --dry-run
progress progress bar / plain lines / quiet
run      one flashing run end to end
"""
