/* How far apart the machine's two vCPUs are: one cache line passed back and forth between a
 * thread pinned to CPU 0 and one pinned to CPU 1, 200 000 round trips, mean time per round trip.
 * On the 2-core AMD EPYC VM of benches/README.md (issue 3, sixteenth session), 2026-12-22:
 * 480-490 ns at one time (cores that share no cache) and 115-138 ns half an hour later (the
 * host moves its vCPUs).
 *
 *     gcc -O2 -pthread benches/core_round_trip.c -o /tmp/core_round_trip && /tmp/core_round_trip
 */
#define _GNU_SOURCE
#include <pthread.h>
#include <sched.h>
#include <stdatomic.h>
#include <stdio.h>
#include <time.h>

#define ROUND_TRIPS 200000L

static _Atomic long flag __attribute__((aligned(64)));

static void pin(int cpu) {
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(cpu, &set);
    pthread_setaffinity_np(pthread_self(), sizeof set, &set);
}

static void *answer(void *unused) {
    (void)unused;
    pin(1);
    for (long i = 0; i < ROUND_TRIPS; i++) {
        while (atomic_load_explicit(&flag, memory_order_acquire) != 2 * i + 1) {
        }
        atomic_store_explicit(&flag, 2 * i + 2, memory_order_release);
    }
    return NULL;
}

int main(void) {
    pthread_t other;
    struct timespec start, end;
    pin(0);
    pthread_create(&other, NULL, answer, NULL);
    clock_gettime(CLOCK_MONOTONIC, &start);
    for (long i = 0; i < ROUND_TRIPS; i++) {
        atomic_store_explicit(&flag, 2 * i + 1, memory_order_release);
        while (atomic_load_explicit(&flag, memory_order_acquire) != 2 * i + 2) {
        }
    }
    clock_gettime(CLOCK_MONOTONIC, &end);
    pthread_join(other, NULL);
    double ns = (end.tv_sec - start.tv_sec) * 1e9 + (end.tv_nsec - start.tv_nsec);
    printf("round trip between CPU 0 and CPU 1: %.1f ns\n", ns / ROUND_TRIPS);
    return 0;
}
