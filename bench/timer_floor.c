/*
 * timer_floor.c - what this machine's kernel timer alone gives a periodic task: sleep to
 * absolute deadlines (clock_nanosleep, CLOCK_MONOTONIC, TIMER_ABSTIME) at a fixed rate and
 * print the wake-up lateness (median, p99, p99.9, max) and the share of periods overrun.
 *
 * No Python, no work per period: the floor under bench/bench_loop.py. If this already misses a
 * lateness target, no user-space loop on this machine will meet it. A second line gives the same
 * figures on the grid of the earliest wake-up, the way the daemon measures its own lateness.
 *
 *   cc -O2 -std=c99 -o timer_floor bench/timer_floor.c && ./timer_floor [rate_hz] [seconds] [fifo]
 *
 * With a third argument the thread asks for SCHED_FIFO 80 and mlockall (needs root or
 * CAP_SYS_NICE; a refusal is printed and the run goes on without). The timer slack is 1 ns in
 * every case, as in the daemon's real-time modes (the kernel's default of 50 us would let a
 * normal thread's sleep end that late).
 */
#define _GNU_SOURCE
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/prctl.h>
#include <time.h>

static long long ns_of(const struct timespec *t)
{
    return (long long)t->tv_sec * 1000000000LL + t->tv_nsec;
}

static int cmp_ll(const void *a, const void *b)
{
    long long x = *(const long long *)a, y = *(const long long *)b;
    return (x > y) - (x < y);
}

int main(int argc, char **argv)
{
    double rate = argc > 1 ? atof(argv[1]) : 1000.0;
    double seconds = argc > 2 ? atof(argv[2]) : 10.0;
    long long period = (long long)(1e9 / rate + 0.5);
    size_t n = (size_t)(rate * seconds), i, overruns = 0;
    long long *late = malloc(n * sizeof *late);
    struct timespec now, next;
    long long deadline;

    if (rate <= 0 || seconds <= 0 || late == NULL) {
        fprintf(stderr, "usage: %s [rate_hz > 0] [seconds > 0] [fifo]\n", argv[0]);
        return 2;
    }
    if (prctl(PR_SET_TIMERSLACK, 1UL, 0UL, 0UL, 0UL) != 0) {
        perror("timer slack refused");
    }
    if (argc > 3) {
        struct sched_param sp;
        memset(&sp, 0, sizeof sp);
        sp.sched_priority = 80;
        if (sched_setscheduler(0, SCHED_FIFO, &sp) != 0) {
            perror("SCHED_FIFO refused");
        }
        if (mlockall(MCL_CURRENT | MCL_FUTURE) != 0) {
            perror("mlockall refused");
        }
    }
    clock_gettime(CLOCK_MONOTONIC, &now);
    deadline = ns_of(&now) + period;
    for (i = 0; i < n; ++i) {
        next.tv_sec = (time_t)(deadline / 1000000000LL);
        next.tv_nsec = (long)(deadline % 1000000000LL);
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL) != 0) {
        }
        clock_gettime(CLOCK_MONOTONIC, &now);
        late[i] = ns_of(&now) - deadline;
        if (late[i] >= period) {
            overruns++;
        }
        deadline += period;
    }
    qsort(late, n, sizeof *late, cmp_ll);
    printf("timer floor at %.0f Hz over %.0f s (%zu periods): lateness p50 %.1f us, p99 %.1f us, "
           "p99.9 %.1f us, max %.1f us; periods overrun %zu (%.2f %%)\n",
           rate, seconds, n, late[n / 2] / 1e3, late[(size_t)(0.99 * (double)n)] / 1e3,
           late[(size_t)(0.999 * (double)n)] / 1e3, late[n - 1] / 1e3, overruns,
           100.0 * (double)overruns / (double)n);
    /* The daemon measures lateness on a grid that its earliest sample sets (its t0 follows the
     * earliest delivery), so the fastest wake-up counts as on time there: the same view here. */
    for (i = 0; i < n && late[i] - late[0] < period; ++i) {
    }
    printf("on the earliest wake-up's grid (as the daemon measures): lateness p50 %.1f us, "
           "p99 %.1f us, p99.9 %.1f us, max %.1f us; periods overrun %zu\n",
           (late[n / 2] - late[0]) / 1e3, (late[(size_t)(0.99 * (double)n)] - late[0]) / 1e3,
           (late[(size_t)(0.999 * (double)n)] - late[0]) / 1e3, (late[n - 1] - late[0]) / 1e3,
           n - i);
    free(late);
    return 0;
}
