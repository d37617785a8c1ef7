"""Index layout of the float64 arrays the compiled kernels take instead of Python objects.

Read-only parameters (model M_*, gains C_*) may also be passed as tuples of the same
layout (rtctl.kernels.frozen): the kernels index both alike. ``Params`` names that type.

Numba freezes module-level integers as compile-time constants, so ``m[M_WN2]`` costs the
same as a local variable. Each array is built in exactly one place (the ``*_array``
helpers of rtctl.physics: model, controller, reference) and read only through these
names.
"""

from typing import Any

Params = Any  # a float64 array or a tuple of floats laid out as below

# Model in tip coordinates (SI, tip metres): x'' = f(x, x') + b*V.
M_MU = 0  # linear damping mu = 2 xi wn, 1/s
M_MU1 = 1  # amplitude-dependent damping, 1/(s m^2)
M_WN2 = 2  # wn^2, 1/s^2
M_K1 = 3  # cubic stiffness, 1/(s^2 m^2)
M_K2 = 4  # quintic stiffness, 1/(s^2 m^4)
M_B = 5  # input gain b = phi1(l)*mpi, m/(s^2 V)
M_SIZE = 6

# Controller and observer gains, in SI tip units.
C_LAMBDA = 0  # rad/s
C_K = 1  # switching gain, m/s^2
C_PHI = 2  # boundary layer, m/s
C_BHAT = 3  # b_hat = sqrt(b_min*b_max), m/(s^2 V)
C_H = 4  # observer gain, rad/s
C_VMIN = 5  # voltage limits, V
C_VMAX = 6
C_DV = 7  # largest voltage change per sample, V
C_DT = 8  # sample period, s
C_DELAY = 9  # output delay the law compensates, samples (0..3)
C_LATENCY = 10  # the sensor value's age the law compensates, samples (fractional)
# The controller design (docs/controller.md): 0 single_mode (the law above alone), 1
# real_beam (design C3: higher modes from the model, a measurement notch, the online
# stiffness, an integral term). The entries after it are real_beam's only.
C_DESIGN = 11
DESIGN_SINGLE_MODE = 0.0
DESIGN_REAL_BEAM = 1.0
C_LI = 12  # integral gain of the sliding surface, 1/s^2
C_ID_RATE = 13  # dt / the stiffness identification's time constant
C_ID_KMAX = 14  # bound of the stiffness correction, fraction of wn^2
C_ID_EMA = 15  # dt / the sensitivity power's averaging time constant
C_ID_L1 = 16  # the identification observer's output gain, 1/s
C_ID_GATE = 17  # ticks after a (re)start before the stiffness adapts
C_NHM = 18  # higher modes modelled (0..2)
C_HM = 19  # per mode (C_HM_STRIDE): A00 A01 A10 A11 B0 B1 (exact per-sample map), 2 xi w,
C_HM_STRIDE = 9  # w^2, b
C_HM_MAX = 2
C_NFIR = C_HM + C_HM_STRIDE * C_HM_MAX  # notch taps (1: none)
C_GDELAY = C_NFIR + 1  # the notch's group delay, samples (integer)
C_FIR = C_GDELAY + 1  # the taps (C_FIR_MAX)
C_FIR_MAX = 5
C_KRES = C_FIR + C_FIR_MAX  # the resonant term's gain k_r, 1/s (0: no resonant term)
C_SIZE = C_KRES + 1

# Observer state.
O_W = 0  # observer internal state w, m/s
O_Y = 1  # position at the previous sample, m
O_V = 2  # velocity estimate x2_hat, m/s
O_READY = 3  # 0 until the first sample initialised it
O_Y2 = 4  # position two samples back, m
O_PEAK = 5  # largest |position| along the last coast through skipped slots, m
O_COAST_MISS = 6  # |where that coast ended - the sample found there|, m
# The real_beam design's state (rtctl.kernels.tick.real_beam_tick), before the output
# record (rtctl.physics.margins perturbs the slots from O_HIST on as volts, the others by 1e-7).
# Positions are in m, the identifier's sensitivities scaled to micrometres per unit of
# the wn^2 fraction and the integral kept as its share of s (m/s), so that every slot is
# of the order of its own signal.
O_RB = 7
O_RB_KHAT = O_RB  # the identified stiffness correction, fraction of wn^2 (kept on reset)
O_RB_READY = O_RB + 1  # 0: the next tick (re)starts the sample history and identifier
O_RB_ZS = O_RB + 2  # higher-mode model (x m, v m/s) per mode, driven by the issued output
O_RB_ZF = O_RB_ZS + 2 * C_HM_MAX  # the same modes driven by the reference's model inverse
O_RB_INT = O_RB_ZF + 2 * C_HM_MAX  # the integral term lambda_i * int(e), m/s
O_RB_XM = O_RB_INT + 1  # identification observer: position m
O_RB_VM = O_RB_XM + 1  # ... velocity m/s
O_RB_SK = O_RB_VM + 1  # ... position's sensitivity to the stiffness fraction, um
O_RB_SKV = O_RB_SK + 1  # ... velocity's, um/s
O_RB_PSK = O_RB_SKV + 1  # ... the sensitivity's mean square, um^2
O_RB_EPS = O_RB_PSK + 1  # ... its last output error, m
O_RB_YPREV = O_RB_EPS + 1  # ... the previous corrected sample, m
O_RB_TICKS = O_RB_YPREV + 1  # ticks since the restart (saturates at C_ID_GATE + 1)
# The resonant term at the reference's fundamental w0 (q1' = k_r e_m - w0 q2, q2' = w0 q1,
# e_m the measured tip error), m/s: its share of s is q1 and q2 turned by the loop's phase.
O_RB_RES = O_RB_TICKS + 1
O_RB_RING_N = 16  # covers latency + group delay + output delay + 1
O_RB_ZH = O_RB_RES + 2  # the modelled higher-mode tip at the last samples, newest first, m
O_RB_ZFH = O_RB_ZH + O_RB_RING_N  # the reference shaping's higher-mode tip, newest first, m
O_RB_YH = O_RB_ZFH + O_RB_RING_N  # the corrected samples, newest first, m
O_HIST = O_RB_YH + O_RB_RING_N  # the outputs issued by the last O_HIST_N ticks, newest
O_HIST_N = 12  # first, V; covers the longest compensated latency (3 + 8 samples) plus one
# The age the predictor compensates for this tick's sample, samples: the paced loop sets
# it from the sample's measured time (a driver on its own sample clock) and O_AGE_SET to
# 1; with O_AGE_SET 0 (zeroed arrays, the sim backend) the model's C_LATENCY is used.
O_AGE = O_HIST + O_HIST_N
O_AGE_SET = O_AGE + 1
O_SIZE = O_AGE_SET + 1

# Reference: a header, up to R_MAX_COMPONENTS sine components, then a periodic waveform
# table (samples and the periodic cubic spline's second derivatives). References come in
# pairs, (current, previous), as rows of a 2 x R_SIZE array: a change blends from the
# previous into the current over R_BLEND_S from R_BLEND_T0, so the output never jumps.
R_KIND = 0  # one of REF_*
R_T0 = 1  # start time, s
R_RAMP = 2  # ramp-in (sines, waveform) or transition (step) duration, s
R_OFFSET = 3  # constant offset / hold value / step start, m
R_TARGET = 4  # step end value, m
R_NCOMP = 5  # number of sine components
R_BLEND_T0 = 6  # when the blend from the previous reference began, s
R_BLEND_S = 7  # its duration, s (0: no blend)
R_WAVE_N = 8  # waveform samples per period
R_WAVE_PERIOD = 9  # waveform period, s
R_HEADER = 10
R_MAX_COMPONENTS = 16
R_WAVE = R_HEADER + 3 * R_MAX_COMPONENTS  # (amplitude m, freq rad/s, phase rad) each before
R_WAVE_MAX = 1024
R_SIZE = R_WAVE + 2 * R_WAVE_MAX  # samples, then their spline second derivatives

REF_HOLD = 0.0
REF_SINES = 1.0
REF_STEP = 2.0
REF_WAVE = 3.0

# Flags a control tick returns (bits; the trace stores them as a float column).
F_BAD_SAMPLE = 1  # the position sample was NaN or infinite: output safe, observer reset
F_BAD_STATE = 2  # the observer or the law produced a non-finite value: same response
F_CLAMPED = 4  # the voltage was clamped to its range
F_SLEWED = 8  # the voltage change was slew-limited

# Driver status codes a compiled read/write returns (the loop's sensor and output checks).
DS_OK = 0
DS_NO_DATA = 1  # no new sample this tick (dropout, stalled stream)
DS_SENSOR_ERROR = 2  # the sensor reported an error value (no peak, out of range...)
DS_WRITE_FAILED = 3  # the output could not be written
DS_HELD = 4  # no new sample this tick, the last one still fresh enough to use (a stream
# sensor between frames): the loop controls on it but does not judge the sensor by it

# Trip reasons (why the loop put the output at its safe value).
TRIP_NONE = 0
TRIP_POSITION = 1  # |position| beyond the configured limit
TRIP_SENSOR = 2  # sensor error or missing samples for too many consecutive ticks
TRIP_NAN = 3  # a non-finite position sample
TRIP_STATE = 4  # the observer or the law produced a non-finite value
TRIP_OVERRUN = 5  # too many consecutive missed deadlines, or too many in a window
TRIP_WRITE = 6  # the output write failed
TRIP_FROZEN = 7  # the sample stood still while the model says the beam moved
TRIP_INNOVATION = 8  # the sample left the observer's one-step prediction by too much
TRIP_PREDICTED = 9  # the predicted excursion (next sample, or across a gap) beyond the limit
TRIP_NAMES = (
    "none",
    "position limit",
    "sensor fault",
    "NaN sample",
    "non-finite state",
    "overrun",
    "output write failed",
    "sensor frozen",
    "innovation",
    "predicted position",
)
# The unit of a trip's value and limit (event detail, status).
TU_NONE = 0
TU_M = 1  # metres (reported in um)
TU_TICKS = 2
TU_SLOTS = 3
TU_FRACTION = 4
TU_V = 5

# Offline-simulation environment (what sits between controller and plant in closed_loop).
S_RESOLUTION = 0  # sensor quantum, m (0: none)
S_NOISE = 1  # sensor noise standard deviation, m
S_GAIN_RATIO = 2  # actual / nominal amplifier gain
S_OUT_LIMIT = 3  # amplifier output saturation, V
S_DIST_AMP = 4  # matched disturbance amplitude, equivalent plant volts
S_DIST_FREQ = 5  # its frequency, rad/s
S_DIST_OFFSET = 6  # its constant part, V
S_DELAY = 7  # output delay, samples (0..3)
S_SUBSTEPS = 8  # RK4 substeps per sample
S_LATENCY = 9  # sensor latency, samples (fractional)
S_AVERAGE = 10  # the sensor's moving average, values
S_SIZE = 11

# The simulated beam's higher modes and amplifier pole, as exact per-substep maps (built
# by rtctl.physics.simenv.beam_array for one substep length h).
X_AMP_E = 0  # exp(-a h) of the amplifier's pole a (0: an ideal amplifier)
X_AMP_EH = 1  # exp(-a h / 2)
X_N = 2  # number of higher modes
X_MODES = 3  # per mode: A (2x2, row-major), B for the held input, B for the pole's decay
X_MODE_STRIDE = 8
X_MAX_MODES = 4
X_SIZE = X_MODES + X_MODE_STRIDE * X_MAX_MODES

# The simulated beam's state (float64, rtctl.kernels.beam).
B_X = 0  # mode 1 tip displacement, m
B_V = 1  # its velocity, m/s
B_VA = 2  # the amplifier's output (before the disturbance), V
B_HIGH = 3  # (x, v) of each higher mode in tip metres
B_PEAK = B_HIGH + 2 * X_MAX_MODES  # largest |tip| over the substeps of the last period, m
B_QUEUE = B_PEAK + 1  # outputs waiting for the output delay, oldest first, V
B_QUEUE_N = 3
B_COUNT = B_QUEUE + B_QUEUE_N  # tip samples pushed so far
B_RING = B_COUNT + 1  # the tip at the last B_RING_N sample instants (the sensor's past)
B_RING_N = 256
B_SIZE = B_RING + B_RING_N

# Paced loop: timing settings (int64 array).
TM_PERIOD_NS = 0  # sample period
TM_SPIN_NS = 1  # sleep until this long before the deadline, then spin
TM_MAX_TICKS = 2  # stop after this many ticks (0: run until stopped)
TM_TRIP_CONSECUTIVE = 3  # trip after this many consecutive missed deadlines (0: never)
TM_WINDOW_TICKS = 4  # miss-rate window length, ticks
TM_WINDOW_MAX = 5  # trip when more misses than this fall in one window (< 0: never)
TM_SENSOR_TICKS = 6  # trip after this many consecutive sensor faults
TM_LATE_BIN_NS = 7  # lateness histogram bin width
TM_COMPUTE_BIN_NS = 8  # compute-time histogram bin width
TM_FROZEN_TICKS = 9  # a frozen sample trips after at least this many ticks (0: never)
TM_BURST_SLOTS = 10  # a run of at least this many missed slots is an overrun_burst event
TM_PHASE_NS = 11  # slots start at this phase of CLOCK_MONOTONIC modulo the period (< 0: anywhere)
TM_SIZE = 12

# Paced loop: float settings.
LP_POSITION_LIMIT_M = 0  # trip beyond |position|
LP_SAFE_V = 1  # the output's safe value
LP_FROZEN_BAND_M = 2  # a sample within this of the run's first one counts as not moving
LP_FROZEN_MOTION_M = 3  # ... and trips once the model says the beam moved this far
LP_INNOVATION_M = 4  # trip when |sample - one-step prediction| exceeds this (0: never)
LP_LATE_DECAY = 5  # per-slot decay of the missed-slot density (exp(-1/window slots))
LP_MAX_LATE_FRACTION = 6  # trip when the missed-slot density exceeds this (>= 1: never)
LP_TRUST_STEP = 7  # feedback weight regained per on-time tick after a late one
LP_SIZE = 8

# Paced loop: control words shared with Python (int64; atomics where noted in paced.py).
CTL_STOP = 0  # Python sets 1: the loop finishes its tick, outputs the safe value, exits
CTL_STATE = 1  # one of LOOP_*
CTL_TRIP_REASON = 2  # TRIP_*
CTL_TRIP_TICK = 3
CTL_TICK = 4  # ticks run so far (the watchdog's heartbeat)
CTL_PARAM_SEQ = 5  # sequence number of the parameter set in use
CTL_PARAM_TICK = 6  # the tick it took effect at
CTL_MODE = 7  # the MODE_* in use
CTL_ARMED = 8  # 1 while armed
CTL_SIZE = 9
LOOP_IDLE = 0
LOOP_RUNNING = 1
LOOP_TRIPPED = 2  # still ticking, output held at its safe value
LOOP_STOPPED = 3

# Paced loop: statistics (int64, written by the loop only, read live by anyone).
ST_TICKS = 0
ST_MISSED = 1  # ticks that skipped slots or wrote their output after their slot ended
ST_SKIPPED = 2  # slots in which no tick ran
ST_MAX_LATE_NS = 3  # largest wake-up lateness
ST_MAX_COMPUTE_NS = 4  # largest read-to-write-done time
ST_SUM_COMPUTE_NS = 5
ST_CONSECUTIVE = 6  # current run of missed slots
ST_MAX_CONSECUTIVE = 7
ST_WINDOW_MISSES = 8  # missed slots in the current window
ST_SENSOR_FAULTS = 9
ST_WRITE_FAILS = 10
ST_LIMITED = 11  # ticks where the clamp or the slew limit acted
ST_SUM_LATE_NS = 12
ST_LATE_TICKS = 13  # ticks that woke a period or more late (feedback withdrawn)
ST_DEGRADED_TICKS = 14  # ticks that ran with the feedback weight below 1
ST_MAX_INNOVATION_NM = 15  # largest |sample - one-step prediction| with full feedback
ST_MAX_LATE_PPM = 16  # largest missed-slot density, parts per million
ST_MAX_FROZEN_TICKS = 17  # longest run of samples that stood still
ST_BURSTS = 18  # overrun bursts (runs of >= TM_BURST_SLOTS missed slots)
ST_MAX_AGE_NS = 19  # largest time from a sample's measurement to its output written
ST_SUM_AGE_NS = 20
ST_AGE_TICKS = 21  # ticks whose driver gave the sample's time
ST_SIZE = 22

# Telemetry row (one per tick, in the ring).
TEL_SEQ = 0  # tick number
TEL_SLOT = 1
TEL_T = 2  # s, slot time
TEL_Y = 3  # measured position, m
TEL_XD = 4  # reference, m
TEL_V_HAT = 5  # velocity estimate, m/s
TEL_U = 6  # output voltage, V
TEL_S = 7  # sliding variable, m/s
TEL_LATE_NS = 8  # wake-up lateness, ns
TEL_FLAGS = 9  # F_* | status << 8 | trip reason << 16 | mode << 24 | armed << 26
TEL_SIZE = 10

# The TEL_FLAGS word: F_* in bits 0-7, then these fields (rtctl.protocol.codes unpacks them).
FW_STATUS_SHIFT = 8  # DS_*, 8 bits
FW_TRIP_SHIFT = 16  # TRIP_*, 8 bits
FW_MODE_SHIFT = 24  # MODE_*, 2 bits
FW_ARMED_SHIFT = 26  # 1 bit
FW_BYTE_MASK = 0xFF
FW_MODE_MASK = 0x3

# Operating modes (what the loop outputs while armed and not tripped).
MODE_OFF = 0  # the safe value; the observer keeps running so a switch is bumpless
MODE_OPEN_LOOP = 1  # the voltage reference (identification, tests)
MODE_CLOSED_LOOP = 2  # the sliding-mode law tracking the position reference

# Parameter set the loop takes at a tick boundary (the slot's payload, float64).
P_MODE = 0  # MODE_*
P_ARMED = 1  # 1: the output follows the mode; 0: safe value
P_CLEAR_SEQ = 2  # a new value asks the loop to clear its trip
P_RESET_SEQ = 3  # a new value asks the loop to reset its statistics
P_BLEND_S = 4  # a new position reference blends in over this long, s
P_REF_SEQ = 5  # a new value: the position reference below is new (blend into it)
P_VREF_SEQ = 6  # a new value: the voltage reference below is new
P_REF = 8  # position reference (R_SIZE), tip metres
P_GAINS = P_REF + R_SIZE  # controller gains (C_SIZE)
P_VREF = P_GAINS + C_SIZE  # open-loop voltage reference (R_SIZE), in volts
P_SIZE = P_VREF + R_SIZE

# Paced loop: the newest values, for status views (float64, written every tick).
LV_U = 0  # output voltage written last, V
LV_Y = 1  # last position sample, m
LV_XD = 2  # reference, m
LV_T = 3  # slot time, s
LV_TRIP_VALUE = 4  # what tripped the loop (unit LV_TRIP_UNIT) ...
LV_TRIP_LIMIT = 5  # ... and the limit it crossed
LV_TRIP_UNIT = 6  # TU_*
LV_SIZE = 7

# Events the loop itself emits, through a small ring of its own (float64 rows).
EV_TICK = 0  # the exact tick it happened at
EV_KIND = 1  # EVENT_*
EV_A = 2  # kind-specific values (rtctl.engine.engine.LoopEvent decodes them)
EV_B = 3
EV_C = 4
EV_D = 5
EV_SIZE = 6
EVENT_TRIP = 1  # a = TRIP_*, b = value, c = limit, d = TU_*
EVENT_TRIP_CLEARED = 2
EVENT_MODE = 3  # a = MODE_*
EVENT_ARMED = 4  # a = 1 armed, 0 disarmed
EVENT_OVERRUN_BURST = 5  # a = first tick, b = missed slots, c = largest lateness ns
