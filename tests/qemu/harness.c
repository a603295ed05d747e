/*
 * QEMU test harness: replays recorded states and references through a generated controller on
 * the emulated Cortex-M4F and prints every input it returns, exactly.
 *
 * harness_data.h (written by tests/test_qemu.py) includes the controller's header, names its
 * type and functions (HARNESS_*) and holds the recorded sequence as const arrays in C99
 * hexadecimal floating literals, so the target steps the very values the host stepped. Each step
 * prints one line "S <k> <status> <iterations> <u_0> .. <u_{nu-1}>" where each input is the bit
 * pattern of its harness_real as hexadecimal digits (most significant first): nothing is lost
 * to decimal formatting and no printf is needed. The output goes through semihosting SYS_WRITE0
 * (QEMU's -semihosting); the run ends with "END <steps>" and main's status.
 *
 * With HARNESS_LIBM_TABLE, harness_data.h also holds the host's values of the model's sine and
 * cosine (HARNESS_SIN, HARNESS_COS: sin and cos, or sinf and cosf in the float build) at every
 * argument the replay evaluates them at, and this file defines those functions as a look-up of
 * that table in place of newlib's (the linker then takes no sin or cos from libm): the run shows
 * whether anything but libm differs between the builds. An argument missing from the table ends
 * the run with a "LIBM" line and status 1.
 */
#include <stddef.h>
#include <string.h>

#include "harness_data.h"

int harness_semihost(int operation, const void *argument);
void harness_exit(int status) __attribute__((noreturn));
int main(void);

#define SYS_WRITE0 0x04

static harness_workspace ws;
/* "S", the step, status and iterations as decimals, then nu bit patterns, spaces and "\n" */
static char line[64 + HARNESS_NU * (2 * sizeof(harness_real) + 1)];

static size_t put_text(size_t at, const char *text)
{
    while (*text != '\0') {
        line[at++] = *text++;
    }
    return at;
}

static size_t put_int(size_t at, long value)
{
    char digits[24];
    size_t n = 0;
    unsigned long magnitude = value < 0 ? 0UL - (unsigned long)value : (unsigned long)value;
    if (value < 0) {
        line[at++] = '-';
    }
    do {
        digits[n++] = (char)('0' + (int)(magnitude % 10UL));
        magnitude /= 10UL;
    } while (magnitude != 0UL);
    while (n > 0) {
        line[at++] = digits[--n];
    }
    return at;
}

static size_t put_bits(size_t at, harness_real value)
{
    static const char hex[] = "0123456789abcdef";
    unsigned char bytes[sizeof(harness_real)];
    size_t i;
    memcpy(bytes, &value, sizeof bytes);
    for (i = sizeof bytes; i > 0; --i) { /* little-endian: the last byte is the most significant */
        line[at++] = hex[bytes[i - 1] >> 4];
        line[at++] = hex[bytes[i - 1] & 0x0f];
    }
    return at;
}

static void emit(size_t at)
{
    line[at++] = '\n';
    line[at] = '\0';
    (void)harness_semihost(SYS_WRITE0, line);
}

#ifdef HARNESS_LIBM_TABLE
harness_real HARNESS_SIN(harness_real x);
harness_real HARNESS_COS(harness_real x);

static int libm_index(harness_real x)
{
    int i;
    for (i = 0; i < HARNESS_LIBM_COUNT; ++i) {
        if (memcmp(&harness_libm_x[i], &x, sizeof x) == 0) {
            return i;
        }
    }
    emit(put_bits(put_text(0, "LIBM argument not in the table: "), x));
    harness_exit(1);
}

harness_real HARNESS_SIN(harness_real x)
{
    return harness_libm_sin[libm_index(x)];
}

harness_real HARNESS_COS(harness_real x)
{
    return harness_libm_cos[libm_index(x)];
}
#endif

int main(void)
{
    harness_real u[HARNESS_NU];
    int k, i, status;
    status = HARNESS_INIT(&ws, harness_u0);
    if (status != 0) {
        emit(put_int(put_text(0, "INIT "), status));
        return 1;
    }
    for (k = 0; k < HARNESS_STEPS; ++k) {
        size_t at;
        status = HARNESS_STEP(&ws, harness_x[k], harness_r[k], u);
        at = put_int(put_text(0, "S "), k);
        at = put_int(put_text(at, " "), status);
        at = put_int(put_text(at, " "), ws.iterations);
        for (i = 0; i < HARNESS_NU; ++i) {
            at = put_bits(put_text(at, " "), u[i]);
        }
        emit(at);
    }
    emit(put_int(put_text(0, "END "), HARNESS_STEPS));
    return 0;
}
