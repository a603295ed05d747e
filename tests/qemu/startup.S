/*
 * Startup of the QEMU test harness on a Cortex-M4F (mps2-an386): the vector table, the reset
 * handler and the semihosting call.
 *
 * Reset enables the FPU (CPACR: full access to CP10 and CP11) before any floating-point
 * instruction can run -- the harness is compiled with -mfloat-abi=hard, so code after this point
 * uses the FPU registers freely -- then copies .data from its load address, zeroes .bss, calls
 * main and ends the emulation with semihosting SYS_EXIT: status 0 from main reports
 * ADP_Stopped_ApplicationExit (QEMU exits 0), anything else ADP_Stopped_RunTimeErrorUnknown
 * (QEMU exits 1). Every fault handler prints one line and exits the same way, so that a crash
 * ends QEMU instead of spinning forever.
 */
    .syntax unified
    .cpu cortex-m4
    .fpu fpv4-sp-d16
    .thumb

    .section .vectors, "a"
    .align 2
    .global harness_vectors
harness_vectors:
    .word __stack_top
    .word harness_reset
    .word harness_fault        /* NMI */
    .word harness_fault        /* HardFault */
    .word harness_fault        /* MemManage */
    .word harness_fault        /* BusFault */
    .word harness_fault        /* UsageFault */
    .word 0, 0, 0, 0
    .word harness_fault        /* SVCall */
    .word harness_fault        /* DebugMonitor */
    .word 0
    .word harness_fault        /* PendSV */
    .word harness_fault        /* SysTick */

    .text
    .thumb_func
    .global harness_reset
    .type harness_reset, %function
harness_reset:
    /* CPACR (0xE000ED88) |= 0xF << 20: CP10 and CP11 full access */
    ldr r0, =0xE000ED88
    ldr r1, [r0]
    orr r1, r1, #(0xF << 20)
    str r1, [r0]
    dsb
    isb
    /* .data: copy its initial values */
    ldr r0, =__data_load
    ldr r1, =__data_start
    ldr r2, =__data_end
1:  cmp r1, r2
    bhs 2f
    ldr r3, [r0], #4
    str r3, [r1], #4
    b 1b
2:  /* .bss: zero */
    ldr r1, =__bss_start
    ldr r2, =__bss_end
    movs r3, #0
3:  cmp r1, r2
    bhs 4f
    str r3, [r1], #4
    b 3b
4:  bl main
    bl harness_exit
    .size harness_reset, . - harness_reset

    /* int harness_semihost(int operation, const void *argument): one semihosting call. */
    .thumb_func
    .global harness_semihost
    .type harness_semihost, %function
harness_semihost:
    bkpt 0xab
    bx lr
    .size harness_semihost, . - harness_semihost

    /* void harness_exit(int status): SYS_EXIT (0x18), never returns. */
    .thumb_func
    .global harness_exit
    .type harness_exit, %function
harness_exit:
    cmp r0, #0
    ite eq
    ldreq r1, =0x20026         /* ADP_Stopped_ApplicationExit */
    ldrne r1, =0x20023         /* ADP_Stopped_RunTimeErrorUnknown */
    movs r0, #0x18
    bkpt 0xab
5:  b 5b
    .size harness_exit, . - harness_exit

    .thumb_func
    .type harness_fault, %function
harness_fault:
    movs r0, #0x04             /* SYS_WRITE0 */
    ldr r1, =harness_fault_text
    bkpt 0xab
    movs r0, #1
    bl harness_exit
    .size harness_fault, . - harness_fault

    .section .rodata
harness_fault_text:
    .asciz "FAULT: the harness took an exception\n"
