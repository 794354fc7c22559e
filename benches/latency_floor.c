/*
 * The machine's floor under the daemon's publish-to-ingest latency (issue 7), without mneme or
 * iceoryx2: a "publisher" thread sleeps to a 240 Hz schedule and stores a wall-clock stamp in a
 * shared atomic; a "reader" thread spins on it and records how long each stamp took to be seen;
 * a third thread at nice 10 stands for the learner: idle (0), busy throughout (2), or busy for
 * bursts with 2 ms pauses (1). Whatever tail this shows, the daemon cannot beat on this machine.
 *
 *     cc -O2 -pthread benches/latency_floor.c -o /tmp/latency_floor
 *     /tmp/latency_floor 0 14000; /tmp/latency_floor 2 14000; /tmp/latency_floor 1 14000
 */
#define _GNU_SOURCE
#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/resource.h>
#include <sys/syscall.h>
#include <time.h>
#include <unistd.h>

#define MAX_SAMPLES 1000000

static _Atomic long stamp = 0;
static _Atomic int stop = 0;
static double latency[MAX_SAMPLES];
static int samples = 0;
static int learner_mode = 0;

static double wall_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_REALTIME, &t);
    return t.tv_sec * 1e9 + t.tv_nsec;
}

static void *reader(void *arg) {
    (void)arg;
    long last = 0;
    while (!atomic_load(&stop)) {
        long s = atomic_load(&stamp);
        if (s != last) {
            double now = wall_ns();
            if (samples < MAX_SAMPLES) latency[samples++] = now - s;
            last = s;
        }
    }
    return 0;
}

static void *learner(void *arg) {
    (void)arg;
    setpriority(PRIO_PROCESS, syscall(SYS_gettid), 10);
    volatile double x = 0;
    while (!atomic_load(&stop)) {
        if (learner_mode == 0) {
            usleep(100000);
            continue;
        }
        for (int i = 0; i < 1000000; i++) x += i * 1e-9;
        if (learner_mode == 1) usleep(2000);
    }
    return 0;
}

static int by_value(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return x < y ? -1 : x > y;
}

int main(int argc, char **argv) {
    if (argc < 3) {
        fprintf(stderr, "usage: %s LEARNER(0 idle|1 bursts|2 busy) FRAMES\n", argv[0]);
        return 2;
    }
    learner_mode = atoi(argv[1]);
    int frames = atoi(argv[2]);
    pthread_t r, l;
    pthread_create(&r, 0, reader, 0);
    pthread_create(&l, 0, learner, 0);
    struct timespec period = {0, 4166666};
    for (int i = 0; i < frames; i++) {
        nanosleep(&period, 0);
        atomic_store(&stamp, (long)wall_ns());
    }
    atomic_store(&stop, 1);
    pthread_join(r, 0);
    pthread_join(l, 0);
    if (samples == 0) return 1;
    qsort(latency, samples, sizeof(double), by_value);
    printf("learner %d, %d frames: p50 %.1f p90 %.1f p99 %.1f p99.9 %.1f us\n", learner_mode, samples,
           latency[samples / 2] / 1e3, latency[samples * 9 / 10] / 1e3, latency[samples * 99 / 100] / 1e3,
           latency[samples * 999 / 1000] / 1e3);
    return 0;
}
