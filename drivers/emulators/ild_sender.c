/*
 * ild_sender.c: the optoNCDT 2300's Ethernet value stream with a real sensor's timing.
 *
 * Why it exists: the Python emulator (drivers/emulators/ild2300.py) sends whenever the
 * Python scheduler lets it, in bursts, so a value is as old as its burst. This sender is
 * one pthread that measures value k at its instant
 *     t_k = t0 + (k - k0) / rate                      (CLOCK_MONOTONIC)
 * and sends it, one frame per packet, at
 *     t_k + latency_cycles / rate
 * sleeping with clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME) (timer slack 1 ns) and,
 * if spin_ns > 0, spinning the last spin_ns before each instant (and, if rt_priority > 0
 * and the process may, under SCHED_FIFO). With a whole number of
 * latency cycles, measuring k + L and sending k fall on the same instant: one wake-up
 * per value.
 *
 * THE BYTES of a packet are drivers/ild_stream.py encode_packet's for one frame: a
 * 28-byte little-endian header (preamble "SAEM", order, serial, flags 0, 0, frames 1,
 * bytes per frame, counter_start + k as u32), then the frame's 32-bit words in the
 * layout's order: the distance (int32 nm or a raw error value), the counter
 * ((counter_start + k) & counter_mask) if selected, 0 for every other field.
 *
 * THE VALUE at t_k comes from a source chosen at start:
 *   ILD_SRC_CONSTANT  x = constant_m
 *   ILD_SRC_SINE      x = offset_m + amplitude_m * sin(freq_rad_s * (t_k - t_ref))
 *   ILD_SRC_SNAPSHOT  snapshot(ctx, out) gives out = {t_s, x_m, v_m_s} (t_s on
 *                     CLOCK_MONOTONIC, seconds); x = x_m + v_m_s * (t_k - t_s), taken
 *                     at t_k (a snapshot older than t_k is extrapolated forward; one
 *                     newer, when the thread woke late, backward). A snapshot that
 *                     fails (returns non-zero) or is not finite sends "not calculable".
 * and the distance is nearbyint((zero_m + x) * 1e9) nm (round half to even, as Python's
 * round()), clamped to int32.
 *
 * SOURCE CHANGES: ild_sender_set_source(s, cfg) takes cfg's source fields from the next
 * value on (e.g. the beam's snapshot once its device is open, a constant before it closes).
 * ERRORS: ild_sender_inject_error(s, raw, n): the next n values measured carry raw.
 * RE-ANCHORING: ild_sender_retime(s, t0_ns, rate_hz, &k0): the next value not yet
 * measured, k0, is measured at t0_ns, and the rest follow at the new rate.
 * SEND FAILURES: send(2) is non-blocking (MSG_DONTWAIT | MSG_NOSIGNAL). Any failure
 * (EAGAIN: the peer stopped reading and the socket buffer is full; EPIPE/ECONNRESET:
 * the peer is gone; a partial send) is counted and ends the thread. The fd stays the
 * caller's: this file never closes it.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <pthread.h>
#include <sched.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <time.h>

#define ILD_PREAMBLE 0x4D454153u
#define ILD_HEADER_BYTES 28
#define ILD_MAX_WORDS 16
#define ILD_MAX_LATENCY 4096
#define ILD_NOT_CALCULABLE 0x7FFFFFF8u

enum { ILD_SRC_CONSTANT = 0, ILD_SRC_SINE = 1, ILD_SRC_SNAPSHOT = 2 };

typedef int (*ild_snapshot_fn)(void *ctx, double out[3]);

/* Mirrored by drivers/emulators/ild_sender.py (_Config): keep the order. */
struct ild_sender_config {
	int32_t fd;
	int32_t n_words;      /* 32-bit words per frame (the layout's fields) */
	int32_t distance_word; /* index of the distance word */
	int32_t counter_word;  /* index of the counter word, -1 if not selected */
	uint32_t counter_mask; /* valid bits of the frame's counter word */
	uint32_t counter_start;
	uint32_t order;
	uint32_t serial;
	int64_t t0_ns;        /* value k0 is measured at t0_ns */
	int64_t k0;
	double rate_hz;
	int64_t first_k;      /* the first value to measure and send */
	int32_t latency_cycles;
	int32_t source;       /* ILD_SRC_* */
	int64_t spin_ns;      /* spin this long before each instant (0: sleep only) */
	double zero_m;        /* distance at x = 0 */
	double constant_m;
	double amplitude_m;
	double freq_rad_s;
	double offset_m;
	int64_t t_ref_ns;     /* the sine's phase origin */
	ild_snapshot_fn snapshot;
	void *snapshot_ctx;
	uint32_t error_raw;   /* initial error injection */
	int32_t error_left;
	int32_t rt_priority;  /* > 0: try SCHED_FIFO at this priority (needs the privilege) */
	int32_t cpu;          /* >= 0: pin the thread to this CPU (a sensor has its own clock) */
};

/* Mirrored by ild_sender.py (_Stats). */
struct ild_sender_stats {
	int64_t frames_sent;
	int64_t max_late_ns;    /* the largest (send returned - send due) */
	int64_t late_sum_ns;    /* sum of the same, for a mean */
	int64_t late_frames;    /* sends that returned more than one period after due */
	int64_t send_failures;
	int32_t last_errno;     /* errno of the failed send (0: a partial send) */
	int32_t running;        /* 1 until the thread ended */
	int64_t first_k;        /* the first value sent, its measuring instant, when sent */
	int64_t first_due_ns;
	int64_t first_sent_ns;
	int64_t next_k;         /* the next value to measure */
	int64_t snapshot_failures;
	int64_t error_left;
	int32_t sched_fifo;     /* 1: SCHED_FIFO took; 0: not asked; -errno: refused */
	int32_t pinned;         /* 1: the CPU affinity took; 0: not asked; -errno: refused */
};

struct ild_sender {
	struct ild_sender_config cfg;
	pthread_t thread;
	pthread_mutex_t lock; /* the anchor, the error injection, the statistics */
	int stop; /* __atomic */
	int joined;
	/* values measured, not yet sent: ring indexed by k % (latency + 1) */
	uint32_t *ring;
	int ring_len;
	struct ild_sender_stats st;
};

static int source_ok(const struct ild_sender_config *c);

static int64_t now_ns(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static void sleep_until(int64_t t_ns, int64_t spin_ns)
{
	int64_t wake = t_ns - spin_ns;
	struct timespec ts = { .tv_sec = wake / 1000000000LL, .tv_nsec = wake % 1000000000LL };
	while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR)
		;
	if (spin_ns > 0)
		while (now_ns() < t_ns)
			;
}

/* As sensor_clock.py _due_ns: t0 + ceil((k - k0) * 1e9 / rate). Under the lock. */
static int64_t due_ns(const struct ild_sender *s, int64_t k)
{
	return s->cfg.t0_ns + (int64_t)ceil((double)(k - s->cfg.k0) * 1e9 / s->cfg.rate_hz);
}

static void put_u32(uint8_t *p, uint32_t v)
{
	p[0] = (uint8_t)v;
	p[1] = (uint8_t)(v >> 8);
	p[2] = (uint8_t)(v >> 16);
	p[3] = (uint8_t)(v >> 24);
}

static void put_u16(uint8_t *p, uint16_t v)
{
	p[0] = (uint8_t)v;
	p[1] = (uint8_t)(v >> 8);
}

/* One packet of one frame; its length. Exported for the byte-for-byte test. */
int ild_sender_encode(const struct ild_sender_config *c, int64_t k, uint32_t raw, uint8_t *out)
{
	if (c->n_words < 1 || c->n_words > ILD_MAX_WORDS)
		return -1;
	uint32_t counter = c->counter_start + (uint32_t)k;
	put_u32(out, ILD_PREAMBLE);
	put_u32(out + 4, c->order);
	put_u32(out + 8, c->serial);
	put_u32(out + 12, 0);
	put_u32(out + 16, 0);
	put_u16(out + 20, 1);
	put_u16(out + 22, (uint16_t)(4 * c->n_words));
	put_u32(out + 24, counter);
	for (int i = 0; i < c->n_words; i++) {
		uint32_t w = 0;
		if (i == c->distance_word)
			w = raw;
		else if (i == c->counter_word)
			w = counter & c->counter_mask;
		put_u32(out + ILD_HEADER_BYTES + 4 * i, w);
	}
	return ILD_HEADER_BYTES + 4 * c->n_words;
}

/* The distance word for a position x (m): nm, rounded half to even, clamped to int32. */
static uint32_t distance_word(double zero_m, double x_m)
{
	double nm = nearbyint((zero_m + x_m) * 1e9);
	if (!isfinite(nm))
		return ILD_NOT_CALCULABLE;
	if (nm > 2147483647.0)
		nm = 2147483647.0;
	if (nm < -2147483648.0)
		nm = -2147483648.0;
	return (uint32_t)(int32_t)nm;
}

/* What value k, measured at t_ns, reports (under the lock: the injection counts down). */
static uint32_t measure(struct ild_sender *s, int64_t t_ns)
{
	const struct ild_sender_config *c = &s->cfg;
	if (c->error_left > 0) {
		s->cfg.error_left--;
		return c->error_raw;
	}
	double x;
	switch (c->source) {
	case ILD_SRC_SINE:
		x = c->offset_m + c->amplitude_m * sin(c->freq_rad_s * (double)(t_ns - c->t_ref_ns) * 1e-9);
		break;
	case ILD_SRC_SNAPSHOT: {
		double snap[3] = { 0.0, 0.0, 0.0 };
		if (c->snapshot == NULL || c->snapshot(c->snapshot_ctx, snap) != 0) {
			s->st.snapshot_failures++;
			return ILD_NOT_CALCULABLE;
		}
		x = snap[1] + snap[2] * ((double)t_ns * 1e-9 - snap[0]);
		break;
	}
	default:
		x = c->constant_m;
	}
	return distance_word(c->zero_m, x);
}

static void fail(struct ild_sender *s, int err)
{
	pthread_mutex_lock(&s->lock);
	s->st.send_failures++;
	s->st.last_errno = err;
	pthread_mutex_unlock(&s->lock);
}

static void *run(void *arg)
{
	struct ild_sender *s = arg;
	const int L = s->cfg.latency_cycles;
	uint8_t packet[ILD_HEADER_BYTES + 4 * ILD_MAX_WORDS];
	prctl(PR_SET_TIMERSLACK, 1UL, 0, 0, 0);
	if (s->cfg.rt_priority > 0) {
		struct sched_param sp = { .sched_priority = s->cfg.rt_priority };
		int err = pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp);
		pthread_mutex_lock(&s->lock);
		s->st.sched_fifo = err == 0 ? 1 : -err;
		pthread_mutex_unlock(&s->lock);
	}
	if (s->cfg.cpu >= 0) {
		cpu_set_t cpus;
		CPU_ZERO(&cpus);
		CPU_SET(s->cfg.cpu, &cpus);
		int err = pthread_setaffinity_np(pthread_self(), sizeof cpus, &cpus);
		pthread_mutex_lock(&s->lock);
		s->st.pinned = err == 0 ? 1 : -err;
		pthread_mutex_unlock(&s->lock);
	}
	int64_t j = s->cfg.first_k; /* the next instant: measure j, send j - L */
	while (!__atomic_load_n(&s->stop, __ATOMIC_ACQUIRE)) {
		pthread_mutex_lock(&s->lock);
		int64_t t = due_ns(s, j);
		int64_t period_ns = (int64_t)(1e9 / s->cfg.rate_hz);
		int64_t spin = s->cfg.spin_ns;
		pthread_mutex_unlock(&s->lock);
		if (now_ns() < t) {
			sleep_until(t, spin);
			pthread_mutex_lock(&s->lock); /* re-anchored meanwhile: re-plan */
			int64_t t_again = due_ns(s, j);
			pthread_mutex_unlock(&s->lock);
			if (t_again != t)
				continue;
		}
		if (__atomic_load_n(&s->stop, __ATOMIC_ACQUIRE))
			break;
		pthread_mutex_lock(&s->lock);
		s->ring[j % s->ring_len] = measure(s, t);
		s->st.next_k = j + 1;
		s->st.error_left = s->cfg.error_left;
		pthread_mutex_unlock(&s->lock);
		int64_t k = j - L;
		j++;
		if (k < s->cfg.first_k)
			continue;
		int n = ild_sender_encode(&s->cfg, k, s->ring[k % s->ring_len], packet);
		ssize_t sent = send(s->cfg.fd, packet, (size_t)n, MSG_DONTWAIT | MSG_NOSIGNAL);
		int64_t done = now_ns();
		if (sent != n) {
			fail(s, sent < 0 ? errno : 0);
			break;
		}
		int64_t late = done - t;
		pthread_mutex_lock(&s->lock);
		if (s->st.frames_sent == 0) {
			s->st.first_k = k;
			s->st.first_due_ns = due_ns(s, k);
			s->st.first_sent_ns = done;
		}
		s->st.frames_sent++;
		s->st.late_sum_ns += late;
		if (late > s->st.max_late_ns)
			s->st.max_late_ns = late;
		if (late > period_ns)
			s->st.late_frames++;
		pthread_mutex_unlock(&s->lock);
	}
	pthread_mutex_lock(&s->lock);
	s->st.running = 0;
	pthread_mutex_unlock(&s->lock);
	return NULL;
}

/* A running sender, or NULL with errno (EINVAL: a bad configuration). */
struct ild_sender *ild_sender_start(const struct ild_sender_config *cfg)
{
	if (cfg == NULL || cfg->fd < 0 || !(cfg->rate_hz > 0.0) || cfg->n_words < 1 ||
	    cfg->n_words > ILD_MAX_WORDS || cfg->distance_word < 0 ||
	    cfg->distance_word >= cfg->n_words || cfg->counter_word >= cfg->n_words ||
	    cfg->latency_cycles < 0 || cfg->latency_cycles > ILD_MAX_LATENCY || cfg->spin_ns < 0 ||
	    cfg->rt_priority < 0 || cfg->rt_priority > 99 || !source_ok(cfg)) {
		errno = EINVAL;
		return NULL;
	}
	struct ild_sender *s = calloc(1, sizeof(*s));
	if (s == NULL)
		return NULL;
	s->cfg = *cfg;
	s->ring_len = cfg->latency_cycles + 1;
	s->ring = calloc((size_t)s->ring_len, sizeof(uint32_t));
	if (s->ring == NULL) {
		free(s);
		errno = ENOMEM;
		return NULL;
	}
	pthread_mutex_init(&s->lock, NULL);
	s->st.running = 1;
	s->st.first_k = -1;
	s->st.next_k = cfg->first_k;
	s->st.error_left = cfg->error_left;
	int err = pthread_create(&s->thread, NULL, run, s);
	if (err != 0) {
		pthread_mutex_destroy(&s->lock);
		free(s->ring);
		free(s);
		errno = err;
		return NULL;
	}
	return s;
}

/* Copy the statistics; 0, or -1 for a NULL sender. */
int ild_sender_stats(struct ild_sender *s, struct ild_sender_stats *out)
{
	if (s == NULL || out == NULL)
		return -1;
	pthread_mutex_lock(&s->lock);
	*out = s->st;
	pthread_mutex_unlock(&s->lock);
	return 0;
}

/* The next n values measured carry raw (n = 0 ends an injection). */
int ild_sender_inject_error(struct ild_sender *s, uint32_t raw, int32_t n)
{
	if (s == NULL)
		return -1;
	pthread_mutex_lock(&s->lock);
	s->cfg.error_raw = raw;
	s->cfg.error_left = n > 0 ? n : 0;
	s->st.error_left = s->cfg.error_left;
	pthread_mutex_unlock(&s->lock);
	return 0;
}

static int source_ok(const struct ild_sender_config *c)
{
	return c->source >= ILD_SRC_CONSTANT && c->source <= ILD_SRC_SNAPSHOT &&
	       (c->source != ILD_SRC_SNAPSHOT || c->snapshot != NULL);
}

/* Measure from now on with src's source fields (source, zero_m, constant_m, amplitude_m,
 * freq_rad_s, offset_m, t_ref_ns, snapshot, snapshot_ctx). Values are measured under the
 * lock this takes: once it returns, the old snapshot function is not running and is not
 * called again (its ctx may go). 0, or -1 (EINVAL) for a bad source. */
int ild_sender_set_source(struct ild_sender *s, const struct ild_sender_config *src)
{
	if (s == NULL || src == NULL || !source_ok(src)) {
		errno = EINVAL;
		return -1;
	}
	pthread_mutex_lock(&s->lock);
	s->cfg.source = src->source;
	s->cfg.zero_m = src->zero_m;
	s->cfg.constant_m = src->constant_m;
	s->cfg.amplitude_m = src->amplitude_m;
	s->cfg.freq_rad_s = src->freq_rad_s;
	s->cfg.offset_m = src->offset_m;
	s->cfg.t_ref_ns = src->t_ref_ns;
	s->cfg.snapshot = src->snapshot;
	s->cfg.snapshot_ctx = src->snapshot_ctx;
	pthread_mutex_unlock(&s->lock);
	return 0;
}

/* Measure the next value not yet measured (*k0_out) at t0_ns, then at rate_hz. */
int ild_sender_retime(struct ild_sender *s, int64_t t0_ns, double rate_hz, int64_t *k0_out)
{
	if (s == NULL || !(rate_hz > 0.0))
		return -1;
	pthread_mutex_lock(&s->lock);
	s->cfg.k0 = s->st.next_k;
	s->cfg.t0_ns = t0_ns;
	s->cfg.rate_hz = rate_hz;
	if (k0_out != NULL)
		*k0_out = s->cfg.k0;
	pthread_mutex_unlock(&s->lock);
	return 0;
}

/* Wait up to timeout_ns for the thread to end by itself (a send failure); 0 once it has
 * ended and is joined, ETIMEDOUT otherwise. */
int ild_sender_wait(struct ild_sender *s, int64_t timeout_ns)
{
	if (s == NULL)
		return EINVAL;
	if (s->joined)
		return 0;
	struct timespec ts;
	clock_gettime(CLOCK_REALTIME, &ts); /* pthread_timedjoin_np's clock */
	int64_t t = (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec + (timeout_ns > 0 ? timeout_ns : 0);
	ts.tv_sec = t / 1000000000LL;
	ts.tv_nsec = t % 1000000000LL;
	int err = pthread_timedjoin_np(s->thread, NULL, &ts);
	if (err == 0)
		s->joined = 1;
	return err;
}

/* Stop the thread and wait for it (idempotent); the fd stays open. */
void ild_sender_stop(struct ild_sender *s)
{
	if (s == NULL || s->joined)
		return;
	__atomic_store_n(&s->stop, 1, __ATOMIC_RELEASE);
	pthread_join(s->thread, NULL);
	s->joined = 1;
}

/* Stop, then free the sender. */
void ild_sender_free(struct ild_sender *s)
{
	if (s == NULL)
		return;
	ild_sender_stop(s);
	pthread_mutex_destroy(&s->lock);
	free(s->ring);
	free(s);
}

/* A snapshot source for tests: ctx points to {t_s, x_m, v_m_s}; returns 0 (a NaN t_s:
 * -1, a failing snapshot). */
int ild_sender_test_snapshot(void *ctx, double out[3])
{
	const double *snap = ctx;
	if (snap == NULL || isnan(snap[0]))
		return -1;
	out[0] = snap[0];
	out[1] = snap[1];
	out[2] = snap[2];
	return 0;
}

/* The struct sizes, so the Python mirror can check its layout. */
int ild_sender_sizeof_config(void)
{
	return (int)sizeof(struct ild_sender_config);
}

int ild_sender_sizeof_stats(void)
{
	return (int)sizeof(struct ild_sender_stats);
}
