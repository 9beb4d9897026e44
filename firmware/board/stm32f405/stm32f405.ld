/* STM32F405RG/VG: 1 MiB flash, 112 + 16 KiB contiguous SRAM (the 64 KiB CCM is not used). The
 * last 256 bytes of SRAM are not initialised: the boot configuration QEMU's loader may place
 * there (main.c, fw_boot_config_t). */
MEMORY
{
    FLASH (rx) : ORIGIN = 0x08000000, LENGTH = 1024K
    RAM (rwx) : ORIGIN = 0x20000000, LENGTH = 128K - 256
    NOINIT (rw) : ORIGIN = 0x2001FF00, LENGTH = 256
}

ENTRY(Reset_Handler)
_estack = ORIGIN(RAM) + LENGTH(RAM);
_min_stack = 8K;

SECTIONS
{
    .isr_vector : { KEEP(*(.isr_vector)) } > FLASH
    .text : {
        *(.text*)
        *(.rodata*)
        . = ALIGN(4);
    } > FLASH
    .ARM.exidx : { *(.ARM.exidx* .gnu.linkonce.armexidx.*) } > FLASH
    _sidata = LOADADDR(.data);
    .data : {
        _sdata = .;
        *(.data*)
        . = ALIGN(4);
        _edata = .;
    } > RAM AT > FLASH
    .bss (NOLOAD) : {
        _sbss = .;
        *(.bss*)
        *(COMMON)
        . = ALIGN(4);
        _ebss = .;
    } > RAM
    .noinit (NOLOAD) : { *(.noinit*) } > NOINIT
    ASSERT(_ebss + _min_stack <= _estack, "RAM: no room left for the stack")
}
