/*
 * gpio_edges: an independent witness of the trigger line in the HIL guest.
 *
 * The daemon requests the gpio-sim line as an output and pulses it
 * (src/camera/trigger.rs), so no second process may request it; gpio-sim shows
 * the line's value in sysfs (sim_gpioN/value). This polls that file and
 * prints the CLOCK_MONOTONIC time (ns) of every rising edge it sees, one per
 * line, for DURATION seconds; built static by hil-tests/run for the busybox guest.
 *
 *   gpio_edges VALUE_FILE DURATION_S POLL_US > edges.txt
 */
#include <errno.h>
#include <fcntl.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

static long long now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (long long)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

int main(int argc, char **argv)
{
    if (argc != 4) {
        fprintf(stderr, "usage: gpio_edges VALUE_FILE DURATION_S POLL_US\n");
        return 2;
    }
    const char *path = argv[1];
    double duration = atof(argv[2]);
    long poll_us = atol(argv[3]);
    int fd = open(path, O_RDONLY);
    if (fd < 0) {
        fprintf(stderr, "gpio_edges: %s: %s\n", path, strerror(errno));
        return 1;
    }
    struct timespec pause = { 0, poll_us * 1000L };
    long long end = now_ns() + (long long)(duration * 1e9);
    int last = -1;
    long edges = 0, polls = 0;
    char buf[8];
    while (now_ns() < end) {
        ssize_t n = pread(fd, buf, sizeof buf, 0);
        long long t = now_ns();
        if (n <= 0) {
            fprintf(stderr, "gpio_edges: reading %s: %s\n", path, n < 0 ? strerror(errno) : "empty");
            return 1;
        }
        int v = buf[0] == '1';
        if (last == 0 && v == 1) {
            printf("%lld\n", t);
            fflush(stdout);
            edges++;
        }
        last = v;
        polls++;
        nanosleep(&pause, NULL);
    }
    fprintf(stderr, "gpio_edges: %ld rising edges in %ld polls\n", edges, polls);
    return 0;
}
