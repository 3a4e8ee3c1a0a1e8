/* STM32F405RG/VG: 1 MiB flash at 0x08000000, 128 KiB SRAM1+SRAM2 at 0x20000000 (CCM unused). */
ENTRY(Reset_Handler)

MEMORY
{
    FLASH (rx)  : ORIGIN = 0x08000000, LENGTH = 1024K
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 128K
}

_estack = ORIGIN(RAM) + LENGTH(RAM);
_min_stack = 4K;

SECTIONS
{
    .isr_vector : { KEEP(*(.isr_vector)) } > FLASH

    .text :
    {
        *(.text*)
        *(.rodata*)
        . = ALIGN(4);
    } > FLASH

    .ARM.exidx : { *(.ARM.exidx* .gnu.linkonce.armexidx.*) } > FLASH

    _sidata = LOADADDR(.data);
    .data :
    {
        _sdata = .;
        *(.data*)
        . = ALIGN(4);
        _edata = .;
    } > RAM AT > FLASH

    /* Survives a software reset: the bootloader request lives here. */
    .noinit (NOLOAD) :
    {
        *(.noinit*)
        . = ALIGN(4);
    } > RAM

    .bss (NOLOAD) :
    {
        _sbss = .;
        *(.bss*)
        *(COMMON)
        . = ALIGN(4);
        _ebss = .;
    } > RAM

    /* Fails the link if the stack would not fit above .bss. */
    .stack_check (NOLOAD) :
    {
        . = ALIGN(8);
        . = . + _min_stack;
    } > RAM

}
