"""Study harness: custom controller tick (mode-1 SMC + HGO + latency predictor) with
optional higher-mode model subtraction / feed-forward reference shaping / FIR on y.
Reuses rtctl.kernels building blocks; nothing under /work/main is modified."""
import math
import numpy as np
import numba

from rtctl.kernels.beam import beam_period, beam_tip, output_delay, sensor_push, sensor_value
from rtctl.kernels.simplant import amplifier_target, disturbance, sensor_sample
from rtctl.kernels.observer import observer_step
from rtctl.kernels.plant import rk4_step, drift
from rtctl.kernels.smc import smc_voltage, limit_voltage
from rtctl.kernels.reference import reference_at
from rtctl.kernels.frozen import freeze_model, freeze_gains
from rtctl.kernels.layout import (B_X, S_AVERAGE, S_DELAY, S_DIST_AMP, S_DIST_FREQ, S_DIST_OFFSET,
    S_GAIN_RATIO, S_LATENCY, S_NOISE, S_OUT_LIMIT, S_RESOLUTION, S_SUBSTEPS, O_SIZE, C_H, M_B)

# extra-parameter layout
E_LC = 0      # controller latency (integer samples)
E_D = 1       # output delay compensated
E_NHM = 2     # number of modelled higher modes
E_SUB = 3     # 1: subtract modelled higher-mode tip from y before observer
E_FF = 4      # 1: reference shaping xd1 = xd - z_ff
E_FB = 5      # 1: add modelled z (predicted) to the law's position
E_NFIR = 6    # FIR length on the corrected measurement (0/1: none)
E_G = 7       # FIR group delay (integer samples)
E_BGAIN = 8   # ratio used for the higher-mode model's input (nominal 1)
E_RF = 9      # 1: reference through the zero-phase FIR (droop cancels)
E_TK = 10     # adaptation time constant for stiffness (s); 0: off
E_TC = 11     # for damping (s); 0: off
E_AOBS = 12   # 1: observer/predictor use the adapted model too
E_KMAX = 13   # |k_hat| bound, 1/s^2
E_CMAX = 14   # |c_hat| bound, 1/s
E_TP = 15     # EMA time constant of the regressor powers (s)
E_XF = 16     # regressor power floor: position (m); velocity floor = XF * wn
E_OE = 17     # output-error (series-parallel) adaptation time constant for k (s); 0: off
E_OEC = 18    # for c (s)
E_ZETA = 19   # damping of the identification observer
E_OEB = 20    # for the input gain (s)
E_LI = 21     # integral term of the sliding surface, 1/s^2 (0: off)
E_FREF = 22   # 1: the law's model inverse on the (shaped) reference instead of the state
E_SIZE = 23
# hm layout per mode (stride 9): A00 A01 A10 A11 B0 B1 w xi b
HM_STRIDE = 9
NH = 40


@numba.njit(nogil=True, error_model="numpy", fastmath={"contract"})
def cl2(n_ticks, beam, plant_m, plant_x, model_m, c, refs, env, ex, hm, fir, seed, out):
    np.random.seed(seed)
    pm = freeze_model(plant_m)
    mm = freeze_model(model_m)
    cc = freeze_gains(c)
    dt = c[8]
    substeps = int(env[S_SUBSTEPS])
    delay = int(env[S_DELAY])
    latency = env[S_LATENCY]
    n_average = int(env[S_AVERAGE])
    Lc = int(ex[E_LC]); D = int(ex[E_D]); nhm = int(ex[E_NHM])
    nfir = int(ex[E_NFIR]); G = int(ex[E_G])
    A = Lc + G
    obs = np.zeros(O_SIZE)
    uh = np.zeros(NH)       # issued outputs, newest first (uh[0] = issued last tick)
    zs = np.zeros(8)        # higher-mode model state (x, v) per mode
    zf = np.zeros(8)        # feed-forward higher-mode state
    zh = np.zeros(NH)       # modelled higher-mode tip, newest first
    yh = np.zeros(NH)       # corrected measurements, newest first
    b1 = mm[M_B]
    u_prev = 0.0
    applied = 0.0
    khat = 0.0; chat = 0.0; pxx = 0.0; pvv = 0.0
    ghat = 0.0  # relative input-gain correction
    ie = 0.0
    uf1 = 0.0; uf2 = 0.0
    zfh = np.zeros(NH)
    xm = 0.0; vm = 0.0; sk = 0.0; skv = 0.0; sc = 0.0; scv = 0.0; sb = 0.0; sbv = 0.0
    psk = 0.0; psc = 0.0; psb = 0.0; eps_prev = 0.0; yc_prev = 0.0
    wn0 = math.sqrt(mm[2])
    l1 = 2.0 * (ex[E_ZETA] - 0.5 * mm[0] / wn0) * wn0
    oe_on = ex[E_OE] > 0.0
    kp_ = c[1] / c[2]
    ema = dt / ex[E_TP] if ex[E_TP] > 0.0 else 0.0
    lost = 0
    for k in range(n_ticks):
        t = k * dt
        x = beam_tip(beam, plant_x)
        sensor_push(beam, x)
        y = sensor_sample(sensor_value(beam, latency, n_average), env[S_NOISE], env[S_RESOLUTION])
        # --- higher-mode model driven by the voltage that acted over the last interval
        va = uh[D] * ex[E_BGAIN]
        ztip = 0.0
        for j in range(nhm):
            q = HM_STRIDE * j
            z0 = zs[2 * j]; z1 = zs[2 * j + 1]
            zs[2 * j] = hm[q] * z0 + hm[q + 1] * z1 + hm[q + 4] * va
            zs[2 * j + 1] = hm[q + 2] * z0 + hm[q + 3] * z1 + hm[q + 5] * va
            ztip += zs[2 * j]
        for i in range(NH - 1, 0, -1):
            zh[i] = zh[i - 1]
        zh[0] = ztip
        tt = t + D * dt
        sx = 0.0
        if ex[E_RF] > 0.0 and ex[E_RF] < 1.5 and nfir > 1:
            xd = 0.0; vd = 0.0; ad = 0.0
            for i in range(nfir):
                a0, a1, a2 = reference_at(tt + (G - i) * dt, refs)
                xd += fir[i] * a0; vd += fir[i] * a1; ad += fir[i] * a2
        else:
            xd, vd, ad = reference_at(tt, refs)
        if ex[E_FF] > 1.5:
            # exact inverse of the full model (mode 1 + modelled higher modes) on the reference
            um = 1.5 * uf1 - 0.5 * uf2  # u_ff extrapolated to the interval's midpoint
            if k == 0:
                um = 0.0
            sx = 0.0; sv = 0.0; sr = 0.0; sb_ = 0.0
            for j in range(nhm):
                q = HM_STRIDE * j
                z0 = zf[2 * j]; z1 = zf[2 * j + 1]
                zf[2 * j] = hm[q] * z0 + hm[q + 1] * z1 + hm[q + 4] * um
                zf[2 * j + 1] = hm[q + 2] * z0 + hm[q + 3] * z1 + hm[q + 5] * um
                w = hm[q + 6]; xi = hm[q + 7]; bj = hm[q + 8]
                sx += zf[2 * j]; sv += zf[2 * j + 1]
                sr += 2.0 * xi * w * zf[2 * j + 1] + w * w * zf[2 * j]
                sb_ += bj
            x1d = xd - sx; v1d = vd - sv
            uff = (-drift(x1d, v1d, mm) + ad + sr) / (b1 + sb_)
            uf2 = uf1; uf1 = uff
            sa = -sr + sb_ * uff
            xd = x1d; vd = v1d; ad = ad - sa
            out[k, 6] = sx
        elif ex[E_FF] > 0.0:
            xm_, vm_, am_ = reference_at(tt - 0.5 * dt, refs)
            uff_mid = (-drift(xm_, vm_, mm) + am_) / b1
            uff = (-drift(xd, vd, mm) + ad) / b1
            sx = 0.0; sv = 0.0; sa = 0.0
            for j in range(nhm):
                q = HM_STRIDE * j
                z0 = zf[2 * j]; z1 = zf[2 * j + 1]
                zf[2 * j] = hm[q] * z0 + hm[q + 1] * z1 + hm[q + 4] * uff_mid
                zf[2 * j + 1] = hm[q + 2] * z0 + hm[q + 3] * z1 + hm[q + 5] * uff_mid
                w = hm[q + 6]; xi = hm[q + 7]; bj = hm[q + 8]
                sx += zf[2 * j]; sv += zf[2 * j + 1]
                sa += -2.0 * xi * w * zf[2 * j + 1] - w * w * zf[2 * j] + bj * uff
            xd -= sx; vd -= sv; ad -= sa
            out[k, 6] = sx
        for i in range(NH - 1, 0, -1):
            zfh[i] = zfh[i - 1]
        zfh[0] = sx
        yc = y - zh[Lc] if ex[E_SUB] > 0.0 else y
        if oe_on:
            if k == 0:
                xm = yc
                yc_prev = yc
            ub = uh[Lc + D]
            mq = (mm[0] + chat, mm[1], mm[2] + khat, mm[3], mm[4], mm[5])
            # Heun step of the identification observer and its sensitivities (y held)
            x2 = xm * xm
            dfx = -(mq[2] + 3.0 * mq[3] * x2 + 5.0 * mq[4] * x2 * x2 + 2.0 * mq[1] * xm * vm)
            dfv = -(mq[0] + mq[1] * x2)
            bb = mq[5] * (1.0 + ghat)
            a_x = vm + l1 * eps_prev
            a_v = drift(xm, vm, mq) + bb * ub
            d_sk = skv - l1 * sk; d_skv = dfx * sk + dfv * skv - xm
            d_sc = scv - l1 * sc; d_scv = dfx * sc + dfv * scv - vm
            d_sb = sbv - l1 * sb; d_sbv = dfx * sb + dfv * sbv + mq[5] * ub
            # RK4 of the identification observer, y interpolated linearly across the step
            yq0 = yc_prev; yq1 = yc; yqm = 0.5 * (yq0 + yq1)
            k1x = vm + l1 * (yq0 - xm); k1v = drift(xm, vm, mq) + bb * ub
            x_ = xm + 0.5 * dt * k1x; v_ = vm + 0.5 * dt * k1v
            k2x = v_ + l1 * (yqm - x_); k2v = drift(x_, v_, mq) + bb * ub
            x_ = xm + 0.5 * dt * k2x; v_ = vm + 0.5 * dt * k2v
            k3x = v_ + l1 * (yqm - x_); k3v = drift(x_, v_, mq) + bb * ub
            x_ = xm + dt * k3x; v_ = vm + dt * k3v
            k4x = v_ + l1 * (yq1 - x_); k4v = drift(x_, v_, mq) + bb * ub
            xm1 = xm + dt * a_x; vm1 = vm + dt * a_v
            xm = xm + dt / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
            vm = vm + dt / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
            sk1 = sk + dt * d_sk; skv1 = skv + dt * d_skv
            sk = sk + 0.5 * dt * (d_sk + skv1 - l1 * sk1); skv = skv + 0.5 * dt * (d_skv + dfx * sk1 + dfv * skv1 - xm1)
            sc1 = sc + dt * d_sc; scv1 = scv + dt * d_scv
            sc = sc + 0.5 * dt * (d_sc + scv1 - l1 * sc1); scv = scv + 0.5 * dt * (d_scv + dfx * sc1 + dfv * scv1 - vm1)
            sb1 = sb + dt * d_sb; sbv1 = sbv + dt * d_sbv
            sb = sb + 0.5 * dt * (d_sb + sbv1 - l1 * sb1); sbv = sbv + 0.5 * dt * (d_sbv + dfx * sb1 + dfv * sbv1 + mq[5] * ub)
            eps = yc - xm
            eps_prev = eps
            yc_prev = yc
            psk += ema * (sk * sk - psk); psc += ema * (sc * sc - psc); psb += ema * (sb * sb - psb)
            if k > 200:
                khat += dt / ex[E_OE] * eps * sk / (psk + 1e-26)
                khat = min(max(khat, -ex[E_KMAX]), ex[E_KMAX])
                if ex[E_OEC] > 0.0:
                    chat += dt / ex[E_OEC] * eps * sc / (psc + 1e-26 * 7e6)
                    chat = min(max(chat, -ex[E_CMAX]), ex[E_CMAX])
                if ex[E_OEB] > 0.0:
                    ghat += dt / ex[E_OEB] * eps * sb / (psb + 1e-26 * 1e12)
                    ghat = min(max(ghat, -0.3), 0.3)
        for i in range(NH - 1, 0, -1):
            yh[i] = yh[i - 1]
        yh[0] = yc
        if k == 0:
            for i in range(NH):
                yh[i] = yc
        if nfir > 1:
            yf = 0.0
            for i in range(nfir):
                yf += fir[i] * yh[i]
            if ex[E_RF] > 1.5:
                # droop cancellation: only the tracking error goes through the filter
                xr0, _, _ = reference_at(t - A * dt, refs)
                xr0 -= zfh[A + D]
                xrf = 0.0
                for i in range(nfir):
                    xri, _, _ = reference_at(t - (Lc + i) * dt, refs)
                    xrf += fir[i] * (xri - zfh[Lc + i + D])
                yf += xr0 - xrf
        else:
            yf = yc
        # --- observer on the sample A old, then prediction over A + D
        ma = (mm[0] + chat, mm[1], mm[2] + khat, mm[3], mm[4], mm[5] * (1.0 + ghat))
        mo = ma if ex[E_AOBS] > 0.0 else (mm[0], mm[1], mm[2], mm[3], mm[4], mm[5])
        v_hat = observer_step(obs, yf, uh[A + D], dt, c[C_H], mo)
        xp = yf
        vp = v_hat
        for age in range(A + D, 0, -1):
            xp, vp = rk4_step(xp, vp, uh[age - 1], dt, mo)
        if ex[E_FB] > 0.0:
            # modelled z at t + D (propagate over D with the issued outputs), added to x
            zx = 0.0; zv = 0.0
            for j in range(nhm):
                q = HM_STRIDE * j
                z0 = zs[2 * j]; z1 = zs[2 * j + 1]
                for age in range(D, 0, -1):
                    uu = uh[age - 1]
                    n0 = hm[q] * z0 + hm[q + 1] * z1 + hm[q + 4] * uu
                    z1 = hm[q + 2] * z0 + hm[q + 3] * z1 + hm[q + 5] * uu
                    z0 = n0
                zx += z0; zv += z1
            xp += zx; vp += zv
        if ex[E_LI] > 0.0:
            lam = c[0]
            e_ = xp - xd; ed_ = vp - vd
            ie += dt * e_
            s = ed_ + lam * e_ + ex[E_LI] * ie
            sat = s / c[2]
            if sat > 1.0:
                sat = 1.0
            elif sat < -1.0:
                sat = -1.0
            if ex[E_FREF] > 0.0:
                u = (-drift(xd, vd, ma) + ad - lam * ed_ - ex[E_LI] * e_ - c[1] * sat) / c[3]
            else:
                u = (-drift(xp, vp, ma) + ad - lam * ed_ - ex[E_LI] * e_ - c[1] * sat) / c[3]
        else:
            u, s = smc_voltage(xp, vp, xd, vd, ad, cc, ma)
        u = u / (1.0 + ghat)
        if ema > 0.0:
            pxx += ema * (xp * xp - pxx)
            pvv += ema * (vp * vp - pvv)
            if ex[E_TK] > 0.0:
                khat -= dt / ex[E_TK] * kp_ * s * xp / (pxx + ex[E_XF] ** 2)
                khat = min(max(khat, -ex[E_KMAX]), ex[E_KMAX])
            if ex[E_TC] > 0.0:
                chat -= dt / ex[E_TC] * kp_ * s * vp / (pvv + (ex[E_XF] * 2637.0) ** 2)
                chat = min(max(chat, -ex[E_CMAX]), ex[E_CMAX])
        if not (math.isfinite(u) and math.isfinite(v_hat)):
            u = 0.0
        u, fl = limit_voltage(u, u_prev, cc)
        for i in range(NH - 1, 0, -1):
            uh[i] = uh[i - 1]
        uh[0] = u
        applied = output_delay(beam, u, delay)
        u_prev = u
        xr, _, _ = reference_at(t, refs)
        out[k, 0] = t
        out[k, 1] = x
        out[k, 2] = xr
        out[k, 3] = u
        out[k, 4] = khat
        out[k, 7] = ztip
        out[k, 8] = x - beam[B_X]
        out[k, 5] = chat if not oe_on else ghat
        beam_period(beam, amplifier_target(applied, env[S_GAIN_RATIO], env[S_OUT_LIMIT]),
                    disturbance(env[S_DIST_AMP], env[S_DIST_FREQ], env[S_DIST_OFFSET], t + 0.5 * dt),
                    dt, substeps, pm, plant_x)
        if not (abs(beam[B_X]) < 1e-3):
            lost = 1
            break
    return lost
