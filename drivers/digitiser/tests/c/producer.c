/* A digitiser producer in C, as the vendor-SDK process would be: `producer --layout` prints the
 * struct offsets; `producer RING FRAMES` creates the ring and commits FRAMES frames of a pattern
 * (sample i of frame k = k * 7 + i, wrapping), one per millisecond into 256 slots (a reader
 * keeping up has 256 ms of slack), then prints the number of
 * futex wakes it made (`wakes N`). */
#include "freehand_ring.h"
#include <stdlib.h>

#define VECTORS 4
#define SAMPLES 37 /* odd: the payload is not a multiple of 8 bytes */

int main(int argc, char **argv) {
    if (argc == 2 && strcmp(argv[1], "--layout") == 0) {
        printf("epoch %zu vectors %zu sample_rate_hz %zu slot_count %zu state %zu slot_stride %zu "
               "payload_bytes %zu write_seq %zu notify %zu waiters %zu producer_pid %zu header %zu "
               "seq %zu frame_number %zu digitiser_ticks %zu host_ns %zu payload_len %zu slot %zu\n",
               offsetof(fh_ring_header, epoch), offsetof(fh_ring_header, vectors),
               offsetof(fh_ring_header, sample_rate_hz), offsetof(fh_ring_header, slot_count),
               offsetof(fh_ring_header, state), offsetof(fh_ring_header, slot_stride),
               offsetof(fh_ring_header, payload_bytes), offsetof(fh_ring_header, write_seq),
               offsetof(fh_ring_header, notify), offsetof(fh_ring_header, waiters),
               offsetof(fh_ring_header, producer_pid), sizeof(fh_ring_header), offsetof(fh_ring_slot, seq), offsetof(fh_ring_slot, frame_number),
               offsetof(fh_ring_slot, digitiser_ticks), offsetof(fh_ring_slot, host_ns),
               offsetof(fh_ring_slot, payload_len), sizeof(fh_ring_slot));
        return 0;
    }
    if (argc != 3) {
        fprintf(stderr, "usage: producer --layout | producer RING FRAMES\n");
        return 2;
    }
    fh_ring ring;
    if (fh_ring_create(&ring, argv[1], VECTORS, SAMPLES, 14, 66.67e6, 0.3, 256) != 0) {
        perror(argv[1]);
        return 1;
    }
    long frames = atol(argv[2]);
    int16_t samples[VECTORS * SAMPLES];
    struct timespec ms = {0, 1000000};
    for (long k = 0; k < frames; k++) {
        for (int i = 0; i < VECTORS * SAMPLES; i++) samples[i] = (int16_t)(k * 7 + i);
        fh_ring_commit(&ring, (uint64_t)k + 1000, (uint64_t)k * 2222, samples);
        nanosleep(&ms, NULL);
    }
    struct timespec linger = {0, 200000000};
    nanosleep(&linger, NULL);
    fh_ring_close(&ring);
    printf("wakes %llu\n", (unsigned long long)ring.wakes);
    return 0;
}
