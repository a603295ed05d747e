/*
 * Linker script of the QEMU test harness for the mps2-an386 board (Cortex-M4F, AN386 FPGA image).
 *
 * QEMU's memory map of the board (hw/arm/mps2.c, and `info mtree` of qemu-system-arm 7.2):
 *   0x00000000 .. 0x003fffff  ZBT SSRAM1, 4 MiB: the code memory; QEMU loads the ELF here and the
 *                             core reads its initial SP and reset vector at 0x0 (VTOR = 0).
 *   0x20000000 .. 0x203fffff  ZBT SSRAM 2&3, 4 MiB: data, bss (the controller's workspace), stack.
 *   (also 16 KiB block RAM at 0x01000000 and 16 MiB PSRAM at 0x21000000, unused here)
 * The OSQP backend keeps about 270 KiB of solver data in .data: it fits RAM with room to spare.
 */
ENTRY(harness_reset)

MEMORY
{
    CODE (rx)  : ORIGIN = 0x00000000, LENGTH = 4M
    RAM  (rwx) : ORIGIN = 0x20000000, LENGTH = 4M
}

SECTIONS
{
    .vectors : { KEEP(*(.vectors)) } > CODE

    .text : {
        *(.text .text.*)
        *(.rodata .rodata.*)
        . = ALIGN(4);
    } > CODE

    .ARM.extab : { *(.ARM.extab* .gnu.linkonce.armextab.*) } > CODE
    .ARM.exidx : {
        __exidx_start = .;
        *(.ARM.exidx* .gnu.linkonce.armexidx.*)
        __exidx_end = .;
    } > CODE

    .data : {
        . = ALIGN(8);
        __data_start = .;
        *(.data .data.*)
        . = ALIGN(8);
        __data_end = .;
    } > RAM AT > CODE
    __data_load = LOADADDR(.data);

    .bss (NOLOAD) : {
        . = ALIGN(8);
        __bss_start = .;
        *(.bss .bss.* COMMON)
        . = ALIGN(8);
        __bss_end = .;
    } > RAM

    /* newlib's sbrk (libnosys) grows a heap from here; nothing of ours allocates. */
    end = .;
    _end = .;

    /* Full-descending stack from the top of RAM, 8-byte aligned (AAPCS). */
    __stack_top = ORIGIN(RAM) + LENGTH(RAM);
    /* At least 256 KiB between the end of bss and the top of RAM for the stack. */
    ASSERT(__stack_top - __bss_end >= 0x40000, "mps2_an386.ld: less than 256 KiB of stack left")
}
