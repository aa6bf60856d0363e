/* The machine's own floor for a periodic real-time loop, in compiled C (no interpreter, no lock):
 * sleep to each absolute deadline (clock_nanosleep, CLOCK_MONOTONIC), then a fixed amount of
 * arithmetic calibrated at start. Counts wake-ups more than T/2 late (a "late SYNC" in the bridge's
 * terms) and cycles whose work took more than 5x its calibrated time plus 2 ms (the CPU itself ran
 * slow: no sleep, no lock, no syscall inside the work). Used by tools/bench/bench_machine.py.
 *
 * usage: floor PERIOD_MS SECONDS WORK_MS [FIFO_PRIORITY]
 * prints: one JSON line {"period_ms":..,"cycles":..,"late":[[t_s,late_ms],..],"slow":[[t_s,wall_ms,cpu_ms],..],
 *         "work_ms":..,"max_late_ms":..,"fifo":0|1,"t0_s":..}; t_s counts from t0_s (CLOCK_MONOTONIC, s)
 */
#define _GNU_SOURCE
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#define MAX_REPORT 10000

static double clock_s(clockid_t c) {
    struct timespec t;
    clock_gettime(c, &t);
    return (double)t.tv_sec + (double)t.tv_nsec * 1e-9;
}

static volatile double sink;

static void work(long n) {
    double x = 1.0;
    for (long i = 0; i < n; i++) x = x * 1.0000001 + 1e-9;
    sink = x;
}

/* iterations of work() that take about `ms` milliseconds on this CPU (best of 5 runs) */
static long calibrate(double ms) {
    long n = 100000;
    double best = 1e9;
    for (int r = 0; r < 5; r++) {
        double a = clock_s(CLOCK_THREAD_CPUTIME_ID);
        work(n);
        double d = clock_s(CLOCK_THREAD_CPUTIME_ID) - a;
        if (d < best) best = d;
    }
    if (best <= 0) best = 1e-6;
    return (long)(n * (ms * 1e-3) / best);
}

int main(int argc, char **argv) {
    if (argc < 4) {
        fprintf(stderr, "usage: floor PERIOD_MS SECONDS WORK_MS [FIFO_PRIORITY]\n");
        return 2;
    }
    double T = atof(argv[1]) * 1e-3, seconds = atof(argv[2]), work_ms = atof(argv[3]);
    int prio = argc > 4 ? atoi(argv[4]) : 0, fifo = 0;
    if (T <= 0 || seconds <= 0 || work_ms < 0 || work_ms * 1e-3 >= T) {
        fprintf(stderr, "floor: need PERIOD_MS > 0, SECONDS > 0 and 0 <= WORK_MS < PERIOD_MS\n");
        return 2;
    }
    if (prio > 0) {
        struct sched_param sp = {.sched_priority = prio};
        fifo = sched_setscheduler(0, SCHED_FIFO, &sp) == 0;
    }
    long n = calibrate(work_ms);
    double a = clock_s(CLOCK_MONOTONIC);
    work(n);
    double w_ref = clock_s(CLOCK_MONOTONIC) - a;
    static double late_t[MAX_REPORT], late_v[MAX_REPORT], slow_t[MAX_REPORT], slow_w[MAX_REPORT], slow_c[MAX_REPORT];
    int n_late = 0, n_slow = 0;
    double max_late = 0;
    long cycles = (long)(seconds / T);
    struct timespec dl;
    clock_gettime(CLOCK_MONOTONIC, &dl);
    double t0 = (double)dl.tv_sec + (double)dl.tv_nsec * 1e-9;
    for (long k = 0; k < cycles; k++) {
        dl.tv_nsec += (long)(T * 1e9);
        while (dl.tv_nsec >= 1000000000L) {
            dl.tv_nsec -= 1000000000L;
            dl.tv_sec++;
        }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &dl, NULL);
        double wake = clock_s(CLOCK_MONOTONIC);
        double late = wake - ((double)dl.tv_sec + (double)dl.tv_nsec * 1e-9);
        if (late > max_late) max_late = late;
        if (late > 0.5 * T && n_late < MAX_REPORT) {
            late_t[n_late] = k * T;
            late_v[n_late++] = late * 1e3;
        }
        double c0 = clock_s(CLOCK_THREAD_CPUTIME_ID);
        work(n);
        double wall = clock_s(CLOCK_MONOTONIC) - wake, cpu = clock_s(CLOCK_THREAD_CPUTIME_ID) - c0;
        if (wall > 5 * w_ref + 0.002 && n_slow < MAX_REPORT) {
            slow_t[n_slow] = k * T;
            slow_w[n_slow] = wall * 1e3;
            slow_c[n_slow++] = cpu * 1e3;
        }
    }
    printf("{\"period_ms\": %.3f, \"cycles\": %ld, \"work_ms\": %.3f, \"max_late_ms\": %.3f, \"fifo\": %d, "
           "\"t0_s\": %.6f, \"late\": [", T * 1e3, cycles, w_ref * 1e3, max_late * 1e3, fifo, t0);
    for (int i = 0; i < n_late; i++) printf("%s[%.3f, %.3f]", i ? ", " : "", late_t[i], late_v[i]);
    printf("], \"slow\": [");
    for (int i = 0; i < n_slow; i++) printf("%s[%.3f, %.3f, %.3f]", i ? ", " : "", slow_t[i], slow_w[i], slow_c[i]);
    printf("]}\n");
    return 0;
}
