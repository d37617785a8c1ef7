/* The closed-loop tick of rtctl.kernels.closedloop.closed_loop, hand-written in C.
 *
 * This is the yardstick bench/kernels.py measures the numba kernels against, so it must do
 * the same arithmetic in the same order: every expression below mirrors one line of
 * rtctl/kernels/{plant,beam,observer,smc,reference,tick,closedloop}.py (left-to-right
 * evaluation, no reassociation). Like the kernels (fastmath={"contract"}), gcc may fuse a*b+c into an
 * FMA (-ffp-contract=fast; only with -march=native is FMA available), so the traces agree
 * to rounding, not bit for bit.
 *
 * The array indices (M_*, C_*, O_*, R_*, S_*, B_*, X_*, REF_*) are not written here: bench/kernels.py
 * passes them as -D flags taken from rtctl.kernels.layout and rtctl.kernels.closedloop, so
 * the two implementations cannot disagree about the layout.
 *
 * Sensor noise is not implemented (it would need numba's Mersenne Twister and Gaussian
 * transform to compare traces): rtctl_closed_loop refuses env[S_NOISE] > 0.
 *
 * The beam is the single-mode one with an ideal amplifier (beam.py's fast path: no higher
 * modes, no amplifier pole), and the tick's latency predictor (C_LATENCY != 0 or C_DELAY >
 * 1) is not written out either: rtctl_closed_loop refuses those inputs too. The per-tick
 * work of that path is all here: the sensor's ring of past tips (push, then the lookup at
 * the sensor's latency and averaging), the record of issued outputs (O_HIST, a shift
 * register), the output delay queue and the beam's peak over the substeps.
 */

#include <math.h>

#if !defined(M_MU) || !defined(C_DT) || !defined(C_DELAY) || !defined(O_READY) \
    || !defined(O_Y2) || !defined(R_NCOMP) || !defined(S_SUBSTEPS) || !defined(REF_SINES) \
    || !defined(TRACE_NCOL) || !defined(F_CLAMPED) || !defined(O_SIZE) || !defined(O_HIST_N) \
    || !defined(B_RING_N) || !defined(B_QUEUE) || !defined(X_AMP_E) || !defined(S_AVERAGE) \
    || !defined(C_LATENCY)
#error "build through bench/kernels.py: the layout indices come from rtctl as -D flags"
#endif

/* plant.py: drift, acceleration, rk4_step */

static inline double drift(double x, double v, const double *m)
{
    double x2 = x * x;
    return -(m[M_MU] + m[M_MU1] * x2) * v - x * (m[M_WN2] + x2 * (m[M_K1] + m[M_K2] * x2));
}

static inline double acceleration(double x, double v, double volts, const double *m)
{
    return drift(x, v, m) + m[M_B] * volts;
}

static inline void rk4_step(double x, double v, double volts, double h, const double *m,
                            double *x_out, double *v_out)
{
    double a1 = acceleration(x, v, volts, m);
    double x2 = x + 0.5 * h * v;
    double v2 = v + 0.5 * h * a1;
    double a2 = acceleration(x2, v2, volts, m);
    double x3 = x + 0.5 * h * v2;
    double v3 = v + 0.5 * h * a2;
    double a3 = acceleration(x3, v3, volts, m);
    double x4 = x + h * v3;
    double v4 = v + h * a3;
    double a4 = acceleration(x4, v4, volts, m);
    *x_out = x + h / 6.0 * (v + 2.0 * v2 + 2.0 * v3 + v4);
    *v_out = v + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4);
}

/* beam.py: beam_tip, beam_tip_velocity, beam_period (the single-mode path: no higher modes,
 * an ideal amplifier), output_delay, sensor_push, _tip_back, _tip_at, sensor_value */

static inline double beam_tip(const double *b, const double *xm)
{
    double x = b[B_X];
    long n_high = (long)xm[X_N];
    for (long j = 0; j < n_high; j++) {
        x += b[B_HIGH + 2 * j];
    }
    return x;
}

static inline double beam_tip_velocity(const double *b, const double *xm)
{
    double v = b[B_V];
    long n_high = (long)xm[X_N];
    for (long j = 0; j < n_high; j++) {
        v += b[B_HIGH + 2 * j + 1];
    }
    return v;
}

static inline void beam_period(double *b, double target_v, double disturbance_v, double dt,
                               long substeps, const double *m)
{
    double h = dt / (double)substeps;
    double x = b[B_X];
    double v = b[B_V];
    double peak = 0.0;
    double volts = target_v + disturbance_v;
    for (long i = 0; i < substeps; i++) {
        rk4_step(x, v, volts, h, m, &x, &v);
        if (fabs(x) > peak) { /* NaN never compares greater: a NaN beam shows in B_X */
            peak = fabs(x);
        }
    }
    b[B_X] = x;
    b[B_V] = v;
    b[B_VA] = target_v;
    b[B_PEAK] = peak;
}

static inline double output_delay(double *b, double volts, long delay)
{
    if (delay <= 0) {
        return volts;
    }
    double acting = b[B_QUEUE];
    for (long i = 0; i < delay - 1; i++) {
        b[B_QUEUE + i] = b[B_QUEUE + i + 1];
    }
    b[B_QUEUE + delay - 1] = volts;
    return acting;
}

static inline void sensor_push(double *b, double tip_m)
{
    long n = (long)b[B_COUNT];
    b[B_RING + n % B_RING_N] = tip_m;
    b[B_COUNT] = (double)(n + 1);
}

static inline double tip_back(const double *b, long back)
{
    long n = (long)b[B_COUNT];
    if (back > n - 1) {
        back = n - 1;
    }
    return b[B_RING + (n - 1 - back) % B_RING_N]; /* n - 1 - back >= 0: C's % is Python's */
}

static inline double tip_at(const double *b, double age)
{
    long k = (long)age; /* age >= 0 */
    double f = age - (double)k;
    if (f == 0.0) {
        return tip_back(b, k);
    }
    long j0 = k - 1 > 0 ? k - 1 : 0;
    double s = age - (double)j0;
    double p0 = tip_back(b, j0);
    double p1 = tip_back(b, j0 + 1);
    double p2 = tip_back(b, j0 + 2);
    double p3 = tip_back(b, j0 + 3);
    return -(s - 1.0) * (s - 2.0) * (s - 3.0) / 6.0 * p0
           + s * (s - 2.0) * (s - 3.0) / 2.0 * p1
           - s * (s - 1.0) * (s - 3.0) / 2.0 * p2
           + s * (s - 1.0) * (s - 2.0) / 6.0 * p3;
}

static inline double sensor_value(const double *b, double latency, long n_average)
{
    if (n_average <= 1) {
        return tip_at(b, latency);
    }
    double total = 0.0;
    for (long i = 0; i < n_average; i++) {
        total += tip_at(b, latency + (double)i);
    }
    return total / (double)n_average;
}

/* observer.py: _w_dot, observer_step (RK4; y at mid-sample from the quadratic through
 * the last three samples) */

static inline double w_dot(double w, double y, double volts, double h, const double *m)
{
    double v_hat = w + h * y;
    return -h * v_hat + drift(y, v_hat, m) + m[M_B] * volts;
}

static inline double observer_step(double *o, double y, double applied_volts, double dt,
                                   double h, const double *m)
{
    if (o[O_READY] == 0.0) {
        o[O_W] = -h * y;
        o[O_Y] = y;
        o[O_Y2] = y;
        o[O_V] = 0.0;
        o[O_READY] = 1.0;
        return 0.0;
    }
    double y1 = o[O_Y];
    /* quadratic through y(-dt), y(0), y(dt), evaluated at dt/2 */
    double y_half = 0.125 * (3.0 * y + 6.0 * y1 - o[O_Y2]);
    double w = o[O_W];
    double k1 = w_dot(w, y1, applied_volts, h, m);
    double k2 = w_dot(w + 0.5 * dt * k1, y_half, applied_volts, h, m);
    double k3 = w_dot(w + 0.5 * dt * k2, y_half, applied_volts, h, m);
    double k4 = w_dot(w + dt * k3, y, applied_volts, h, m);
    w = w + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
    double v_hat = w + h * y;
    o[O_W] = w;
    o[O_Y2] = y1;
    o[O_Y] = y;
    o[O_V] = v_hat;
    return v_hat;
}

/* smc.py: smc_voltage, limit_voltage */

static inline double smc_voltage(double y, double v_hat, double xd, double vd, double ad,
                                 const double *c, const double *m, double *s_out)
{
    double lam = c[C_LAMBDA];
    double e = y - xd;
    double e_dot = v_hat - vd;
    double s = e_dot + lam * e;
    double sat = s / c[C_PHI];
    if (sat > 1.0) {
        sat = 1.0;
    } else if (sat < -1.0) {
        sat = -1.0;
    }
    *s_out = s;
    return (-drift(y, v_hat, m) + ad - lam * e_dot - c[C_K] * sat) / c[C_BHAT];
}

static inline double limit_voltage(double u, double u_prev, const double *c, long *flags)
{
    double du = c[C_DV];
    *flags = 0;
    if (u != u) {
        u = u_prev;
    } else if (u > u_prev + du) {
        u = u_prev + du;
        *flags |= F_SLEWED;
    } else if (u < u_prev - du) {
        u = u_prev - du;
        *flags |= F_SLEWED;
    }
    if (u > c[C_VMAX]) {
        u = c[C_VMAX];
        *flags |= F_CLAMPED;
    } else if (u < c[C_VMIN]) {
        u = c[C_VMIN];
        *flags |= F_CLAMPED;
    }
    return u;
}

/* reference.py: smoothstep (quintic), reference_eval */

static inline void smoothstep(double t, double duration, double *r, double *dr, double *ddr)
{
    if (t <= 0.0) {
        *r = 0.0;
        *dr = 0.0;
        *ddr = 0.0;
        return;
    }
    if (t >= duration) {
        *r = 1.0;
        *dr = 0.0;
        *ddr = 0.0;
        return;
    }
    double tau = t / duration;
    double one = 1.0 - tau;
    *r = tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau));
    *dr = 30.0 * tau * tau * one * one / duration;
    *ddr = 60.0 * tau * one * (1.0 - 2.0 * tau) / (duration * duration);
}

static inline void reference_eval(double t, const double *r, double *xd, double *vd, double *ad)
{
    double kind = r[R_KIND];
    double tr = t - r[R_T0];
    double g, dg, ddg;
    if (kind == REF_STEP) {
        smoothstep(tr, r[R_RAMP], &g, &dg, &ddg);
        double span = r[R_TARGET] - r[R_OFFSET];
        *xd = r[R_OFFSET] + span * g;
        *vd = span * dg;
        *ad = span * ddg;
        return;
    }
    if (kind != REF_SINES || tr <= 0.0) {
        *xd = r[R_OFFSET];
        *vd = 0.0;
        *ad = 0.0;
        return;
    }
    double x = 0.0;
    double dx = 0.0;
    double ddx = 0.0;
    long ncomp = (long)r[R_NCOMP];
    for (long i = 0; i < ncomp; i++) {
        long j = R_HEADER + 3 * i;
        double amp = r[j];
        double w = r[j + 1];
        double phase = w * tr + r[j + 2];
        double sn = sin(phase);
        double cs = cos(phase);
        x += amp * sn;
        dx += amp * w * cs;
        ddx -= amp * w * w * sn;
    }
    smoothstep(tr, r[R_RAMP], &g, &dg, &ddg);
    *xd = r[R_OFFSET] + g * x;
    *vd = dg * x + g * dx;
    *ad = ddg * x + 2.0 * dg * dx + g * ddx;
}

/* tick.py: control_tick (its L = 0, D <= 1 path), push_output. control_tick returns the
 * limited voltage; s, xd (the reference at t), x2_hat and the F_* flags through the
 * pointers. With a computation delay the law acts on the state predicted one sample ahead
 * with the previous output, against the reference at t + dt. A non-finite sample or state
 * gives 0 V and resets the observer (not its record of issued outputs, O_HIST). */

static inline void observer_reset(double *o)
{
    for (long i = 0; i < O_HIST; i++) {
        o[i] = 0.0;
    }
}

static inline double control_tick(double t, double y, double applied_volts, double u_prev,
                                  double *obs, const double *ref, const double *c,
                                  const double *m, double *s_out, double *xd_out,
                                  double *v_hat_out, long *flags)
{
    double dt = c[C_DT];
    double vd, ad;
    if (!isfinite(y)) {
        observer_reset(obs);
        reference_eval(t, ref, xd_out, &vd, &ad);
        *s_out = NAN;
        *v_hat_out = NAN;
        *flags = F_BAD_SAMPLE;
        return 0.0;
    }
    double v_hat = observer_step(obs, y, applied_volts, dt, c[C_H], m);
    double u, xd;
    if (c[C_DELAY] == 0.0) {
        reference_eval(t, ref, &xd, &vd, &ad);
        u = smc_voltage(y, v_hat, xd, vd, ad, c, m, s_out);
    } else {
        double x_next, v_next, xd1, vd1, ad1;
        rk4_step(y, v_hat, u_prev, dt, m, &x_next, &v_next);
        reference_eval(t + dt, ref, &xd1, &vd1, &ad1);
        u = smc_voltage(x_next, v_next, xd1, vd1, ad1, c, m, s_out);
        reference_eval(t, ref, &xd, &vd, &ad);
    }
    *xd_out = xd;
    *v_hat_out = v_hat;
    if (!(isfinite(u) && isfinite(v_hat))) {
        observer_reset(obs);
        *flags = F_BAD_STATE;
        return 0.0;
    }
    return limit_voltage(u, u_prev, c, flags);
}

static inline void push_output(double *obs, double volts)
{
    for (long i = O_HIST_N - 1; i > 0; i--) {
        obs[O_HIST + i] = obs[O_HIST + i - 1];
    }
    obs[O_HIST] = volts;
}

/* simplant.py: quantize, amplifier_target, disturbance; closedloop.py: closed_loop */

static inline double quantize(double x, double quantum)
{
    if (quantum <= 0.0) {
        return x;
    }
    return quantum * floor(x / quantum + 0.5);
}

static inline double amplifier_target(double commanded_v, double gain_ratio,
                                      double output_limit_v)
{
    double volts = commanded_v * gain_ratio;
    if (volts > output_limit_v) {
        return output_limit_v;
    }
    if (volts < -output_limit_v) {
        return -output_limit_v;
    }
    return volts;
}

static inline double disturbance(double amp_v, double freq_rad_s, double offset_v, double t_s)
{
    return offset_v + amp_v * sin(freq_rad_s * t_s);
}

/* Run n_ticks samples; row k of trace (n_ticks x TRACE_NCOL, C order) holds the columns of
 * rtctl.kernels.closedloop.TRACE_COLUMNS at t = k dt. beam (layout B_*) is the beam's state,
 * plant_x (X_*) its higher modes and amplifier pole. Returns 0, -1 if noise is asked, or -2
 * for what is not written here (higher modes, an amplifier pole, the latency predictor). */
int rtctl_closed_loop(long n_ticks, double *beam, const double *plant_m, const double *plant_x,
                      const double *model_m, const double *c, const double *ref,
                      const double *env, double *obs, double *trace)
{
    if (env[S_NOISE] > 0.0) {
        return -1;
    }
    if (plant_x[X_N] != 0.0 || plant_x[X_AMP_E] != 0.0 || c[C_LATENCY] != 0.0
        || c[C_DELAY] > 1.0) {
        return -2;
    }
    double dt = c[C_DT];
    long substeps = (long)env[S_SUBSTEPS];
    long delay = (long)env[S_DELAY];
    double latency = env[S_LATENCY];
    long n_average = (long)env[S_AVERAGE];
    double u_prev = 0.0;
    double applied = 0.0;
    for (long k = 0; k < n_ticks; k++) {
        double t = (double)k * dt;
        double x = beam_tip(beam, plant_x);
        sensor_push(beam, x);
        double y = quantize(sensor_value(beam, latency, n_average), env[S_RESOLUTION]);
        double s, xd, v_hat;
        long flags;
        double u = control_tick(t, y, applied, u_prev, obs, ref, c, model_m, &s, &xd, &v_hat,
                                &flags);
        push_output(obs, u);
        applied = output_delay(beam, u, delay);
        u_prev = u;
        double *row = trace + k * TRACE_NCOL;
        row[0] = t;
        row[1] = x;
        row[2] = beam_tip_velocity(beam, plant_x);
        row[3] = y;
        row[4] = xd;
        row[5] = v_hat;
        row[6] = u;
        row[7] = s;
        row[8] = applied;
        row[9] = (double)flags;
        beam_period(beam, amplifier_target(applied, env[S_GAIN_RATIO], env[S_OUT_LIMIT]),
                    disturbance(env[S_DIST_AMP], env[S_DIST_FREQ], env[S_DIST_OFFSET],
                                t + 0.5 * dt),
                    dt, substeps, plant_m);
        if (beam[B_X] != beam[B_X]) { /* NaN: the beam diverged; the rest would be NaN too */
            for (long j = k + 1; j < n_ticks; j++) {
                trace[j * TRACE_NCOL + 1] = NAN;
            }
            break;
        }
    }
    return 0;
}
