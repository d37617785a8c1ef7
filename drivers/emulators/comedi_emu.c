/*
 * comedi_emu.c: comedilib's ABI over emulated Advantech PCI-171x cards whose analog
 * output drives a simulated piezo beam (through an amplifier) and whose analog input
 * reads the beam's tip through a laser sensor's analog box.
 *
 * Why it exists: no test machine has the card or may load kernel modules (comedi_test),
 * so rtctl's comedi backend is tested against this library instead of libcomedi.so.0.
 * It is compiled against the real <comedilib.h>, so the compiler checks every prototype;
 * a binding loads it by path as it loads the real one (its soname is its own, so both
 * can live in one process).
 * Where the real stack (comedilib 0.11 over the mainline adv_pci1710 driver) has a
 * documented or observable behaviour, this file reproduces it: return values, errno,
 * validation order, range tables, conversion arithmetic (bit for bit).
 *
 * THE DEVICE NODE is a text file of `key = value` lines (`#` starts a comment). open(2)
 * opens it O_RDWR like comedi_open does, so a missing file or missing permission gives
 * the genuine errno. Keys (all optional except board):
 *   board = pci1710 | pci1710hg | pci1711 | pci1713 | pci1716
 *   busy = 0|1           1: comedi_open fails with EBUSY (device in use)
 *   deny = 0|1           1: comedi_open fails with EACCES (root ignores file modes)
 *   plant_mu, plant_mu1, plant_wn2, plant_k1, plant_k2, plant_b      the beam, tip SI:
 *       x'' = -(mu + mu1 x^2) x' - x (wn2 + x^2 (k1 + k2 x^2)) + b * V_amp
 *       defaults: wn2 = 2637^2, mu = 2*0.01*2637, b = 2637^2 * 1.335e-6 (1.335 um/V)
 *   substep_s = 5e-6     RK4 substep (the longest; each interval is split evenly)
 *   clock = realtime | virtual | slots
 *       realtime: each call integrates the CLOCK_MONOTONIC time since the previous call
 *                 (at most MAX_STEP_S), the AO voltage held (zero-order hold)
 *       virtual:  each call advances exactly virtual_dt_s (deterministic tests)
 *       slots:    each call advances the beam to the nearest whole sample period
 *                 (virtual_dt_s) of real time: a hardware-clocked DAQ that samples and
 *                 updates on its clock's edges, so a late tick is not a late sample but
 *                 skipped periods still pass (the simulated backend's semantics); a gap
 *                 over SLOT_REANCHOR_S (the loop starting) re-anchors the edges
 *   virtual_dt_s = 5e-5
 *   ao_channel = 0       AO channel wired to the amplifier
 *   amp_gain = 20, amp_bias_v = 0, amp_input_min_v = -10, amp_input_max_v = 10,
 *   amp_limit_v = 200    amplifier: out = clip(gain * clip(AO - bias, in_min, in_max),
 *                        -limit, limit)
 *   ao_ext_ref_v = 10    the card's external reference: AO volts at full scale on the
 *                        external-reference range (range 2; 4 on the pci1716)
 *   ai_channel = 0       AI channel wired to the laser box; other channels read 0 V
 *   laser_range_m = 2e-3, laser_zero_m = 1e-3 (distance with the tip at 0),
 *   laser_sign = 1 | -1, laser_v_min = 0, laser_v_max = 10 (volts at the start/end of
 *                        the measuring range; beyond it the box holds the nearest end)
 *   noise_v_rms = 0, seed = 1     Gaussian noise on each AI conversion
 *   irq = 0 | 1          1: the card has its interrupt, so the AI offers comedi commands
 *                        (needs clock = realtime). Default 0, insn only, as before.
 *
 * SUBDEVICES follow the mainline adv_pci1710 driver: 0 AI, then AO (not on the 1713),
 * then DI (16), DO (16) and the 8254 counter (3 channels, 1 and 2 busy as the pacer) on
 * every board but the 1713.
 *
 * COMMANDS (hardware-timed AI; mainline adv_pci1710's cmd interface and comedi_fops's
 * core). Only with irq = 1 and clock = realtime: then the AI has SDF_CMD_READ (and the
 * core's SDF_CMD), len_chanlist = n_chan, comedi_get_read_subdevice = 0. Otherwise, as on
 * a card without an IRQ, comedi_command and comedi_command_test fail with EIO and the
 * buffer size is 0 (virtual and slots clocks have no CLOCK_MONOTONIC to pace against).
 *   comedi_command_test: the driver's stages, the cmd corrected in place: 1 sources
 *     (start NOW|EXT, scan_begin FOLLOW, convert TIMER|EXT, scan_end COUNT, stop
 *     COUNT|NONE), 2 one source each, 3 arguments (convert_arg >= 10000 ns, 4000 on the
 *     pci1716 (unverified); scan_end_arg = chanlist_len; stop_arg >= 1 or 0), 4 the 8254
 *     pacer's rounding (10 MHz, two cascaded 16-bit divisors, CMDF_ROUND_*), 5 the channel
 *     list (consecutive channels, repeating). The core's checks come first: ENODEV bad
 *     subdevice, EIO no commands, EINVAL chanlist too long or a bad chanspec.
 *   comedi_command: EBUSY while a command holds the AI, EINVAL no channels, EAGAIN (cmd
 *     corrected) when the test fails. Conversion j (channel j mod chanlist_len) happens at
 *     t0 + j * convert_arg on CLOCK_MONOTONIC, t0 = one pacer period after the call (the
 *     8254's first edge), so scan k of one channel is at t0 + k * period. TRIG_EXT start
 *     or convert is accepted but nothing drives the trigger: no conversion ever comes.
 *   Lazily produced: every call on the device (instructions, buffer and flag queries,
 *   comedi_poll, rtctl_emu_get/set) first integrates the beam to each due conversion with
 *   the AO held (zero-order hold from the last AO write's call), converts there (the same
 *   ai_convert: noise, ai_stuck, ai_overrange apply) into the card's FIFO and, unless the
 *   interrupt is stalled, into the buffer; then integrates to now. A sample is the beam at
 *   its conversion instant whenever the consumer calls; an AO write acts from its call.
 *   CMDF_WAKE_EOS: an interrupt per conversion; without it, one per half FIFO (batches of
 *   2048 samples on the 1710), as the driver. While a command holds the AI, AI
 *   instructions fail with EBUSY (parse_insn).
 *   Buffer: sampl_t samples (2 bytes, no SDF_LSAMPL) in a ring of comedi_get_buffer_size
 *   bytes (2 MiB default, max 20 MiB: the kernel's Kconfig defaults; comedi_set_buffer_size
 *   rounds up to pages, EPERM past the max, EBUSY while busy; comedi_set_max_buffer_size
 *   needs root, else EPERM). comedi_fileno returns a memfd holding the ring: mmap(2) it
 *   (MAP_SHARED, offset 0, the buffer size) and read samples in place; a resize changes
 *   the file, so map again after one (the kernel's EBUSY for a mapped buffer is not
 *   emulated). comedi_get_buffer_contents / _offset / _read_offset / _write_offset /
 *   _read_count / _write_count and comedi_mark_buffer_read are COMEDI_BUFINFO: EINVAL when
 *   no command holds the subdevice; marking more than is there marks what is there (the
 *   kernel caps it; no error); once a stopped command's buffer is drained the subdevice
 *   becomes free, and if the command ended in error that call fails with EPIPE, which
 *   libcomedi reports as EBUF_OVR "Buffer overflow" for contents and mark.
 *   comedi_cancel: stops, drops the buffer and the FIFO, frees the subdevice (0 if idle;
 *   EINVAL for a subdevice without commands). comedi_poll: 0 when idle, EINVAL while busy
 *   (adv_pci1710 has no poll method). comedi_get_subdevice_flags is live, as libcomedi's
 *   SUBDINFO: SDF_BUSY | SDF_BUSY_OWNER while held, SDF_RUNNING while converting.
 *   comedi_get_cmd_src_mask / _generic_timed and read(2) are not emulated.
 *   Failures, each ending the command with an error (no SDF_RUNNING, cmd_error = 1):
 *     buffer overrun: a sample finds the ring full (nobody marked it read in time); what
 *       came before stays readable, then EPIPE/EBUF_OVR as above;
 *     FIFO overrun: the card's FIFO (4096 samples on the 1710/1710hg/1713, 1024 on the
 *       1711 and, unverified, the 1716) is full when the interrupt comes ("FIFO Full
 *       status (Fatal Error!)"); later conversions are lost. See irq_stall_s.
 *   The emulator gives no sample times: the consumer knows them as t0 + k * period.
 *
 * SNAPSHOT (for a sensor emulator in another thread): int rtctl_emu_snapshot(dev, out[3])
 *   writes out[0] = t_s, the time of the last integration (CLOCK_MONOTONIC seconds on the
 *   realtime clock; the emulated time_s on the virtual clock; the last slot edge on the
 *   slots clock), out[1] = x_m, out[2] = v_m_s, read together under the device's mutex.
 *   It does not advance the beam. 0, or -1 with EINVAL (errno and comedi_errno) for a bad
 *   handle or NULL out. rtctl_emu_snapshot_now(dev, out[3]): the same after bringing the
 *   beam (and a running command) up to now on the realtime clock (for the laser emulator:
 *   a beam moves between the host's calls).
 *
 * LOCKS: comedi_lock/comedi_unlock take an open-file-description byte lock on the device
 * file (one byte per subdevice): a second handle's lock fails with EBUSY, as the kernel's
 * does for a second file, and closing the handle releases it.
 *
 * EXTRA SYMBOLS for tests (introspection and fault injection):
 *   double rtctl_emu_get(comedi_t *dev, const char *key)
 *       x_m, v_m_s (beam state), ao_volts (DAC output on ao_channel), amp_volts (the
 *       beam's input), ai_volts (laser box output), time_s (integrated time),
 *       insnlist_calls (calls that executed instructions: do_insnlist, do_insn,
 *       data_read, data_write), ao_writes (AO samples), ai_reads (AI conversions), and
 *       any numeric key above or below; NaN with errno EINVAL for an unknown key
 *       (errno 0 on success, so that a diverged beam's NaN is not mistaken for one).
 *       The command's (a running one is first caught up to now): scans (whole scans
 *       converted since comedi_command, 0 when idle), conversions, scans_delivered
 *       (scans in the buffer), fifo_samples, cmd_t0_ns (conversion 0, CLOCK_MONOTONIC
 *       ns), cmd_base_ns (t0 plus the pacer stalls), cmd_period_ns (scan period),
 *       cmd_convert_ns, cmd_running, cmd_busy (held until drained or cancelled),
 *       cmd_error, cmd_buffer_bytes (unread); last_ns (the beam's time, ns).
 *   int rtctl_emu_set(comedi_t *dev, const char *key, double value)
 *       fail_insnlists  the next N instruction calls fail with EIO (time still passes)
 *       ai_stuck = 1    AI conversions repeat each channel's last code (0 if none yet)
 *       ai_overrange = 1  AI conversions return maxdata
 *       delay_us        each instruction call busy-waits this long first (a slow bus)
 *       noise_v_rms, x_m, v_m_s, plant_*
 *       irq_stall_s = x   (running command) no interrupt is handled for x s from now:
 *                         conversions pile up in the FIFO and arrive as one late batch
 *                         when it ends, or, if the FIFO filled meanwhile (a stall of
 *                         4096 / rate s on the 1710), the command ends with an error
 *       pacer_stall_s = x (running command) the 8254 freezes for x s: no conversion, so
 *                         the scan count stops (the consumer's underrun); the pacer's
 *                         edges resume x s later (cmd_base_ns moves), no error
 *       0, or -1 (errno EINVAL) for an unknown key or a value out of its domain.
 */

#define _GNU_SOURCE /* F_OFD_SETLK */
#include <comedilib.h>
#include <comedi_errno.h>

#include <ctype.h>
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <pthread.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <time.h>
#include <unistd.h>

double rtctl_emu_get(comedi_t *it, const char *key);
int rtctl_emu_set(comedi_t *it, const char *key, double value);
int rtctl_emu_snapshot(comedi_t *it, double out[3]);
int rtctl_emu_snapshot_now(comedi_t *it, double out[3]);

#define EMU_MAGIC 0x72746365u /* tells a live handle from a closed or foreign one */
#define MAX_SUBDEVS 5
#define MAX_RANGES 12
#define MAX_AI_CHANS 32
#define N_AO_CHANS 2
#define N_DIO_CHANS 16
#define MAX_INSNS 65536   /* the kernel's limits on one COMEDI_INSNLIST */
#define MAX_SAMPLES 65536
#define MAX_WAIT_NS 100000u /* INSN_WAIT's limit in the kernel */
#define MAX_STEP_S 1.0    /* longest gap one realtime call integrates: ~26 decay times */
#define CLOCK_REALTIME_ 0
#define CLOCK_VIRTUAL_ 1
#define CLOCK_SLOTS_ 2
#define SLOT_REANCHOR_S 0.02 /* clock = slots: a longer gap between calls re-anchors */
#define SLOT_EARLY 0.1        /* clock = slots: a call this early (periods) is its edge's */
#define MAX_SUBSTEPS 1e8  /* bounds one call's work whatever substep_s says */
#define MAX_FILE_BYTES 65536
#define DEFAULT_BUF_BYTES (2048u * 1024u)      /* CONFIG_COMEDI_DEFAULT_BUF_SIZE_KB */
#define DEFAULT_BUF_MAX_BYTES (20480u * 1024u) /* CONFIG_COMEDI_DEFAULT_BUF_MAXSIZE_KB */
#define OSC_BASE_NS 100u                       /* the pacer's 10 MHz clock */
#define I8254_MAX_COUNT 0x10000u

/* ---- errors: comedi_errno() is per thread (libcomedi's is a plain global) ---- */

static __thread int emu_errno;
static enum comedi_oor_behavior oor_behavior = COMEDI_OOR_NAN;

static int fail(int err)
{
	emu_errno = err;
	return -1;
}

/* for the validators, which answer "is it valid?" */
static int invalid(int err)
{
	emu_errno = err;
	return 0;
}

/* libcomedi's own error texts, for its codes COMEDI_NOERROR.. (comedi_errno.h) */
static const char *const LIB_ERRORS[] = {
	"No error", "Unknown error", "Bad comedi_t structure", "Invalid subdevice",
	"Invalid channel", "Buffer overflow", "Buffer underflow", "Command not supported",
	"Not supported",
};

/* ---- range tables, as the kernel holds them: millionths of a unit ---- */

struct krange {
	int min_u, max_u;
	unsigned int flags;
};

struct krange_table {
	unsigned int length;
	struct krange r[MAX_RANGES];
};

#define BIPOLAR(u) { -(u), (u), UNIT_volt }
#define UNIPOLAR(u) { 0, (u), UNIT_volt }
/* The kernel's RANGE_ext(0, 1). libcomedi 0.11 copies the kernel's flags into the unit
 * field unmasked, so a program sees unit == RF_EXTERNAL (UNIT_volt | RF_EXTERNAL). */
#define EXTERNAL_REF { 0, 1000000, UNIT_volt | RF_EXTERNAL }

static const struct krange_table AI_PCI1710 = { 9, {
	BIPOLAR(5000000), BIPOLAR(2500000), BIPOLAR(1250000), BIPOLAR(625000),
	BIPOLAR(10000000), UNIPOLAR(10000000), UNIPOLAR(5000000), UNIPOLAR(2500000),
	UNIPOLAR(1250000) } };
static const struct krange_table AI_PCI1710HG = { 12, {
	BIPOLAR(5000000), BIPOLAR(500000), BIPOLAR(50000), BIPOLAR(5000),
	BIPOLAR(10000000), BIPOLAR(1000000), BIPOLAR(100000), BIPOLAR(10000),
	UNIPOLAR(10000000), UNIPOLAR(1000000), UNIPOLAR(100000), UNIPOLAR(10000) } };
static const struct krange_table AI_PCI1711 = { 5, {
	BIPOLAR(10000000), BIPOLAR(5000000), BIPOLAR(2500000), BIPOLAR(1250000),
	BIPOLAR(625000) } };
static const struct krange_table AO_PCI171X = { 3, {
	UNIPOLAR(5000000), UNIPOLAR(10000000), EXTERNAL_REF } };
/* pci1716: out-of-tree driver, order unverified (HARDWARE.md lists these ranges) */
static const struct krange_table AO_PCI1716 = { 5, {
	UNIPOLAR(5000000), UNIPOLAR(10000000), BIPOLAR(5000000), BIPOLAR(10000000),
	EXTERNAL_REF } };
static const struct krange_table RANGE_DIGITAL = { 1, { UNIPOLAR(1000000) } };
static const struct krange_table RANGE_UNKNOWN = { 1, { { 0, 1, UNIT_volt } } };

/* ---- boards ---- */

struct board {
	const char *name, *driver;
	unsigned int ai_chans, ai_flags;
	lsampl_t ai_maxdata;
	const struct krange_table *ai_ranges;
	lsampl_t ao_maxdata; /* 0: no analog output */
	const struct krange_table *ao_ranges;
	int has_dio; /* DI, DO and the 8254 counter */
	unsigned int fifo_samples; /* the A/D FIFO's depth */
	unsigned int ai_ns_min;    /* the shortest convert_arg a command accepts */
};

/* Mainline flags: every AI is ground-referenced, all but the 1711 also differential;
 * no board reports SDF_COMMON any more (older drivers did). */
#define AI_GD (SDF_READABLE | SDF_GROUND | SDF_DIFF)

/* FIFO depth: mainline reads half a FIFO per interrupt, 2048 samples (512 on the 1711),
 * so 4096 (1024); the 1716's 1024 is its datasheet's figure (unverified). ai_ns_min:
 * mainline's cmdtest takes convert_arg >= 10000 ns on every board; the 1716's 4000 ns
 * (250 kS/s) is the out-of-tree driver's expected figure (unverified). */
static const struct board BOARDS[] = {
	{ "pci1710", "adv_pci1710", 16, AI_GD, 0x0fff, &AI_PCI1710, 0x0fff, &AO_PCI171X, 1,
	  4096, 10000 },
	{ "pci1710hg", "adv_pci1710", 16, AI_GD, 0x0fff, &AI_PCI1710HG, 0x0fff, &AO_PCI171X,
	  1, 4096, 10000 },
	{ "pci1711", "adv_pci1710", 16, SDF_READABLE | SDF_GROUND, 0x0fff, &AI_PCI1711,
	  0x0fff, &AO_PCI171X, 1, 1024, 10000 },
	{ "pci1713", "adv_pci1710", 32, AI_GD, 0x0fff, &AI_PCI1710, 0, NULL, 0, 4096, 10000 },
	{ "pci1716", "adv_pci1716", 16, AI_GD, 0xffff, &AI_PCI1710, 0xffff, &AO_PCI1716, 1,
	  1024, 4000 },
};

/* ---- settings: every numeric key of the device file and of rtctl_emu_set ---- */

struct params {
	double plant_mu, plant_mu1, plant_wn2, plant_k1, plant_k2, plant_b;
	double substep_s, virtual_dt_s;
	double ao_channel, amp_gain, amp_bias_v, amp_input_min_v, amp_input_max_v;
	double amp_limit_v, ao_ext_ref_v;
	double ai_channel, laser_range_m, laser_zero_m, laser_sign, laser_v_min, laser_v_max;
	double noise_v_rms, seed, busy, deny, irq;
	double fail_insnlists, ai_stuck, ai_overrange, delay_us; /* faults: set only */
};

enum { IN_FILE = 1, BY_SET = 2 };
enum check { ANY, NONNEG, POSITIVE, FLAG, COUNT, SIGN };

struct key_spec {
	const char *name;
	size_t offset;
	unsigned int where;
	enum check check;
};

#define KEY(field, where, check) { #field, offsetof(struct params, field), where, check }

static const struct key_spec KEYS[] = {
	KEY(plant_mu, IN_FILE | BY_SET, ANY),	  KEY(plant_mu1, IN_FILE | BY_SET, ANY),
	KEY(plant_wn2, IN_FILE | BY_SET, ANY),	  KEY(plant_k1, IN_FILE | BY_SET, ANY),
	KEY(plant_k2, IN_FILE | BY_SET, ANY),	  KEY(plant_b, IN_FILE | BY_SET, ANY),
	KEY(substep_s, IN_FILE, POSITIVE),	  KEY(virtual_dt_s, IN_FILE, POSITIVE),
	KEY(ao_channel, IN_FILE, COUNT),	  KEY(amp_gain, IN_FILE, ANY),
	KEY(amp_bias_v, IN_FILE, ANY),		  KEY(amp_input_min_v, IN_FILE, ANY),
	KEY(amp_input_max_v, IN_FILE, ANY),	  KEY(amp_limit_v, IN_FILE, NONNEG),
	KEY(ao_ext_ref_v, IN_FILE, ANY),	  KEY(ai_channel, IN_FILE, COUNT),
	KEY(laser_range_m, IN_FILE, POSITIVE),	  KEY(laser_zero_m, IN_FILE, ANY),
	KEY(laser_sign, IN_FILE, SIGN),		  KEY(laser_v_min, IN_FILE, ANY),
	KEY(laser_v_max, IN_FILE, ANY),		  KEY(noise_v_rms, IN_FILE | BY_SET, NONNEG),
	KEY(seed, IN_FILE, COUNT),		  KEY(busy, IN_FILE, FLAG),
	KEY(deny, IN_FILE, FLAG),		  KEY(irq, IN_FILE, FLAG),
	KEY(fail_insnlists, BY_SET, COUNT),
	KEY(ai_stuck, BY_SET, FLAG),		  KEY(ai_overrange, BY_SET, FLAG),
	KEY(delay_us, BY_SET, NONNEG),
};

static const struct key_spec *find_key(const char *name)
{
	for (size_t i = 0; i < sizeof(KEYS) / sizeof(KEYS[0]); i++)
		if (strcmp(KEYS[i].name, name) == 0)
			return &KEYS[i];
	return NULL;
}

static int value_ok(enum check check, double v)
{
	switch (check) {
	case ANY:
		return isfinite(v);
	case NONNEG:
		return isfinite(v) && v >= 0;
	case POSITIVE:
		return isfinite(v) && v > 0;
	case FLAG:
		return v == 0 || v == 1;
	case COUNT:
		return v >= 0 && v <= 9007199254740992.0 && v == floor(v);
	case SIGN:
		return v == 1 || v == -1;
	}
	return 0;
}

/* ---- the device ---- */

struct subdev {
	int type;
	unsigned int flags, n_chan, n_ranges;
	lsampl_t maxdata;
	comedi_range ranges[MAX_RANGES];
};

#define MAX_FIFO 4096

/* The AI's asynchronous side: comedi's buffer (a ring of sampl_t in a memfd, so that a
 * program can mmap it as it mmaps /dev/comediN), the card's FIFO and 8254 pacer. */
struct async {
	int enabled;                 /* SDF_CMD_READ: irq = 1 and clock = realtime */
	int buf_fd;                  /* memfd of the ring: comedi_fileno, mmap(2) */
	unsigned char *buf;          /* the emulator's MAP_SHARED view of it */
	unsigned int size, max_size; /* prealloc_bufsz and max_bufsize (bytes) */
	unsigned int write_count, read_count, write_ptr, read_ptr; /* bytes, as the kernel's */
	int busy;                    /* a command holds the subdevice until drained/cancelled */
	int running;                 /* COMEDI_SRF_RUNNING */
	int error;                   /* COMEDI_SRF_ERROR: ended by an overrun */
	int pacing;                  /* the pacer converts (TRIG_NOW + TRIG_TIMER) */
	comedi_cmd cmd;
	unsigned int chanlist[MAX_AI_CHANS];
	int64_t t0_ns;               /* CLOCK_MONOTONIC of conversion 0 */
	int64_t base_ns;             /* t0_ns plus every pacer stall so far */
	int64_t conv_ns;             /* convert_arg: one conversion per conv_ns */
	uint64_t conversions;        /* conversions done since the command started */
	uint64_t stop_conversions;   /* stop_src TRIG_COUNT: stop_arg * chanlist_len; else 0 */
	uint64_t scans_done;         /* whole scans written to the buffer */
	unsigned int cur_chan;       /* index in the chanlist of the next sample written */
	sampl_t fifo[MAX_FIFO];
	unsigned int fifo_head, fifo_count;
	int64_t irq_stall_until_ns;  /* no interrupt is handled before this time */
	unsigned int next_div1, next_div2; /* the 8254 divisors the last cmdtest chose */
};

struct comedi_t_struct {
	unsigned int magic;
	pthread_mutex_t lock; /* one caller on the "bus" at a time */
	const struct board *board;
	struct params p;
	int virtual_clock; /* CLOCK_REALTIME_, CLOCK_VIRTUAL_ or CLOCK_SLOTS_ */
	unsigned int n_subdevs;
	int ao_subdev; /* -1: the board has none */
	struct subdev sub[MAX_SUBDEVS];
	/* state (under lock) */
	double x_m, v_m_s, time_s;
	struct timespec last_call;
	int lock_fd;                 /* comedi_lock: an open file description of the device
	                              * file holding one OFD byte lock per locked subdevice */
	char path[4096];
	struct timespec slot_anchor; /* clock = slots: the edge of period 0 */
	long slot;                   /* periods advanced since the anchor */
	lsampl_t ao_raw[N_AO_CHANS];
	unsigned int ao_range[N_AO_CHANS];
	lsampl_t ai_last[MAX_AI_CHANS];
	unsigned int do_bits;
	uint64_t rng;
	double spare_normal;
	int has_spare;
	uint64_t calls, ao_writes, ai_reads;
	struct async as;
};

static double *param_ptr(comedi_t *d, const struct key_spec *k)
{
	return (double *)((char *)&d->p + k->offset);
}

static void catch_up(comedi_t *d);

static int valid_dev(const comedi_t *it)
{
	if (it == NULL || it->magic != EMU_MAGIC)
		return invalid(EBAD_CT);
	return 1;
}

static int valid_subd(const comedi_t *it, unsigned int subd)
{
	if (!valid_dev(it))
		return 0;
	if (subd >= it->n_subdevs)
		return invalid(EINVAL_SUBD);
	return 1;
}

static int valid_chan(const comedi_t *it, unsigned int subd, unsigned int chan)
{
	if (!valid_subd(it, subd))
		return 0;
	if (chan >= it->sub[subd].n_chan)
		return invalid(EINVAL_CHAN);
	return 1;
}

/* ---- comedi_open: read, parse and check the device file ---- */

static void default_params(struct params *p)
{
	const double wn = 2637.0;

	memset(p, 0, sizeof(*p));
	p->plant_wn2 = wn * wn;
	p->plant_mu = 2.0 * 0.01 * wn;
	p->plant_b = wn * wn * 1.335e-6;
	p->substep_s = 5e-6;
	p->virtual_dt_s = 5e-5;
	p->amp_gain = 20.0;
	p->amp_input_min_v = -10.0;
	p->amp_input_max_v = 10.0;
	p->amp_limit_v = 200.0;
	p->ao_ext_ref_v = 10.0;
	p->laser_range_m = 2e-3;
	p->laser_zero_m = 1e-3;
	p->laser_sign = 1.0;
	p->laser_v_max = 10.0;
	p->seed = 1.0;
}

/* The whole file as a C string, or NULL with errno set (by open(2) or read(2)). */
static char *read_device_file(const char *path)
{
	int fd = open(path, O_RDWR | O_CLOEXEC), err = 0;
	char *buf;
	size_t len = 0;
	ssize_t got = 1;

	if (fd < 0)
		return NULL;
	buf = malloc(MAX_FILE_BYTES + 1);
	while (buf != NULL && got > 0 && len <= MAX_FILE_BYTES) {
		got = read(fd, buf + len, MAX_FILE_BYTES + 1 - len);
		if (got > 0)
			len += (size_t)got;
		else if (got < 0 && errno == EINTR)
			got = 1;
		else if (got < 0)
			err = errno;
	}
	close(fd);
	if (buf == NULL)
		err = ENOMEM;
	else if (len > MAX_FILE_BYTES)
		err = EFBIG;
	if (err) {
		free(buf);
		errno = err;
		return NULL;
	}
	buf[len] = '\0';
	return buf;
}

static char *trim(char *s)
{
	char *end;

	while (isspace((unsigned char)*s))
		s++;
	end = s + strlen(s);
	while (end > s && isspace((unsigned char)end[-1]))
		*--end = '\0';
	return s;
}

struct parse_ctx {
	const char *path;
	int line;
	char board[64]; /* a longer name is cut, and then unknown */
};

/* A malformed file is a broken fixture: say where on stderr, and fail with EINVAL. */
static int parse_error(const struct parse_ctx *ctx, const char *what, const char *key)
{
	fprintf(stderr, "comedi_emu: %s:%d: %s '%s'\n", ctx->path, ctx->line, what, key);
	return EINVAL;
}

static int parse_number(const char *text, double *out)
{
	char *end;

	errno = 0;
	*out = strtod(text, &end);
	return *text != '\0' && *end == '\0' && errno == 0;
}

static int parse_setting(comedi_t *d, struct parse_ctx *ctx, char *key, char *value)
{
	const struct key_spec *spec;
	double v;

	if (strcmp(key, "board") == 0) { /* checked once the whole file is read */
		snprintf(ctx->board, sizeof(ctx->board), "%s", value);
		return 0;
	}
	if (strcmp(key, "clock") == 0) {
		if (strcmp(value, "realtime") == 0)
			d->virtual_clock = CLOCK_REALTIME_;
		else if (strcmp(value, "virtual") == 0)
			d->virtual_clock = CLOCK_VIRTUAL_;
		else if (strcmp(value, "slots") == 0)
			d->virtual_clock = CLOCK_SLOTS_;
		else
			return parse_error(ctx, "clock must be realtime, virtual or slots, not", value);
		return 0;
	}
	spec = find_key(key);
	if (spec == NULL || !(spec->where & IN_FILE))
		return parse_error(ctx, "unknown key", key);
	if (!parse_number(value, &v) || !value_ok(spec->check, v))
		return parse_error(ctx, "bad value for", key);
	*param_ptr(d, spec) = v;
	return 0;
}

static int parse_device(comedi_t *d, char *text, struct parse_ctx *ctx)
{
	char *line = text;

	for (ctx->line = 1; line != NULL; ctx->line++) {
		char *next = strchr(line, '\n'), *hash, *eq, *key;
		int err;

		if (next != NULL)
			*next++ = '\0';
		if ((hash = strchr(line, '#')) != NULL)
			*hash = '\0';
		key = trim(line);
		if (*key != '\0') {
			if ((eq = strchr(key, '=')) == NULL)
				return parse_error(ctx, "expected key = value, got", key);
			*eq = '\0';
			err = parse_setting(d, ctx, trim(key), trim(eq + 1));
			if (err)
				return err;
		}
		line = next;
	}
	return 0;
}

static const struct board *find_board(const char *name)
{
	for (size_t i = 0; i < sizeof(BOARDS) / sizeof(BOARDS[0]); i++)
		if (strcmp(BOARDS[i].name, name) == 0)
			return &BOARDS[i];
	return NULL;
}

/* Checks that need several keys or the board; 0 or an errno. */
static int check_device(const comedi_t *d, const struct parse_ctx *ctx)
{
	const struct params *p = &d->p;

	if (d->board == NULL) {
		/* like a /dev/comediN with no driver attached: the kernel answers ENODEV */
		fprintf(stderr, "comedi_emu: %s: no known board ('%s')\n", ctx->path, ctx->board);
		return ENODEV;
	}
	if (p->ai_channel >= d->board->ai_chans || p->ao_channel >= N_AO_CHANS ||
	    p->amp_input_min_v > p->amp_input_max_v || p->laser_v_min == p->laser_v_max) {
		fprintf(stderr, "comedi_emu: %s: inconsistent channels or limits\n", ctx->path);
		return EINVAL;
	}
	if (p->busy != 0)
		return EBUSY;
	if (p->deny != 0)
		return EACCES;
	return 0;
}

static void add_subdev(comedi_t *d, int type, unsigned int flags, unsigned int n_chan,
		       lsampl_t maxdata, const struct krange_table *table)
{
	struct subdev *s = &d->sub[d->n_subdevs++];

	s->type = type;
	s->flags = flags;
	s->n_chan = n_chan;
	s->maxdata = maxdata;
	s->n_ranges = table->length;
	/* the same arithmetic as libcomedi's range fill: int millionths times 1e-6 */
	for (unsigned int i = 0; i < table->length; i++) {
		s->ranges[i].min = table->r[i].min_u * 1e-6;
		s->ranges[i].max = table->r[i].max_u * 1e-6;
		s->ranges[i].unit = table->r[i].flags;
	}
}

/* The driver offers commands only with an IRQ; this emulator only on the realtime clock
 * (the command's time base is CLOCK_MONOTONIC; see the header). 0 or an errno. */
static int attach_async(comedi_t *d)
{
	struct async *a = &d->as;

	a->buf_fd = -1;
	a->buf = MAP_FAILED;
	a->enabled = d->p.irq != 0 && d->virtual_clock == CLOCK_REALTIME_;
	if (!a->enabled)
		return 0;
	a->size = DEFAULT_BUF_BYTES;
	a->max_size = DEFAULT_BUF_MAX_BYTES;
	a->buf_fd = memfd_create("comedi_emu-buffer", MFD_CLOEXEC);
	if (a->buf_fd < 0 || ftruncate(a->buf_fd, a->size) != 0)
		return errno;
	a->buf = mmap(NULL, a->size, PROT_READ | PROT_WRITE, MAP_SHARED, a->buf_fd, 0);
	return a->buf == MAP_FAILED ? errno : 0;
}

static void detach_async(comedi_t *d)
{
	struct async *a = &d->as;

	if (a->buf != MAP_FAILED)
		munmap(a->buf, a->size);
	if (a->buf_fd >= 0)
		close(a->buf_fd);
}

static void attach_board(comedi_t *d)
{
	const struct board *b = d->board;
	unsigned int ai_flags = b->ai_flags | (d->as.enabled ? SDF_CMD_READ : 0);

	add_subdev(d, COMEDI_SUBD_AI, ai_flags, b->ai_chans, b->ai_maxdata, b->ai_ranges);
	d->ao_subdev = -1;
	if (b->ao_maxdata != 0) {
		d->ao_subdev = (int)d->n_subdevs;
		add_subdev(d, COMEDI_SUBD_AO, SDF_WRITABLE | SDF_GROUND, N_AO_CHANS, b->ao_maxdata,
			   b->ao_ranges);
	}
	if (b->has_dio) {
		add_subdev(d, COMEDI_SUBD_DI, SDF_READABLE, N_DIO_CHANS, 1, &RANGE_DIGITAL);
		add_subdev(d, COMEDI_SUBD_DO, SDF_WRITABLE, N_DIO_CHANS, 1, &RANGE_DIGITAL);
		add_subdev(d, COMEDI_SUBD_COUNTER, SDF_READABLE | SDF_WRITABLE, 3, 0xffff,
			   &RANGE_UNKNOWN);
	}
	/* the driver resets the DACs to raw 0 on range 0 (0-5 V): 0 V on every board */
	clock_gettime(CLOCK_MONOTONIC, &d->last_call);
	d->slot_anchor = d->last_call;
	d->rng = (uint64_t)d->p.seed;
	d->magic = EMU_MAGIC;
}

comedi_t *comedi_open(const char *fn)
{
	struct parse_ctx ctx = { fn, 0, "" };
	comedi_t *d;
	char *text = read_device_file(fn);
	int err;

	if (text == NULL) {
		fail(errno);
		return NULL;
	}
	d = calloc(1, sizeof(*d));
	if (d == NULL) {
		free(text);
		fail(ENOMEM);
		return NULL;
	}
	d->as.buf_fd = -1; /* nothing for detach_async to release yet */
	d->as.buf = MAP_FAILED;
	default_params(&d->p);
	err = parse_device(d, text, &ctx);
	free(text);
	if (!err) {
		d->board = find_board(ctx.board);
		err = check_device(d, &ctx);
	}
	if (!err)
		err = attach_async(d);
	if (err || pthread_mutex_init(&d->lock, NULL) != 0) {
		detach_async(d);
		free(d);
		fail(err ? err : ENOMEM);
		return NULL;
	}
	attach_board(d);
	d->lock_fd = -1;
	snprintf(d->path, sizeof(d->path), "%s", fn);
	return d;
}

int comedi_close(comedi_t *it)
{
	if (!valid_dev(it))
		return -1;
	it->magic = 0;
	if (it->lock_fd >= 0)
		close(it->lock_fd); /* releases every lock this handle holds */
	detach_async(it);
	pthread_mutex_destroy(&it->lock);
	free(it);
	return 0;
}

/* ---- errors and global behaviour ---- */

int comedi_errno(void)
{
	return emu_errno;
}

const char *comedi_strerror(int errnum)
{
	unsigned int idx = (unsigned int)(errnum - COMEDI_NOERROR);

	if (errnum >= COMEDI_NOERROR && idx < sizeof(LIB_ERRORS) / sizeof(LIB_ERRORS[0]))
		return LIB_ERRORS[idx];
	return strerror(errnum);
}

void comedi_perror(const char *s)
{
	fprintf(stderr, "%s: %s\n", s ? s : "comedilib", comedi_strerror(emu_errno));
}

enum comedi_oor_behavior comedi_set_global_oor_behavior(enum comedi_oor_behavior behavior)
{
	enum comedi_oor_behavior old = oor_behavior;

	oor_behavior = behavior;
	return old;
}

/* ---- queries (the tables never change after open: no lock) ---- */

int comedi_get_n_subdevices(comedi_t *it)
{
	return valid_dev(it) ? (int)it->n_subdevs : -1;
}

const char *comedi_get_board_name(comedi_t *it)
{
	return valid_dev(it) ? it->board->name : NULL;
}

const char *comedi_get_driver_name(comedi_t *it)
{
	return valid_dev(it) ? it->board->driver : NULL;
}

int comedi_get_subdevice_type(comedi_t *it, unsigned int subdevice)
{
	return valid_subd(it, subdevice) ? it->sub[subdevice].type : -1;
}

int comedi_find_subdevice_by_type(comedi_t *it, int type, unsigned int subd)
{
	if (!valid_subd(it, subd))
		return -1;
	for (; subd < it->n_subdevs; subd++)
		if (it->sub[subd].type == type)
			return (int)subd;
	return -1;
}

int comedi_get_subdevice_flags(comedi_t *it, unsigned int subdevice)
{
	unsigned int flags;

	if (!valid_subd(it, subdevice))
		return -1;
	flags = it->sub[subdevice].flags;
	if (subdevice != 0 || !it->as.enabled)
		return (int)flags;
	/* libcomedi asks the kernel (COMEDI_SUBDINFO) each time: the run state is live */
	pthread_mutex_lock(&it->lock);
	catch_up(it);
	flags |= SDF_CMD; /* the core adds it for a subdevice with do_cmd */
	if (it->as.busy)
		flags |= SDF_BUSY | SDF_BUSY_OWNER;
	if (it->as.running)
		flags |= SDF_RUNNING;
	pthread_mutex_unlock(&it->lock);
	return (int)flags;
}

int comedi_get_n_channels(comedi_t *it, unsigned int subdevice)
{
	return valid_subd(it, subdevice) ? (int)it->sub[subdevice].n_chan : -1;
}

lsampl_t comedi_get_maxdata(comedi_t *it, unsigned int subdevice, unsigned int chan)
{
	return valid_chan(it, subdevice, chan) ? it->sub[subdevice].maxdata : 0;
}

int comedi_get_n_ranges(comedi_t *it, unsigned int subdevice, unsigned int chan)
{
	return valid_chan(it, subdevice, chan) ? (int)it->sub[subdevice].n_ranges : -1;
}

comedi_range *comedi_get_range(comedi_t *it, unsigned int subdevice, unsigned int chan,
			       unsigned int range)
{
	/* like libcomedi: a range index past the table gives NULL without an errno */
	if (!valid_chan(it, subdevice, chan) || range >= it->sub[subdevice].n_ranges)
		return NULL;
	return &it->sub[subdevice].ranges[range];
}

/* The narrowest range of this unit that holds [min, max]; the first of equals wins. */
int comedi_find_range(comedi_t *it, unsigned int subd, unsigned int chan, unsigned int unit,
		      double min, double max)
{
	const comedi_range *best_r = NULL;
	int best = -1;

	if (!valid_chan(it, subd, chan))
		return -1;
	for (unsigned int i = 0; i < it->sub[subd].n_ranges; i++) {
		const comedi_range *r = &it->sub[subd].ranges[i];
		if (r->unit != unit || !(r->min <= min && r->max >= max))
			continue;
		if (best < 0 || r->max - r->min < best_r->max - best_r->min) {
			best = (int)i;
			best_r = r;
		}
	}
	return best;
}

/* ---- conversions: libcomedi's arithmetic, operation for operation ---- */

/* raw -> physical, linear over the range, with no clamping (like comedi_to_phys) */
static double linear(lsampl_t data, const comedi_range *rng, lsampl_t maxdata)
{
	double x = data;

	x /= maxdata;
	x *= rng->max - rng->min;
	x += rng->min;
	return x;
}

/* physical -> the nearest code in 0..maxdata; NaN gives 0, as x86-64 libcomedi does */
static lsampl_t nearest_code(double value, const comedi_range *rng, lsampl_t maxdata)
{
	double s = (value - rng->min) / (rng->max - rng->min) * maxdata;

	if (!(s >= 0))
		return 0;
	if (s > maxdata)
		return maxdata;
	return (lsampl_t)floor(s + 0.5);
}

double comedi_to_phys(lsampl_t data, comedi_range *rng, lsampl_t maxdata)
{
	if (rng == NULL || maxdata == 0)
		return NAN;
	/* libcomedi 0.11 (Debian's build) treats anything >= maxdata as out of range */
	if (oor_behavior == COMEDI_OOR_NAN && (data == 0 || data >= maxdata))
		return NAN;
	return linear(data, rng, maxdata);
}

lsampl_t comedi_from_phys(double data, comedi_range *rng, lsampl_t maxdata)
{
	if (rng == NULL || maxdata == 0)
		return 0;
	return nearest_code(data, rng, maxdata);
}

/* ---- the rig: DAC -> amplifier -> beam -> laser box -> ADC ---- */

static double clamp(double v, double lo, double hi)
{
	return v < lo ? lo : (v > hi ? hi : v);
}

static double dac_volts(const comedi_t *d, unsigned int chan)
{
	const struct subdev *s;
	const comedi_range *r;

	if (d->ao_subdev < 0)
		return 0.0; /* the 1713 has no AO: the amplifier's input sees 0 V */
	s = &d->sub[d->ao_subdev];
	r = &s->ranges[d->ao_range[chan]];
	/* ideal DAC on comedi's convention (code maxdata = range max), so that a value set
	 * with comedi_from_phys comes out within half a code */
	if (r->unit & RF_EXTERNAL)
		return linear(d->ao_raw[chan], r, s->maxdata) * d->p.ao_ext_ref_v;
	return linear(d->ao_raw[chan], r, s->maxdata);
}

static double ao_volts(const comedi_t *d)
{
	return dac_volts(d, (unsigned int)d->p.ao_channel);
}

static double amp_volts(const comedi_t *d)
{
	const struct params *p = &d->p;
	double in = clamp(ao_volts(d) - p->amp_bias_v, p->amp_input_min_v, p->amp_input_max_v);

	return clamp(p->amp_gain * in, -p->amp_limit_v, p->amp_limit_v);
}

static double laser_volts(const comedi_t *d)
{
	const struct params *p = &d->p;
	double dist = clamp(p->laser_zero_m + p->laser_sign * d->x_m, 0.0, p->laser_range_m);

	return p->laser_v_min + dist / p->laser_range_m * (p->laser_v_max - p->laser_v_min);
}

static double beam_accel(const struct params *p, double x, double v, double volts)
{
	double x2 = x * x;

	return -(p->plant_mu + p->plant_mu1 * x2) * v -
	       x * (p->plant_wn2 + x2 * (p->plant_k1 + p->plant_k2 * x2)) + p->plant_b * volts;
}

/* classical RK4, the same stages as rtctl.kernels.plant.rk4_step */
static void rk4_step(comedi_t *d, double h, double volts)
{
	const struct params *p = &d->p;
	double x = d->x_m, v = d->v_m_s;
	double a1 = beam_accel(p, x, v, volts);
	double x2 = x + 0.5 * h * v, v2 = v + 0.5 * h * a1;
	double a2 = beam_accel(p, x2, v2, volts);
	double x3 = x + 0.5 * h * v2, v3 = v + 0.5 * h * a2;
	double a3 = beam_accel(p, x3, v3, volts);
	double x4 = x + h * v3, v4 = v + h * a3;
	double a4 = beam_accel(p, x4, v4, volts);

	d->x_m = x + h / 6.0 * (v + 2.0 * v2 + 2.0 * v3 + v4);
	d->v_m_s = v + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4);
}

static void beam_advance(comedi_t *d, double dt)
{
	double volts = amp_volts(d), h;
	unsigned long steps;

	if (!(dt > 0))
		return;
	dt = fmin(dt, MAX_STEP_S);
	steps = (unsigned long)fmin(ceil(dt / d->p.substep_s), MAX_SUBSTEPS);
	h = dt / (double)steps;
	for (unsigned long i = 0; i < steps; i++)
		rk4_step(d, h, volts);
	d->time_s += dt;
}

static double seconds_between(const struct timespec *a, const struct timespec *b)
{
	return (double)(b->tv_sec - a->tv_sec) + (double)(b->tv_nsec - a->tv_nsec) * 1e-9;
}

static void timespec_add(struct timespec *t, double seconds)
{
	long long ns = (long long)t->tv_sec * 1000000000LL + t->tv_nsec + llround(seconds * 1e9);

	t->tv_sec = (time_t)(ns / 1000000000LL);
	t->tv_nsec = (long)(ns % 1000000000LL);
}

static void slot_advance(comedi_t *d, const struct timespec *now)
{
	double period = d->p.virtual_dt_s;
	double gap = seconds_between(&d->last_call, now);
	long n;

	if (gap > SLOT_REANCHOR_S) {
		beam_advance(d, floor(gap / period + 0.5) * period);
		d->slot_anchor = *now;
		d->slot = 0;
	} else {
		double since = seconds_between(&d->slot_anchor, now);
		/* A tick runs at its edge plus a latency >= 0, so a call belongs to the last
		 * edge before it. Only a call just ahead of an edge (within SLOT_EARLY) is
		 * taken as that edge, and moves the anchor back: the first call, which set the
		 * anchor, may itself have been late. Rounding to the nearest edge instead
		 * took every call more than half a period late for an early one, and each
		 * such call moved the anchor back: the beam's time ran 2 % fast on a VM. */
		n = (long)floor(since / period + SLOT_EARLY);
		if (n > d->slot) {
			beam_advance(d, (double)(n - d->slot) * period);
			d->slot = n;
		}
		if (since < (double)n * period)
			timespec_add(&d->slot_anchor, since - (double)n * period);
	}
	d->last_call = *now;
}

static int64_t ts_ns(const struct timespec *t)
{
	return (int64_t)t->tv_sec * 1000000000LL + t->tv_nsec;
}

static int64_t now_ns(void)
{
	struct timespec now;

	clock_gettime(CLOCK_MONOTONIC, &now);
	return ts_ns(&now);
}

/* realtime: the beam to CLOCK_MONOTONIC time t (ns), its input held */
static void beam_to(comedi_t *d, int64_t t)
{
	int64_t last = ts_ns(&d->last_call);

	if (t <= last)
		return;
	beam_advance(d, (double)(t - last) * 1e-9);
	d->last_call.tv_sec = (time_t)(t / 1000000000LL);
	d->last_call.tv_nsec = (long)(t % 1000000000LL);
}

static void async_advance(comedi_t *d, int64_t now);

static void clock_advance(comedi_t *d)
{
	struct timespec now;

	if (d->virtual_clock == CLOCK_VIRTUAL_) {
		beam_advance(d, d->p.virtual_dt_s);
		return;
	}
	clock_gettime(CLOCK_MONOTONIC, &now);
	if (d->virtual_clock == CLOCK_SLOTS_) {
		slot_advance(d, &now);
		return;
	}
	if (d->as.busy) { /* the pacer's conversions, each at its own instant, then now */
		async_advance(d, ts_ns(&now));
		return;
	}
	beam_advance(d, seconds_between(&d->last_call, &now));
	d->last_call = now;
}

/* What a call that is not an instruction does first: a running command's scans come
 * due (realtime only; without a command these calls leave the beam alone, as before). */
static void catch_up(comedi_t *d)
{
	if (d->as.busy)
		async_advance(d, now_ns());
}

static void busy_wait(double seconds)
{
	struct timespec start, now;

	clock_gettime(CLOCK_MONOTONIC, &start);
	do
		clock_gettime(CLOCK_MONOTONIC, &now);
	while (seconds_between(&start, &now) < seconds);
}

/* splitmix64: small, seedable, good enough for measurement noise */
static uint64_t next_random(uint64_t *state)
{
	uint64_t z = (*state += 0x9e3779b97f4a7c15ull);

	z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
	z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
	return z ^ (z >> 31);
}

/* a standard normal deviate (Box-Muller, both halves used) */
static double gaussian(comedi_t *d)
{
	double u1, u2, r;

	if (d->has_spare) {
		d->has_spare = 0;
		return d->spare_normal;
	}
	u1 = 1.0 - (double)(next_random(&d->rng) >> 11) * 0x1.0p-53; /* (0, 1] */
	u2 = (double)(next_random(&d->rng) >> 11) * 0x1.0p-53;
	r = sqrt(-2.0 * log(u1));
	d->spare_normal = r * sin(2.0 * M_PI * u2);
	d->has_spare = 1;
	return r * cos(2.0 * M_PI * u2);
}

/* One conversion: the input clipped to the range, plus noise, quantised to a code. */
static lsampl_t ai_convert(comedi_t *d, unsigned int chan, unsigned int range)
{
	const struct subdev *s = &d->sub[0];
	const comedi_range *r = &s->ranges[range];
	double volts = chan == (unsigned int)d->p.ai_channel ? laser_volts(d) : 0.0;

	d->ai_reads++;
	if (d->p.ai_overrange != 0)
		return s->maxdata;
	if (d->p.ai_stuck != 0)
		return d->ai_last[chan];
	volts = clamp(volts, r->min, r->max);
	if (d->p.noise_v_rms > 0)
		volts += d->p.noise_v_rms * gaussian(d);
	d->ai_last[chan] = nearest_code(volts, r, s->maxdata);
	return d->ai_last[chan];
}

/* ---- instructions: the kernel's parse_insn, one subdevice type at a time ---- */

static int exec_read(comedi_t *d, const struct subdev *s, const comedi_insn *insn)
{
	unsigned int chan = CR_CHAN(insn->chanspec), range = CR_RANGE(insn->chanspec);

	if (s->type == COMEDI_SUBD_COUNTER && chan != 0)
		return -EBUSY; /* counters 1 and 2 pace the AI */
	for (unsigned int i = 0; i < insn->n; i++) {
		switch (s->type) {
		case COMEDI_SUBD_AI:
			insn->data[i] = ai_convert(d, chan, range);
			break;
		case COMEDI_SUBD_AO: /* the driver's readback of the last value written */
			insn->data[i] = d->ao_raw[chan];
			break;
		case COMEDI_SUBD_DO:
			insn->data[i] = (d->do_bits >> chan) & 1u;
			break;
		default: /* DI lines and the idle counter read 0 */
			insn->data[i] = 0;
		}
	}
	return (int)insn->n;
}

static int exec_write(comedi_t *d, const struct subdev *s, const comedi_insn *insn)
{
	unsigned int chan = CR_CHAN(insn->chanspec);

	for (unsigned int i = 0; i < insn->n; i++)
		if (insn->data[i] > s->maxdata)
			return -EINVAL;
	switch (s->type) {
	case COMEDI_SUBD_AO:
		/* the driver sets the channel's range before it writes, even for n = 0 */
		d->ao_range[chan] = CR_RANGE(insn->chanspec);
		for (unsigned int i = 0; i < insn->n; i++, d->ao_writes++)
			d->ao_raw[chan] = insn->data[i];
		break;
	case COMEDI_SUBD_DO:
		for (unsigned int i = 0; i < insn->n; i++)
			d->do_bits = insn->data[i] ? d->do_bits | (1u << chan) :
						     d->do_bits & ~(1u << chan);
		break;
	case COMEDI_SUBD_COUNTER:
		if (chan != 0)
			return -EBUSY;
		break; /* loads counter 0; nothing counts here */
	default:
		return -EINVAL; /* AI and DI have no write */
	}
	return (int)insn->n;
}

static int exec_bits(comedi_t *d, const struct subdev *s, const comedi_insn *insn)
{
	/* the kernel shifts mask and bits by the base channel for subdevices <= 32 lines */
	unsigned int shift = CR_CHAN(insn->chanspec), state;

	if (insn->n != 2)
		return -EINVAL;
	if (s->type == COMEDI_SUBD_DO) {
		unsigned int mask = (insn->data[0] << shift) & 0xffffu;
		d->do_bits = (d->do_bits & ~mask) | ((insn->data[1] << shift) & mask);
		state = d->do_bits;
	} else if (s->type == COMEDI_SUBD_DI) {
		state = 0;
	} else {
		return -EINVAL;
	}
	insn->data[1] = state >> shift;
	return 2;
}

static void time_of_day(const comedi_t *d, lsampl_t *data)
{
	struct timespec now;

	/* virtual clock: the emulated time, so that traces are reproducible */
	if (d->virtual_clock == CLOCK_VIRTUAL_) {
		data[0] = (lsampl_t)floor(d->time_s);
		data[1] = (lsampl_t)((d->time_s - floor(d->time_s)) * 1e6);
		return;
	}
	clock_gettime(CLOCK_REALTIME, &now);
	data[0] = (lsampl_t)now.tv_sec;
	data[1] = (lsampl_t)(now.tv_nsec / 1000);
}

static int exec_special(comedi_t *d, const comedi_insn *insn)
{
	switch (insn->insn) {
	case INSN_GTOD:
		if (insn->n != 2)
			return -EINVAL;
		time_of_day(d, insn->data);
		return 2;
	case INSN_WAIT:
		if (insn->n != 1 || insn->data[0] >= MAX_WAIT_NS)
			return -EINVAL;
		if (d->virtual_clock != CLOCK_VIRTUAL_) /* virtual time moves per call only */
			busy_wait(insn->data[0] * 1e-9);
		return 1;
	default:
		return -EINVAL;
	}
}

/* One instruction: its return value (>= 0) or a negative errno, as parse_insn. */
static int exec_insn(comedi_t *d, const comedi_insn *insn)
{
	const struct subdev *s;

	if (insn->n > 0 && insn->data == NULL)
		return -EFAULT;
	if (insn->insn & INSN_MASK_SPECIAL)
		return exec_special(d, insn);
	if (insn->subdev >= d->n_subdevs)
		return -EINVAL;
	s = &d->sub[insn->subdev];
	if (CR_CHAN(insn->chanspec) >= s->n_chan || CR_RANGE(insn->chanspec) >= s->n_ranges)
		return -EINVAL;
	if (insn->subdev == 0 && d->as.busy)
		return -EBUSY; /* parse_insn: a command holds the AI */
	switch (insn->insn) {
	case INSN_READ:
		return exec_read(d, s, insn);
	case INSN_WRITE:
		return exec_write(d, s, insn);
	case INSN_BITS:
		return exec_bits(d, s, insn);
	default:
		return -EINVAL; /* INSN_CONFIG is not emulated */
	}
}

/* One "ioctl": the beam catches up with the time since the previous call (its input
 * held), then the instructions run in order; the first failure stops the list and
 * fails the whole call, as the kernel does (earlier instructions keep their effect). */
static int run_locked(comedi_t *d, comedi_insn *insns, unsigned int n_insns, int *last)
{
	if (d->p.delay_us > 0)
		busy_wait(d->p.delay_us * 1e-6);
	clock_advance(d);
	d->calls++;
	if (d->p.fail_insnlists >= 1) {
		d->p.fail_insnlists -= 1;
		return fail(EIO);
	}
	for (unsigned int i = 0; i < n_insns; i++) {
		int ret = exec_insn(d, &insns[i]);
		if (ret < 0)
			return fail(-ret);
		*last = ret;
	}
	return (int)n_insns;
}

static int transact(comedi_t *d, comedi_insn *insns, unsigned int n_insns, int *last)
{
	int ret;

	if (!valid_dev(d))
		return -1;
	if (n_insns > MAX_INSNS)
		return fail(EINVAL);
	if (n_insns > 0 && insns == NULL)
		return fail(EFAULT);
	for (unsigned int i = 0; i < n_insns; i++) /* checked before anything runs */
		if (insns[i].n > MAX_SAMPLES)
			return fail(EINVAL);
	pthread_mutex_lock(&d->lock);
	ret = run_locked(d, insns, n_insns, last);
	pthread_mutex_unlock(&d->lock);
	return ret;
}

int comedi_do_insnlist(comedi_t *it, comedi_insnlist *il)
{
	int last = 0;

	if (valid_dev(it) && il == NULL)
		return fail(EFAULT);
	return transact(it, il ? il->insns : NULL, il ? il->n_insns : 0, &last);
}

int comedi_do_insn(comedi_t *it, comedi_insn *insn)
{
	int last = 0;

	if (valid_dev(it) && insn == NULL)
		return fail(EFAULT);
	return transact(it, insn, 1, &last) < 0 ? -1 : last;
}

int comedi_data_read(comedi_t *it, unsigned int subd, unsigned int chan, unsigned int range,
		     unsigned int aref, lsampl_t *data)
{
	comedi_insn insn = { .insn = INSN_READ, .n = 1, .data = data, .subdev = subd,
			     .chanspec = CR_PACK(chan, range, aref) };

	/* libcomedi checks only the subdevice here; the kernel checks the rest */
	if (!valid_subd(it, subd))
		return -1;
	return comedi_do_insn(it, &insn);
}

int comedi_data_write(comedi_t *it, unsigned int subd, unsigned int chan, unsigned int range,
		      unsigned int aref, lsampl_t data)
{
	comedi_insn insn = { .insn = INSN_WRITE, .n = 1, .data = &data, .subdev = subd,
			     .chanspec = CR_PACK(chan, range, aref) };

	/* libcomedi checks subdevice and channel itself (EINVAL_SUBD, EINVAL_CHAN) */
	if (!valid_chan(it, subd, chan))
		return -1;
	return comedi_do_insn(it, &insn);
}

/* ---- commands: hardware-timed analog input (adv_pci1710's cmd interface) ----
 * The pacer converts sample j of the command at base_ns + j * conv_ns on CLOCK_MONOTONIC
 * (base_ns: one pacer period after comedi_command, plus every pacer stall). Scans are
 * produced lazily: each call on the device first integrates the beam to each due
 * conversion's instant with the AO held, converts there, and hands the sample to the
 * FIFO and (when the "IRQ" is not stalled) to the buffer; then it integrates to now. */

static unsigned int buf_free_bytes(const struct async *a)
{
	return a->size - (a->write_count - a->read_count);
}

static unsigned int buf_unread_bytes(const struct async *a)
{
	return a->write_count - a->read_count;
}

/* comedi_buf_reset */
static void buf_reset(struct async *a)
{
	a->write_count = a->read_count = a->write_ptr = a->read_ptr = 0;
	a->fifo_head = a->fifo_count = 0;
	a->scans_done = 0;
	a->cur_chan = 0;
}

/* the command ends (COMEDI_CB_EOA or an error event): the pacer stops, the subdevice
 * stays busy until its buffer is drained (bufinfo) or the command is cancelled */
static void cmd_end(struct async *a, int error)
{
	a->running = 0;
	a->pacing = 0;
	a->error |= error;
}

/* do_become_nonbusy */
static void become_nonbusy(struct async *a)
{
	cmd_end(a, 0);
	buf_reset(a);
	a->busy = 0;
	a->error = 0;
}

/* comedi_buf_write_samples for one sample: no room is a buffer overrun */
static int buf_write_sample(struct async *a, sampl_t value)
{
	if (buf_free_bytes(a) < sizeof(sampl_t)) {
		cmd_end(a, 1); /* COMEDI_CB_OVERFLOW */
		return 0;
	}
	memcpy(a->buf + a->write_ptr, &value, sizeof(value));
	a->write_ptr = (a->write_ptr + (unsigned int)sizeof(value)) % a->size;
	a->write_count += (unsigned int)sizeof(value);
	if (++a->cur_chan >= a->cmd.chanlist_len) {
		a->cur_chan = 0;
		a->scans_done++;
		if (a->cmd.stop_src == TRIG_COUNT && a->scans_done >= a->cmd.stop_arg)
			cmd_end(a, 0); /* COMEDI_CB_EOA */
	}
	return 1;
}

/* The interrupt handler (pci1710_handle_every_sample / _fifo): a full FIFO is fatal;
 * with CMDF_WAKE_EOS every sample interrupts and the handler empties the FIFO, without
 * it the card interrupts at half full and the handler moves half a FIFO. */
static void irq_handler(comedi_t *d)
{
	struct async *a = &d->as;
	unsigned int half = d->board->fifo_samples / 2, n;

	if (a->fifo_count >= d->board->fifo_samples) {
		cmd_end(a, 1); /* "A/D FIFO Full status (Fatal Error!)": COMEDI_CB_ERROR */
		return;
	}
	if (a->cmd.flags & CMDF_WAKE_EOS)
		n = a->fifo_count;
	else
		n = a->fifo_count >= half ? a->fifo_count / half * half : 0;
	for (; n > 0 && a->running; n--) {
		sampl_t v = a->fifo[a->fifo_head];

		a->fifo_head = (a->fifo_head + 1) % MAX_FIFO;
		a->fifo_count--;
		if (!buf_write_sample(a, v))
			return;
	}
}

static void async_advance(comedi_t *d, int64_t now)
{
	struct async *a = &d->as;

	while (a->running && a->pacing &&
	       (a->stop_conversions == 0 || a->conversions < a->stop_conversions)) {
		int64_t t = a->base_ns + (int64_t)a->conversions * a->conv_ns;
		unsigned int spec = a->chanlist[a->conversions % a->cmd.chanlist_len];

		if (t > now)
			break;
		beam_to(d, t);
		a->conversions++;
		if (a->fifo_count < d->board->fifo_samples) { /* else the card drops it */
			unsigned int tail = (a->fifo_head + a->fifo_count) % MAX_FIFO;
			a->fifo[tail] = (sampl_t)ai_convert(d, CR_CHAN(spec), CR_RANGE(spec));
			a->fifo_count++;
		}
		if (t >= a->irq_stall_until_ns)
			irq_handler(d);
	}
	/* an interrupt held back by a stall that has ended fires now */
	if (a->running && a->fifo_count > 0 && now >= a->irq_stall_until_ns &&
	    (a->cmd.flags & CMDF_WAKE_EOS || a->fifo_count >= d->board->fifo_samples / 2))
		irq_handler(d);
	beam_to(d, now);
}

/* comedi_8254_cascade_ns_to_timer: two cascaded 16-bit divisors of the 10 MHz clock,
 * the nearest product per the flags (the same search, so the same answers, including
 * its early exit when the previous test's divisors already give nanosec exactly) */
static void cascade_ns_to_timer(struct async *a, unsigned int *nanosec, unsigned int flags)
{
	unsigned int d1 = a->next_div1 ? a->next_div1 : I8254_MAX_COUNT;
	unsigned int d2 = a->next_div2 ? a->next_div2 : I8254_MAX_COUNT;
	unsigned int div = d1 * d2, start, ns, ns_low, ns_high;
	unsigned int ns_lub = 0xffffffffu, ns_glb = 0;
	unsigned int d1_lub = 0, d1_glb = 0, d2_lub = 0, d2_glb = 0;

	if (div * OSC_BASE_NS == *nanosec && d1 > 1 && d1 <= I8254_MAX_COUNT && d2 > 1 &&
	    d2 <= I8254_MAX_COUNT && div > d1 && div > d2 && div * OSC_BASE_NS > div &&
	    div * OSC_BASE_NS > OSC_BASE_NS)
		return;
	div = *nanosec / OSC_BASE_NS;
	start = div / I8254_MAX_COUNT;
	if (start < 2)
		start = 2;
	for (d1 = start; d1 <= div / d1 + 1 && d1 <= I8254_MAX_COUNT; d1++) {
		for (d2 = div / d1; d1 * d2 <= div + d1 + 1 && d2 <= I8254_MAX_COUNT; d2++) {
			ns = OSC_BASE_NS * d1 * d2;
			if (ns <= *nanosec && ns > ns_glb) {
				ns_glb = ns;
				d1_glb = d1;
				d2_glb = d2;
			}
			if (ns >= *nanosec && ns < ns_lub) {
				ns_lub = ns;
				d1_lub = d1;
				d2_lub = d2;
			}
		}
	}
	switch (flags & CMDF_ROUND_MASK) {
	case CMDF_ROUND_UP:
		d1 = d1_lub;
		d2 = d2_lub;
		break;
	case CMDF_ROUND_DOWN:
		d1 = d1_glb;
		d2 = d2_glb;
		break;
	default: /* CMDF_ROUND_NEAREST (and ROUND_UP_NEXT, which the 8254 code treats so) */
		ns_high = d1_lub * d2_lub * OSC_BASE_NS;
		ns_low = d1_glb * d2_glb * OSC_BASE_NS;
		if (ns_high - *nanosec < *nanosec - ns_low) {
			d1 = d1_lub;
			d2 = d2_lub;
		} else {
			d1 = d1_glb;
			d2 = d2_glb;
		}
	}
	*nanosec = d1 * d2 * OSC_BASE_NS;
	a->next_div1 = d1;
	a->next_div2 = d2;
}

/* comedi_check_trigger_src & co: correct in place, nonzero if it had to */
static int check_src(unsigned int *src, unsigned int allowed)
{
	unsigned int orig = *src;

	*src &= allowed;
	return *src == 0 || *src != orig;
}

static int check_unique(unsigned int src)
{
	return (src & (src - 1)) != 0;
}

static int check_arg_is(unsigned int *arg, unsigned int value)
{
	if (*arg == value)
		return 0;
	*arg = value;
	return 1;
}

static int check_arg_min(unsigned int *arg, unsigned int value)
{
	if (*arg >= value)
		return 0;
	*arg = value;
	return 1;
}

/* pci1710_ai_check_chanlist: a repeating run of consecutive channels (differential
 * pairs count two), the same range and reference per position; 0 when it is */
static int check_ai_chanlist(const comedi_t *d, const comedi_cmd *cmd)
{
	unsigned int n = d->sub[0].n_chan, chan0 = CR_CHAN(cmd->chanlist[0]);
	unsigned int last_aref = CR_AREF(cmd->chanlist[0]), next = (chan0 + 1) % n, seglen, i;

	if (cmd->chanlist_len == 1)
		return 0;
	for (i = 1; i < cmd->chanlist_len; i++) {
		unsigned int spec = cmd->chanlist[i];

		if (spec == cmd->chanlist[0])
			break; /* the segment repeats from here */
		if (CR_AREF(spec) == AREF_DIFF && (CR_CHAN(spec) & 1))
			return 1; /* "Odd channel cannot be differential input!" */
		if (last_aref == AREF_DIFF)
			next = (next + 1) % n;
		if (CR_CHAN(spec) != next)
			return 1; /* "channel list must be continuous!" */
		last_aref = CR_AREF(spec);
	}
	seglen = i;
	for (i = 0; i < cmd->chanlist_len; i++)
		if (cmd->chanlist[i] != cmd->chanlist[i % seglen])
			return 1;
	return 0;
}

/* pci1710_ai_cmdtest: 0, or the stage (1..5) that failed, with the cmd corrected */
static int ai_cmdtest(comedi_t *d, comedi_cmd *cmd)
{
	int err = 0;

	err |= check_src(&cmd->start_src, TRIG_NOW | TRIG_EXT);
	err |= check_src(&cmd->scan_begin_src, TRIG_FOLLOW);
	err |= check_src(&cmd->convert_src, TRIG_TIMER | TRIG_EXT);
	err |= check_src(&cmd->scan_end_src, TRIG_COUNT);
	err |= check_src(&cmd->stop_src, TRIG_COUNT | TRIG_NONE);
	if (err)
		return 1;
	err |= check_unique(cmd->start_src);
	err |= check_unique(cmd->convert_src);
	err |= check_unique(cmd->stop_src);
	if (err)
		return 2;
	err |= check_arg_is(&cmd->start_arg, 0);
	err |= check_arg_is(&cmd->scan_begin_arg, 0);
	if (cmd->convert_src == TRIG_TIMER)
		err |= check_arg_min(&cmd->convert_arg, d->board->ai_ns_min);
	else
		err |= check_arg_is(&cmd->convert_arg, 0);
	err |= check_arg_is(&cmd->scan_end_arg, cmd->chanlist_len);
	if (cmd->stop_src == TRIG_COUNT)
		err |= check_arg_min(&cmd->stop_arg, 1);
	else
		err |= check_arg_is(&cmd->stop_arg, 0);
	if (err)
		return 3;
	if (cmd->convert_src == TRIG_TIMER) {
		unsigned int arg = cmd->convert_arg;

		cascade_ns_to_timer(&d->as, &arg, cmd->flags);
		err |= check_arg_is(&cmd->convert_arg, arg);
	}
	if (err)
		return 4;
	if (cmd->chanlist != NULL && cmd->chanlist_len > 0 && check_ai_chanlist(d, cmd))
		return 5;
	return 0;
}

/* __comedi_get_user_cmd: 0 or a negative errno */
static int get_user_cmd(const comedi_t *d, comedi_cmd *cmd)
{
	if (cmd->subdev >= d->n_subdevs)
		return -ENODEV;
	if (cmd->subdev != 0 || !d->as.enabled)
		return -EIO; /* "subdevice %d does not support commands" */
	if (cmd->chanlist_len > d->sub[0].n_chan) /* len_chanlist */
		return -EINVAL;
	cmd->flags &= ~CMDF_WRITE; /* an SDF_CMD_READ-only subdevice */
	return 0;
}

/* comedi_check_chanlist */
static int check_chanlist(const comedi_t *d, const comedi_cmd *cmd)
{
	const struct subdev *s = &d->sub[0];

	for (unsigned int i = 0; i < cmd->chanlist_len; i++)
		if (CR_CHAN(cmd->chanlist[i]) >= s->n_chan ||
		    CR_RANGE(cmd->chanlist[i]) >= s->n_ranges)
			return -EINVAL;
	return 0;
}

int comedi_command_test(comedi_t *it, comedi_cmd *cmd)
{
	int ret;

	if (!valid_dev(it))
		return -1;
	if (cmd == NULL)
		return fail(EFAULT);
	pthread_mutex_lock(&it->lock);
	catch_up(it);
	ret = get_user_cmd(it, cmd);
	if (ret == 0 && cmd->chanlist != NULL)
		ret = check_chanlist(it, cmd);
	if (ret == 0)
		ret = ai_cmdtest(it, cmd);
	pthread_mutex_unlock(&it->lock);
	return ret < 0 ? fail(-ret) : ret;
}

static int command_locked(comedi_t *d, comedi_cmd *cmd)
{
	struct async *a = &d->as;
	comedi_cmd k;
	int ret = get_user_cmd(d, cmd);

	if (ret)
		return ret;
	if (a->busy)
		return -EBUSY;
	if (cmd->chanlist_len < 1)
		return -EINVAL;
	if (cmd->chanlist == NULL)
		return -EFAULT;
	k = *cmd;
	k.data = NULL;
	ret = check_chanlist(d, &k);
	if (ret)
		return ret;
	if (ai_cmdtest(d, &k) != 0 || (k.flags & CMDF_BOGUS)) {
		k.chanlist = cmd->chanlist; /* the test's corrections go back to the caller */
		*cmd = k;
		return -EAGAIN;
	}
	memcpy(a->chanlist, k.chanlist, k.chanlist_len * sizeof(*a->chanlist));
	a->cmd = k;
	a->cmd.chanlist = a->chanlist;
	buf_reset(a);
	a->busy = a->running = 1;
	a->error = 0;
	/* TRIG_EXT (start or convert): nothing drives the card's trigger input here, so
	 * the command runs and never converts */
	a->pacing = k.start_src == TRIG_NOW && k.convert_src == TRIG_TIMER;
	a->conv_ns = k.convert_arg;
	/* the 8254 (mode 2) pulses first one full period after it is loaded */
	a->t0_ns = a->base_ns = ts_ns(&d->last_call) + a->conv_ns;
	a->conversions = 0;
	a->stop_conversions =
		k.stop_src == TRIG_COUNT ? (uint64_t)k.stop_arg * k.chanlist_len : 0;
	a->irq_stall_until_ns = 0;
	return 0;
}

int comedi_command(comedi_t *it, comedi_cmd *cmd)
{
	int ret;

	if (!valid_dev(it))
		return -1;
	if (cmd == NULL)
		return fail(EFAULT);
	pthread_mutex_lock(&it->lock);
	if (it->as.enabled) {
		/* the beam to now, so that the command starts from now */
		int64_t now = now_ns();

		if (it->as.busy)
			async_advance(it, now);
		else
			beam_to(it, now);
	}
	ret = command_locked(it, cmd);
	pthread_mutex_unlock(&it->lock);
	return ret < 0 ? fail(-ret) : 0;
}

/* an AI with commands: 1; else 0 */
static int has_async(const comedi_t *d, unsigned int subd)
{
	return subd == 0 && d->as.enabled;
}

int comedi_cancel(comedi_t *it, unsigned int subdevice)
{
	if (!valid_dev(it))
		return -1;
	if (subdevice >= it->n_subdevs || !has_async(it, subdevice))
		return fail(EINVAL);
	pthread_mutex_lock(&it->lock);
	catch_up(it); /* the beam integrates up to the cancel */
	if (it->as.busy)
		become_nonbusy(&it->as); /* pci1710_ai_cancel: pacer off, FIFO cleared */
	pthread_mutex_unlock(&it->lock);
	return 0;
}

int comedi_poll(comedi_t *it, unsigned int subdevice)
{
	int busy;

	if (!valid_dev(it))
		return -1;
	if (subdevice >= it->n_subdevs)
		return fail(EINVAL);
	pthread_mutex_lock(&it->lock);
	catch_up(it);
	busy = subdevice == 0 && it->as.busy;
	pthread_mutex_unlock(&it->lock);
	/* adv_pci1710 has no poll method: the core answers EINVAL for a busy subdevice */
	return busy ? fail(EINVAL) : 0;
}

int comedi_fileno(comedi_t *it)
{
	/* the descriptor to mmap the AI's buffer through (the real one is the device's) */
	return valid_dev(it) ? it->as.buf_fd : -1;
}

int comedi_get_read_subdevice(comedi_t *it)
{
	return valid_dev(it) ? (it->as.enabled ? 0 : -1) : -1;
}

/* ---- the buffer: COMEDI_BUFINFO and COMEDI_BUFCONFIG ---- */

struct bufinfo {
	unsigned int bytes_read, write_count, write_ptr, read_count, read_ptr;
};

/* do_bufinfo_ioctl for a read command: 0 or a negative errno */
static int bufinfo_locked(comedi_t *d, unsigned int subd, struct bufinfo *bi)
{
	struct async *a = &d->as;
	int ret = 0;

	if (subd >= d->n_subdevs || !has_async(d, subd) || !a->busy)
		return -EINVAL;
	catch_up(d);
	if (bi->bytes_read) {
		unsigned int n = bi->bytes_read < buf_unread_bytes(a) ? bi->bytes_read :
									  buf_unread_bytes(a);
		a->read_count += n;
		a->read_ptr = (a->read_ptr + n) % a->size;
		bi->bytes_read = n;
	}
	bi->write_count = a->write_count;
	bi->write_ptr = a->write_ptr;
	bi->read_count = a->read_count;
	bi->read_ptr = a->read_ptr;
	/* drained, stopped, and (nothing marked now, or no error): the command is over */
	if (buf_unread_bytes(a) == 0 && !a->running && (bi->bytes_read == 0 || !a->error)) {
		if (a->error)
			ret = -EPIPE;
		become_nonbusy(a);
	}
	return ret;
}

static int bufinfo(comedi_t *it, unsigned int subd, struct bufinfo *bi)
{
	int ret;

	if (!valid_dev(it))
		return -1;
	pthread_mutex_lock(&it->lock);
	ret = bufinfo_locked(it, subd, bi);
	pthread_mutex_unlock(&it->lock);
	if (ret == 0)
		return 0;
	errno = -ret;
	return fail(-ret);
}

/* comedilib: an ended-in-error command reads as libcomedi's "Buffer overflow" */
static int bufinfo_overflow(comedi_t *it, unsigned int subd, struct bufinfo *bi)
{
	int ret = bufinfo(it, subd, bi);

	if (ret < 0 && emu_errno == EPIPE)
		emu_errno = EBUF_OVR;
	return ret;
}

int comedi_get_buffer_contents(comedi_t *it, unsigned int subdev)
{
	struct bufinfo bi = { 0 };

	if (bufinfo_overflow(it, subdev, &bi) < 0)
		return -1;
	return (int)(bi.write_count - bi.read_count);
}

int comedi_mark_buffer_read(comedi_t *it, unsigned int subdev, unsigned int bytes)
{
	struct bufinfo bi = { .bytes_read = bytes };

	if (bufinfo_overflow(it, subdev, &bi) < 0)
		return -1;
	return (int)bi.bytes_read; /* the kernel marks at most what is there */
}

int comedi_mark_buffer_written(comedi_t *it, unsigned int subdev, unsigned int bytes)
{
	struct bufinfo bi = { 0 };

	(void)bytes; /* a read command: the kernel ignores bytes_written */
	return bufinfo(it, subdev, &bi) < 0 ? -1 : 0;
}

int comedi_get_buffer_offset(comedi_t *it, unsigned int subdev)
{
	struct bufinfo bi = { 0 };

	return bufinfo(it, subdev, &bi) < 0 ? -1 : (int)bi.read_ptr;
}

int comedi_get_buffer_read_offset(comedi_t *it, unsigned int subdev)
{
	return comedi_get_buffer_offset(it, subdev);
}

int comedi_get_buffer_write_offset(comedi_t *it, unsigned int subdev)
{
	struct bufinfo bi = { 0 };

	return bufinfo(it, subdev, &bi) < 0 ? -1 : (int)bi.write_ptr;
}

int comedi_get_buffer_read_count(comedi_t *it, unsigned int subdev, unsigned int *read_count)
{
	struct bufinfo bi = { 0 };

	if (bufinfo(it, subdev, &bi) < 0)
		return -1;
	if (read_count != NULL)
		*read_count = bi.read_count;
	return 0;
}

int comedi_get_buffer_write_count(comedi_t *it, unsigned int subdev,
				  unsigned int *write_count)
{
	struct bufinfo bi = { 0 };

	if (bufinfo(it, subdev, &bi) < 0)
		return -1;
	if (write_count != NULL)
		*write_count = bi.write_count;
	return 0;
}

/* resize_async_buffer: page multiples, within max_size, not while busy */
static int resize_locked(comedi_t *d, unsigned int size)
{
	struct async *a = &d->as;
	unsigned int page = (unsigned int)sysconf(_SC_PAGESIZE);
	unsigned char *view;

	if (size > a->max_size)
		return -EPERM;
	if (a->busy)
		return -EBUSY;
	size = (size + page - 1) / page * page;
	if (size == a->size)
		return 0;
	if (ftruncate(a->buf_fd, size) != 0)
		return -errno;
	view = mmap(NULL, size, PROT_READ | PROT_WRITE, MAP_SHARED, a->buf_fd, 0);
	if (view == MAP_FAILED)
		return -errno;
	munmap(a->buf, a->size);
	a->buf = view;
	a->size = size;
	return 0;
}

/* do_bufconfig_ioctl; a subdevice without commands has size and maximum 0 */
static int bufconfig(comedi_t *it, unsigned int subd, unsigned int *size, unsigned int *max)
{
	int ret = 0;

	if (!valid_dev(it))
		return -1;
	if (subd >= it->n_subdevs)
		return fail(EINVAL);
	if (!has_async(it, subd)) {
		*size = *max = 0;
		return 0;
	}
	pthread_mutex_lock(&it->lock);
	catch_up(it);
	if (*max) {
		if (geteuid() != 0) /* CAP_SYS_ADMIN, approximately */
			ret = -EPERM;
		else
			it->as.max_size = *max;
	}
	if (ret == 0 && *size)
		ret = resize_locked(it, *size);
	*size = it->as.size;
	*max = it->as.max_size;
	pthread_mutex_unlock(&it->lock);
	return ret < 0 ? fail(-ret) : 0;
}

int comedi_set_buffer_size(comedi_t *it, unsigned int subdev, unsigned int len)
{
	unsigned int max = 0;

	return bufconfig(it, subdev, &len, &max) < 0 ? -1 : (int)len;
}

int comedi_get_buffer_size(comedi_t *it, unsigned int subdev)
{
	return comedi_set_buffer_size(it, subdev, 0);
}

int comedi_set_max_buffer_size(comedi_t *it, unsigned int subdev, unsigned int max_size)
{
	unsigned int size = 0;

	return bufconfig(it, subdev, &size, &max_size) < 0 ? -1 : (int)max_size;
}

int comedi_get_max_buffer_size(comedi_t *it, unsigned int subdev)
{
	return comedi_set_max_buffer_size(it, subdev, 0);
}

/* ---- test introspection and fault injection ---- */

/* the command's keys (see the header); 1 and *value for a known key, else 0 */
static int get_async(const comedi_t *d, const char *key, double *value)
{
	const struct async *a = &d->as;
	unsigned int n = a->cmd.chanlist_len ? a->cmd.chanlist_len : 1;

	if (strcmp(key, "scans") == 0)
		*value = a->busy ? (double)(a->conversions / n) : 0.0;
	else if (strcmp(key, "conversions") == 0)
		*value = a->busy ? (double)a->conversions : 0.0;
	else if (strcmp(key, "scans_delivered") == 0)
		*value = (double)a->scans_done;
	else if (strcmp(key, "fifo_samples") == 0)
		*value = (double)a->fifo_count;
	else if (strcmp(key, "last_ns") == 0)
		*value = (double)ts_ns(&d->last_call);
	else if (strcmp(key, "cmd_t0_ns") == 0)
		*value = a->busy ? (double)a->t0_ns : NAN;
	else if (strcmp(key, "cmd_base_ns") == 0)
		*value = a->busy ? (double)a->base_ns : NAN;
	else if (strcmp(key, "cmd_period_ns") == 0)
		*value = a->busy ? (double)(a->conv_ns * n) : NAN;
	else if (strcmp(key, "cmd_convert_ns") == 0)
		*value = a->busy ? (double)a->conv_ns : NAN;
	else if (strcmp(key, "cmd_running") == 0)
		*value = a->running;
	else if (strcmp(key, "cmd_busy") == 0)
		*value = a->busy;
	else if (strcmp(key, "cmd_error") == 0)
		*value = a->error;
	else if (strcmp(key, "cmd_buffer_bytes") == 0)
		*value = a->busy ? (double)buf_unread_bytes(a) : 0.0;
	else
		return 0;
	return 1;
}

/* 1 and *value for a known key, else 0 */
static int get_locked(comedi_t *d, const char *key, double *value)
{
	const struct key_spec *spec = find_key(key);

	if (strcmp(key, "x_m") == 0)
		*value = d->x_m;
	else if (strcmp(key, "v_m_s") == 0)
		*value = d->v_m_s;
	else if (strcmp(key, "ao_volts") == 0)
		*value = ao_volts(d);
	else if (strcmp(key, "amp_volts") == 0)
		*value = amp_volts(d);
	else if (strcmp(key, "ai_volts") == 0)
		*value = laser_volts(d);
	else if (strcmp(key, "time_s") == 0)
		*value = d->time_s;
	else if (strcmp(key, "insnlist_calls") == 0)
		*value = (double)d->calls;
	else if (strcmp(key, "ao_writes") == 0)
		*value = (double)d->ao_writes;
	else if (strcmp(key, "ai_reads") == 0)
		*value = (double)d->ai_reads;
	else if (strncmp(key, "cmd_", 4) == 0 || strcmp(key, "scans") == 0 ||
		 strcmp(key, "scans_delivered") == 0 || strcmp(key, "conversions") == 0 ||
		 strcmp(key, "fifo_samples") == 0 || strcmp(key, "last_ns") == 0)
		return get_async(d, key, value);
	else if (spec != NULL)
		*value = *param_ptr(d, spec);
	else
		return 0;
	return 1;
}

static int set_locked(comedi_t *d, const char *key, double value)
{
	const struct key_spec *spec;
	struct async *a = &d->as;

	if (strcmp(key, "irq_stall_s") == 0 || strcmp(key, "pacer_stall_s") == 0) {
		int64_t now = ts_ns(&d->last_call), ns = llround(value * 1e9);

		/* a fault of a running command, from now (the caller caught up first) */
		if (!a->running || !isfinite(value) || value < 0 || value > 3600)
			return fail(EINVAL);
		if (key[0] == 'i') {
			if (now + ns > a->irq_stall_until_ns)
				a->irq_stall_until_ns = now + ns;
		} else if (a->pacing) {
			a->base_ns += ns; /* the 8254 freezes: every later edge comes ns later */
		}
		return 0;
	}
	if (strcmp(key, "x_m") == 0 || strcmp(key, "v_m_s") == 0) {
		if (!isfinite(value))
			return fail(EINVAL);
		*(key[0] == 'x' ? &d->x_m : &d->v_m_s) = value;
		return 0;
	}
	spec = find_key(key);
	if (spec == NULL || !(spec->where & BY_SET) || !value_ok(spec->check, value))
		return fail(EINVAL);
	*param_ptr(d, spec) = value;
	return 0;
}

/* Unlike comedilib's calls, this one clears comedi_errno on success, so that a NaN
 * state (a diverged beam) can be told from an unknown key. */
/* ---- comedi_lock / comedi_unlock ----
 * The kernel lets one open file lock a subdevice; another file's lock fails with EBUSY.
 * Emulated with open-file-description byte locks on the device file (byte = subdevice):
 * they conflict between handles of one process as between processes, and vanish with the
 * handle, as the kernel's lock does when its file is closed. */
static int ofd_lock(comedi_t *it, unsigned int subdevice, short type)
{
	struct flock fl = { .l_type = type, .l_whence = SEEK_SET, .l_start = subdevice, .l_len = 1 };

	if (!valid_dev(it))
		return -1;
	if (subdevice >= it->n_subdevs)
		return fail(EINVAL);
	if (it->lock_fd < 0) {
		it->lock_fd = open(it->path, O_RDWR | O_CLOEXEC);
		if (it->lock_fd < 0)
			return fail(errno);
	}
	if (fcntl(it->lock_fd, F_OFD_SETLK, &fl) != 0)
		return fail(errno == EAGAIN || errno == EACCES ? EBUSY : errno);
	return 0;
}

int comedi_lock(comedi_t *it, unsigned int subdevice)
{
	return ofd_lock(it, subdevice, F_WRLCK);
}

int comedi_unlock(comedi_t *it, unsigned int subdevice)
{
	return ofd_lock(it, subdevice, F_UNLCK);
}

double rtctl_emu_get(comedi_t *it, const char *key)
{
	double value = NAN;
	int known;

	if (!valid_dev(it))
		return NAN;
	if (key == NULL) {
		fail(EINVAL);
		return NAN;
	}
	pthread_mutex_lock(&it->lock);
	catch_up(it);
	known = get_locked(it, key, &value);
	pthread_mutex_unlock(&it->lock);
	emu_errno = known ? 0 : EINVAL;
	return value;
}

int rtctl_emu_set(comedi_t *it, const char *key, double value)
{
	int ret;

	if (!valid_dev(it))
		return -1;
	if (key == NULL)
		return fail(EINVAL);
	pthread_mutex_lock(&it->lock);
	catch_up(it);
	ret = set_locked(it, key, value);
	pthread_mutex_unlock(&it->lock);
	return ret;
}

/* The beam now, for a sensor emulator: as rtctl_emu_snapshot, but on the realtime clock
 * the beam (and a running command) is first brought up to now with the AO held, as a
 * real beam moves whether or not the host calls the card. (rtctl_emu_snapshot's state is
 * the last call's: extrapolated by a laser emulator over a loop's stall of a few ms, it
 * read hundreds of um off the beam.) Other clocks: rtctl_emu_snapshot's answer. */
int rtctl_emu_snapshot_now(comedi_t *it, double out[3])
{
	if (!valid_dev(it) || out == NULL) {
		errno = EINVAL;
		return fail(EINVAL);
	}
	if (it->virtual_clock == CLOCK_REALTIME_) {
		pthread_mutex_lock(&it->lock);
		if (it->as.busy)
			async_advance(it, now_ns());
		else
			beam_to(it, now_ns());
		pthread_mutex_unlock(&it->lock);
	}
	return rtctl_emu_snapshot(it, out);
}

int rtctl_emu_snapshot(comedi_t *it, double out[3])
{
	if (!valid_dev(it) || out == NULL) {
		errno = EINVAL;
		return fail(EINVAL);
	}
	/* under the device's mutex: never a state half-way through an integration */
	pthread_mutex_lock(&it->lock);
	if (it->virtual_clock == CLOCK_VIRTUAL_)
		out[0] = it->time_s;
	else if (it->virtual_clock == CLOCK_SLOTS_)
		out[0] = (double)ts_ns(&it->slot_anchor) * 1e-9 +
			 (double)it->slot * it->p.virtual_dt_s;
	else
		out[0] = (double)ts_ns(&it->last_call) * 1e-9;
	out[1] = it->x_m;
	out[2] = it->v_m_s;
	pthread_mutex_unlock(&it->lock);
	return 0;
}
