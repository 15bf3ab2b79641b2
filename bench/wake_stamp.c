/* The C wake-up stamp of bench/bench_ring.py: sleep to an absolute CLOCK_MONOTONIC deadline and
 * return the time the thread woke, read in C before control goes back to Python. Called through
 * ctypes, which releases the GIL around the call and takes it back afterwards: the time from this
 * stamp to Python's next time.monotonic_ns() is the interpreter's share of the loop's lateness
 * (waiting for the GIL, and ctypes' own return), the stamp minus the deadline the kernel's. */
#define _POSIX_C_SOURCE 200809L
#include <errno.h>
#include <stdint.h>
#include <time.h>

int64_t sleep_until_stamp(int64_t deadline_ns)
{
    struct timespec due = {(time_t)(deadline_ns / 1000000000), (long)(deadline_ns % 1000000000)};
    struct timespec now;
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &due, NULL) == EINTR) {
    }
    clock_gettime(CLOCK_MONOTONIC, &now);
    return (int64_t)now.tv_sec * 1000000000 + now.tv_nsec;
}
