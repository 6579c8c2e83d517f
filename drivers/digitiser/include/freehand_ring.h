/*
 * freehand RF ring: the shared-memory layout and a producer for C (the digitiser's vendor-SDK
 * process). Layout documentation: docs/rf-ring.md. Must match drivers/digitiser/src/layout.rs;
 * the Rust test suite compiles a producer with this header and checks the offsets and the frames.
 *
 * Rules for producers:
 *  - build the ring under a temporary name and rename() it into place (readers re-attach when the
 *    file is replaced or the epoch changes); never shrink a mapped ring file;
 *  - every access to the mapping is atomic (readers copy with atomic word loads);
 *  - commit = seq odd, release fence, payload, metadata, seq even (release), write_seq,
 *    notify += 1, FUTEX_WAKE if waiters > 0. Never wait for readers;
 *  - take the bounds (stride, payload, slot count) from your own copy, never from the mapping:
 *    any process that maps the ring read-write could otherwise steer your writes;
 *  - create the file mode 0660 (whatever the umask) in a group the daemon is in: readers map the
 *    ring read-write to register as waiters;
 *  - write your pid, so that readers tell a stalled producer from a gone one.
 *
 * Linux, GCC or Clang (uses __atomic builtins and the futex system call). Header-only.
 */
#ifndef FREEHAND_RING_H
#define FREEHAND_RING_H

#include <fcntl.h>
#include <linux/futex.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <sys/syscall.h>
#include <time.h>
#include <unistd.h>

#define FH_RING_MAGIC 0x0201474E49524846ULL /* "FHRING\x01\x02" little-endian */
#define FH_RING_LAYOUT_VERSION 1u
#define FH_RING_HEADER_SIZE 4096u
#define FH_RING_SLOT_HEADER_SIZE 64u
#define FH_RING_SAMPLE_INT16 1u
#define FH_RING_STATE_INITIALISING 0u
#define FH_RING_STATE_READY 1u
#define FH_RING_STATE_CLOSED 2u

typedef struct fh_ring_header {
    uint64_t magic;            /*   0 */
    uint32_t version;          /*   8 */
    uint32_t header_size;      /*  12 */
    uint64_t epoch;            /*  16 changes whenever a producer (re)creates the ring */
    uint32_t vectors;          /*  24 */
    uint32_t samples;          /*  28 per vector */
    uint32_t sample_type;      /*  32 1 = int16 */
    uint32_t sample_bits;      /*  36 */
    uint64_t sample_rate_hz;   /*  40 IEEE-754 double bits */
    uint64_t vector_pitch_mm;  /*  48 double bits */
    uint64_t axial_spacing_mm; /*  56 double bits */
    uint32_t slot_count;       /*  64 */
    uint32_t state;            /*  68 */
    uint64_t slot_stride;      /*  72 bytes from slot to slot */
    uint64_t payload_bytes;    /*  80 */
    uint64_t write_seq;        /*  88 frames committed; frame n is in slot n % slot_count */
    uint32_t notify;           /*  96 futex word, +1 per commit */
    uint32_t waiters;          /* 100 readers sleeping on notify */
    uint32_t producer_pid;     /* 104 the producer's process id (0: not given) */
    uint32_t reserved0;        /* 108 */
} fh_ring_header;

typedef struct fh_ring_slot {
    uint64_t seq;             /*  0 2n+1 while frame n is written, 2n+2 once committed */
    uint64_t frame_number;    /*  8 */
    uint64_t digitiser_ticks; /* 16 sample-clock ticks */
    uint64_t host_ns;         /* 24 CLOCK_MONOTONIC at commit */
    uint32_t payload_len;     /* 32 */
    uint32_t reserved[7];     /* 36 */
} fh_ring_slot;               /* payload (int16, little-endian, vector after vector) at +64 */

_Static_assert(offsetof(fh_ring_header, epoch) == 16, "layout");
_Static_assert(offsetof(fh_ring_header, slot_count) == 64, "layout");
_Static_assert(offsetof(fh_ring_header, write_seq) == 88, "layout");
_Static_assert(offsetof(fh_ring_header, waiters) == 100, "layout");
_Static_assert(offsetof(fh_ring_header, producer_pid) == 104, "layout");
_Static_assert(sizeof(fh_ring_header) == 112, "layout");
_Static_assert(sizeof(fh_ring_slot) == FH_RING_SLOT_HEADER_SIZE, "layout");

/* Commits in a row whose wake woke no reader before the header's waiter count is taken as stale
 * (a reader killed while it slept never decrements it): from then on the producer wakes only
 * when the count rises above that level, so a dead reader costs at most this many system calls. */
#define FH_RING_STALE_AFTER 8u

typedef struct fh_ring {
    uint8_t *base;
    size_t len;
    uint64_t next;
    /* The producer's own bounds, fixed at create (never re-read from the mapping). */
    uint64_t stride;
    uint64_t payload;
    uint32_t slots;
    /* The wake bookkeeping: waiters counted that no wake finds, wakes in a row that woke none. */
    uint32_t stale_waiters;
    uint32_t idle_wakes;
    uint64_t wakes; /* futex wakes made */
} fh_ring;

static inline uint64_t fh_ring_double_bits(double v) {
    uint64_t b;
    memcpy(&b, &v, sizeof b);
    return b;
}

static inline uint64_t fh_ring_now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000ull + (uint64_t)ts.tv_nsec;
}

static inline fh_ring_header *fh_ring_head(fh_ring *r) { return (fh_ring_header *)r->base; }

/* Creates the ring at `path`. Returns 0, or -1 with errno set. */
static inline int fh_ring_create(fh_ring *r, const char *path, uint32_t vectors, uint32_t samples,
                                 uint32_t sample_bits, double sample_rate_hz, double vector_pitch_mm,
                                 uint32_t slot_count) {
    uint64_t payload = (uint64_t)vectors * samples * 2u;
    uint64_t stride = (FH_RING_SLOT_HEADER_SIZE + payload + 63u) / 64u * 64u;
    size_t len = FH_RING_HEADER_SIZE + stride * slot_count;
    char tmp[4096];
    snprintf(tmp, sizeof tmp, "%s.tmp-%d", path, (int)getpid());
    int fd = open(tmp, O_RDWR | O_CREAT | O_TRUNC, 0660);
    if (fd < 0) return -1;
    /* The umask may have taken the group's write bit: set the mode readers need explicitly. */
    if (fchmod(fd, 0660) != 0 || ftruncate(fd, (off_t)len) != 0) { close(fd); return -1; }
    void *m = mmap(NULL, len, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
    close(fd);
    if (m == MAP_FAILED) return -1;
    r->base = (uint8_t *)m;
    r->len = len;
    r->next = 0;
    r->stride = stride;
    r->payload = payload;
    r->slots = slot_count;
    r->stale_waiters = 0;
    r->idle_wakes = 0;
    r->wakes = 0;
    fh_ring_header *h = fh_ring_head(r);
    __atomic_store_n(&h->magic, FH_RING_MAGIC, __ATOMIC_RELAXED);
    __atomic_store_n(&h->version, FH_RING_LAYOUT_VERSION, __ATOMIC_RELAXED);
    __atomic_store_n(&h->header_size, FH_RING_HEADER_SIZE, __ATOMIC_RELAXED);
    __atomic_store_n(&h->epoch, (fh_ring_now_ns() << 16) ^ (uint64_t)getpid() ^ 1u, __ATOMIC_RELAXED);
    __atomic_store_n(&h->vectors, vectors, __ATOMIC_RELAXED);
    __atomic_store_n(&h->samples, samples, __ATOMIC_RELAXED);
    __atomic_store_n(&h->sample_type, FH_RING_SAMPLE_INT16, __ATOMIC_RELAXED);
    __atomic_store_n(&h->sample_bits, sample_bits, __ATOMIC_RELAXED);
    __atomic_store_n(&h->sample_rate_hz, fh_ring_double_bits(sample_rate_hz), __ATOMIC_RELAXED);
    __atomic_store_n(&h->vector_pitch_mm, fh_ring_double_bits(vector_pitch_mm), __ATOMIC_RELAXED);
    __atomic_store_n(&h->axial_spacing_mm, fh_ring_double_bits(1540.0 * 1e3 / (2.0 * sample_rate_hz)), __ATOMIC_RELAXED);
    __atomic_store_n(&h->slot_count, slot_count, __ATOMIC_RELAXED);
    __atomic_store_n(&h->slot_stride, stride, __ATOMIC_RELAXED);
    __atomic_store_n(&h->payload_bytes, payload, __ATOMIC_RELAXED);
    __atomic_store_n(&h->write_seq, 0, __ATOMIC_RELAXED);
    __atomic_store_n(&h->producer_pid, (uint32_t)getpid(), __ATOMIC_RELAXED);
    __atomic_store_n(&h->state, FH_RING_STATE_READY, __ATOMIC_RELEASE);
    return rename(tmp, path);
}

/* Commits one frame of vectors * samples int16 samples. Never blocks. */
static inline void fh_ring_commit(fh_ring *r, uint64_t frame_number, uint64_t ticks, const int16_t *samples) {
    fh_ring_header *h = fh_ring_head(r);
    uint64_t n = r->next;
    uint64_t stride = r->stride, payload = r->payload;
    uint32_t slots = r->slots;
    uint8_t *slot_base = r->base + FH_RING_HEADER_SIZE + (n % slots) * stride;
    fh_ring_slot *slot = (fh_ring_slot *)slot_base;
    uint64_t *words = (uint64_t *)(slot_base + FH_RING_SLOT_HEADER_SIZE);
    __atomic_store_n(&slot->seq, 2 * n + 1, __ATOMIC_RELAXED);
    __atomic_thread_fence(__ATOMIC_RELEASE);
    const uint8_t *src = (const uint8_t *)samples;
    for (uint64_t i = 0; i < (payload + 7) / 8; i++) {
        uint64_t w = 0;
        size_t take = (payload - i * 8) < 8 ? (size_t)(payload - i * 8) : 8;
        memcpy(&w, src + i * 8, take);
        __atomic_store_n(&words[i], w, __ATOMIC_RELAXED);
    }
    __atomic_store_n(&slot->frame_number, frame_number, __ATOMIC_RELAXED);
    __atomic_store_n(&slot->digitiser_ticks, ticks, __ATOMIC_RELAXED);
    __atomic_store_n(&slot->payload_len, (uint32_t)payload, __ATOMIC_RELAXED);
    __atomic_store_n(&slot->host_ns, fh_ring_now_ns(), __ATOMIC_RELAXED);
    __atomic_store_n(&slot->seq, 2 * n + 2, __ATOMIC_RELEASE);
    __atomic_store_n(&h->write_seq, n + 1, __ATOMIC_SEQ_CST);
    __atomic_fetch_add(&h->notify, 1u, __ATOMIC_SEQ_CST);
    uint32_t waiters = __atomic_load_n(&h->waiters, __ATOMIC_SEQ_CST);
    if (waiters < r->stale_waiters) r->stale_waiters = waiters;
    if (waiters > r->stale_waiters) {
        long woken = syscall(SYS_futex, &h->notify, FUTEX_WAKE, 0x7fffffff, NULL, NULL, 0);
        r->wakes++;
        if (woken > 0) {
            r->idle_wakes = 0;
        } else if (++r->idle_wakes >= FH_RING_STALE_AFTER) {
            r->idle_wakes = 0;
            r->stale_waiters = waiters;
        }
    }
    r->next = n + 1;
}

/* Marks the ring closed and unmaps it. */
static inline void fh_ring_close(fh_ring *r) {
    fh_ring_header *h = fh_ring_head(r);
    __atomic_store_n(&h->state, FH_RING_STATE_CLOSED, __ATOMIC_SEQ_CST);
    __atomic_fetch_add(&h->notify, 1u, __ATOMIC_SEQ_CST);
    syscall(SYS_futex, &h->notify, FUTEX_WAKE, 0x7fffffff, NULL, NULL, 0);
    munmap(r->base, r->len);
}

#endif
