"""An independent thermal-chamber log generator, written from the physics notes alone by a reviewer who had not read the fit code (a blind review of `gyroid lut`, 2026-12-25).

Physics: docs/physics.md (seed eq. 12):
    z_x = -MK_x*Omega + B_x,  MK_x = 2 k D_y sin2th  (per rad/s; *pi/180 per deg/s)
    z_y = +MK_y*Omega + B_y,  MK_y = 2 k D_x cos2th
    B_x = D_x d_xx cos2th + D_y d_xy sin2th
    B_y = D_y d_yy sin2th + D_x d_xy cos2th
    Omega = table rate + Omega_E sin(lat)  [deg/s]
    tan 2 th_B  = D_x (d_xx - d_xy) / (D_y (d_yy - d_xy))   (principal value, (-45,45) deg)
    tan 2 th_MK = D_x / D_y        (= k D_x / k D_y)
Angles in mechanical degrees from X_in.  Temperatures in degC.

The temperature laws are functions of the RESONATOR temperature T_r; the log holds the SENSOR
reading of the chamber temperature T_ch (T_r lags T_ch when --tau-s > 0).

Writes OUT.csv (gyroid turntable schema) and OUT.truth.json (truth at every degree -40..85).
"""
import argparse, json, sys
import numpy as np
from scipy.signal import lfilter

KB_EV = 8.617333262e-5
OMEGA_E_DPS = 15.041067 / 3600.0
P0 = dict(D_x=0.783, D_y=0.701, k=0.6, d_xx=2.33, d_yy=1.805, d_xy=0.2375)
TREF = 25.0


def laws(T, a, h=0.0):
    """SI parameters at resonator temperature T (degC) for law options a; h = hysteresis state."""
    T = np.asarray(T, float)
    u = (T - TREF) / 60.0
    # control: smooth polynomial laws (cubic at most)
    Dx = P0['D_x'] * (1 + 0.010 * u - 0.004 * u**2)
    Dy = P0['D_y'] * (1 - 0.006 * u + 0.003 * u**2 + 0.002 * u**3)
    k = P0['k'] * np.ones_like(T)
    dxx = P0['d_xx'] * (1 + 0.030 * u + 0.020 * u**2 - 0.010 * u**3)
    dyy = P0['d_yy'] * (1 + 0.025 * u - 0.010 * u**2)
    dxy = P0['d_xy'] * (1 - 0.050 * u + 0.030 * u**2 + 0.015 * u**3)
    if a.law == 'arrhenius':
        TK, TrK = T + 273.15, TREF + 273.15
        f = lambda ea: np.exp(-ea / KB_EV * (1 / TK - 1 / TrK))
        dxx = dxx * f(a.ea)
        dyy = dyy * f(a.ea * a.ea_ratio_yy)
        dxy = dxy * f(a.ea * a.ea_ratio_xy)
    if a.knee != 'none':
        s = np.tanh((T - a.knee_t0) / a.knee_w)
        if a.knee == 'add':
            dxx = dxx + a.knee_bxx * P0['d_xx'] * s
            dxy = dxy + a.knee_bxy * P0['d_xy'] * s
        else:  # multiplicative
            dxx = dxx * (1 + a.knee_bxx * s)
            dxy = dxy * (1 + a.knee_bxy * s)
    dxy = dxy + a.hyst_e * P0['d_xy'] * h
    return Dx, Dy, k, dxx, dyy, dxy


def angles(T, a, h=0.0):
    Dx, Dy, k, dxx, dyy, dxy = laws(T, a, h)
    thb = 0.5 * np.degrees(np.arctan(Dx * (dxx - dxy) / (Dy * (dyy - dxy))))
    thmk = 0.5 * np.degrees(np.arctan2(k * Dx, k * Dy))
    # cross-check th_B numerically from the biases at 0 and 45 deg (eq. 20)
    bx0, by0 = Dx * dxx, Dx * dxy
    bx45, by45 = Dy * dxy, Dy * dyy
    thb20 = 0.5 * np.degrees(np.arctan((bx0 - by0) / (by45 - bx45)))
    assert np.allclose(thb, thb20)
    d = a.theta_offset_deg + a.theta_offset_c_per_deg * (np.asarray(T) - TREF)
    return thb - d, thmk - d  # in commanded coordinates (theta_true = theta_cmd + d)


def outputs(theta_true_deg, rate_dps, T, a, h):
    Dx, Dy, k, dxx, dyy, dxy = laws(T, a, h)
    c2, s2 = np.cos(np.radians(2 * theta_true_deg)), np.sin(np.radians(2 * theta_true_deg))
    mkx = 2 * k * Dy * s2 * np.pi / 180
    mky = 2 * k * Dx * c2 * np.pi / 180
    bx = Dx * dxx * c2 + Dy * dxy * s2
    by = Dy * dyy * s2 + Dx * dxy * c2
    om = rate_dps + OMEGA_E_DPS * np.sin(np.radians(a.lat))
    return -mkx * om + bx, mky * om + by, mkx, mky, bx, by


def chamber_profile(a):
    """list of (duration_s, T_from, T_to) segments of the chamber air temperature."""
    segs = []
    if a.plan == 'plateaus':
        temps = [float(x) for x in a.temps.split(',')]
        hold = a.soak_s + a.cycles * 15 * a.dwell_s
        cur = temps[0]
        segs.append((hold, cur, cur))
        for Tn in temps[1:]:
            if a.chamber_rate > 0:
                segs.append((abs(Tn - cur) / a.chamber_rate * 60, cur, Tn))
            else:
                segs.append((0.0, cur, Tn))  # instantaneous step of the chamber air
            segs.append((hold, Tn, Tn))
            cur = Tn
    else:  # ramps / follow
        T0, T1 = a.t_start, a.t_stop
        segs.append((a.soak_s, T0, T0))
        cur, nxt = T0, T1
        for leg in range(a.legs):
            segs.append((abs(nxt - cur) / a.ramp * 60, cur, nxt))
            segs.append((a.soak_s, nxt, nxt))
            cur, nxt = nxt, cur
    return segs


def sample_profile(segs, t):
    T = np.empty_like(t)
    edges = np.cumsum([0.0] + [s[0] for s in segs])
    T[:] = segs[-1][2]
    for (dur, a0, a1), e0 in zip(segs, edges[:-1]):
        m = (t >= e0) & (t < e0 + dur)
        T[m] = a0 + (a1 - a0) * (t[m] - e0) / dur if dur > 0 else a1
    return T, edges[-1]


def lag1(x, tau, dt):
    if tau <= 0:
        return x.copy()
    al = 1 - np.exp(-dt / tau)
    y, _ = lfilter([al], [1, -(1 - al)], x, zi=[(1 - al) * x[0]])
    return y


def lag_asym(x, tau_h, tau_c, dt):
    y = np.empty_like(x)
    y[0] = x[0]
    ah = 1 - np.exp(-dt / tau_h) if tau_h > 0 else 1.0
    ac = 1 - np.exp(-dt / tau_c) if tau_c > 0 else 1.0
    yy = x[0]
    for i in range(1, len(x)):
        al = ah if x[i] > yy else ac
        yy = yy + al * (x[i] - yy)
        y[i] = yy
    return y


def hyst_state(Tr, dT_sat):
    h = np.empty_like(Tr)
    s = 0.0
    d = np.diff(Tr, prepend=Tr[0])
    for i in range(len(Tr)):
        s = min(1.0, max(-1.0, s + d[i] / dT_sat))
        h[i] = s
    return h


def flicker(n, dt, amp, rng, taus=(1, 3, 10, 30, 100, 300, 1000, 3000, 10000, 30000)):
    """sum of AR(1) processes, equal variance per log-spaced tau: ~1/f between the taus.
    amp = approximate Allan floor (output units)."""
    x = np.zeros(n)
    for tau in taus:
        phi = np.exp(-dt / tau)
        w = rng.standard_normal(n) * np.sqrt(1 - phi**2)
        y, _ = lfilter([1.0], [1, -phi], w, zi=[phi * rng.standard_normal()])
        x += y
    return amp * x / np.sqrt(len(taus)) * 1.5


def firmware_theta(lut_dir, Tlog, dt):
    """emulate firmware: filter the reading as lut.json says, then interpolate theta_B."""
    with open(f'{lut_dir}/lut.json') as fh:
        j = json.load(fh)
    cols = j['columns']
    tt = np.asarray(cols['temperature_c'], float)
    tb = np.asarray(cols['theta_b_deg'], float)
    lag = j['metadata'].get('thermal_lag') or {}
    f = lag.get('filter')
    Tf = Tlog.copy()
    if f:
        ns = int(f.get('start_readings', 1))
        def rec(x, al):
            y = np.empty_like(x)
            csum = np.cumsum(x[:ns]) / np.arange(1, ns + 1)
            y[:ns] = csum
            yy = y[ns - 1]
            # vectorised recursion from ns on
            z, _ = lfilter([al], [1, -(1 - al)], x[ns:], zi=[(1 - al) * yy])
            y[ns:] = z
            return y
        Tf = rec(Tlog, f['alpha'])
        if 'alpha2' in f:
            Tf = rec(Tf, f['alpha2'])
    return np.interp(Tf, tt, tb), Tf


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument('--out', required=True)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--plan', choices=['plateaus', 'ramps', 'follow'], default='plateaus')
    p.add_argument('--fs', type=float, default=10.0)
    p.add_argument('--lat', type=float, default=50.45)
    # plateaus plan
    p.add_argument('--temps', default='-40,-30,-20,-10,0,10,20,30,40,50,60,70,80,85')
    p.add_argument('--soak-s', type=float, default=600.0)
    p.add_argument('--cycles', type=int, default=1, help='turntable cycles per plateau temperature')
    p.add_argument('--chamber-rate', type=float, default=2.0, help='degC/min between setpoints (0: step)')
    p.add_argument('--drop-transitions', action='store_true', help='do not log chamber transitions+soak')
    # ramps plan
    p.add_argument('--t-start', type=float, default=-40.0)
    p.add_argument('--t-stop', type=float, default=85.0)
    p.add_argument('--ramp', type=float, default=2.0, help='degC/min')
    p.add_argument('--legs', type=int, default=2)
    p.add_argument('--dwell-s', type=float, default=None)
    # laws
    p.add_argument('--law', choices=['poly', 'arrhenius'], default='poly')
    p.add_argument('--ea', type=float, default=0.2)
    p.add_argument('--ea-ratio-yy', type=float, default=0.9)
    p.add_argument('--ea-ratio-xy', type=float, default=1.2)
    p.add_argument('--knee', choices=['none', 'add', 'mul'], default='none')
    p.add_argument('--knee-t0', type=float, default=0.0)
    p.add_argument('--knee-w', type=float, default=5.0)
    p.add_argument('--knee-bxx', type=float, default=0.07)
    p.add_argument('--knee-bxy', type=float, default=0.0)
    p.add_argument('--hyst-e', type=float, default=0.0, help='d_xy += e*d_xy0*h, h in [-1,1]')
    p.add_argument('--hyst-dT', type=float, default=2.0, help='degC of travel to saturate h')
    # thermal lag
    p.add_argument('--tau-s', type=float, default=0.0)
    p.add_argument('--tau2-s', type=float, default=0.0, help='second node')
    p.add_argument('--tau-cool-s', type=float, default=None, help='different tau when cooling')
    # noise
    p.add_argument('--sx', type=float, default=2.7e-4)
    p.add_argument('--sy', type=float, default=3.0e-4)
    p.add_argument('--rho', type=float, default=0.5)
    p.add_argument('--flicker', type=float, default=0.0, help='Allan floor-ish amplitude per channel')
    p.add_argument('--rw', type=float, default=0.0, help='random-walk density output/sqrt(s)')
    p.add_argument('--settle-tau', type=float, default=0.1)
    # sensor
    p.add_argument('--t-noise', type=float, default=0.01)
    p.add_argument('--t-quant', type=float, default=0.0)
    p.add_argument('--t-rate-hz', type=float, default=0.0, help='sensor read rate, held between')
    p.add_argument('--t-jitter-s', type=float, default=0.0)
    p.add_argument('--t-offset', type=float, default=0.0)
    p.add_argument('--sensor-tau-s', type=float, default=0.0, help='the SENSOR lags the chamber air (resonator may lead it)')
    p.add_argument('--theta-drift-deg-per-h', type=float, default=0.0, help='wave angle drifts linearly in time')
    # other
    p.add_argument('--theta-offset-deg', type=float, default=0.0)
    p.add_argument('--theta-offset-c-per-deg', type=float, default=0.0)
    p.add_argument('--drop-frac', type=float, default=0.0)
    p.add_argument('--pause-s', type=float, default=0.0, help='an unlogged gap of this length')
    p.add_argument('--pause-at-frac', type=float, default=0.4)
    p.add_argument('--lut', default=None, help='follow plan: lut folder')
    a = p.parse_args(argv)
    if a.dwell_s is None:
        a.dwell_s = 30.0 if a.plan == 'plateaus' else 10.0
    rng = np.random.default_rng(a.seed)
    dt = 1.0 / a.fs
    segs = chamber_profile(a)
    total = sum(s[0] for s in segs)
    n = int(round(total * a.fs))
    t = np.arange(n) * dt
    Tch, _ = sample_profile(segs, t)
    # resonator temperature
    if a.tau_cool_s is not None:
        Tr = lag_asym(Tch, a.tau_s, a.tau_cool_s, dt)
    else:
        Tr = lag1(Tch, a.tau_s, dt)
    if a.tau2_s > 0:
        Tr = lag1(Tr, a.tau2_s, dt)
    h = hyst_state(Tr, a.hyst_dT) if a.hyst_e != 0 else np.zeros(n)
    # sensor reading of the chamber temperature (optionally through the sensor's own lag)
    Tsen = lag1(Tch, a.sensor_tau_s, dt) if a.sensor_tau_s > 0 else Tch
    if a.t_rate_hz > 0:
        tk = np.arange(0, total + 1, 1.0 / a.t_rate_hz)
        tk = tk + a.t_jitter_s * rng.uniform(-1, 1, tk.size)
        tk = np.sort(np.clip(tk, 0, total))
        Tk = np.interp(tk, t, Tsen) + a.t_noise * rng.standard_normal(tk.size)
        idx = np.searchsorted(tk, t, side='right') - 1
        Tlog = Tk[np.clip(idx, 0, None)]
    else:
        Tlog = Tsen + a.t_noise * rng.standard_normal(n)
    Tlog = Tlog + a.t_offset
    if a.t_quant > 0:
        Tlog = np.round(Tlog / a.t_quant) * a.t_quant
    # turntable / wave angle plan
    if a.plan == 'follow':
        theta_cmd, Tfw = firmware_theta(a.lut, Tlog, dt)
        rate = np.zeros(n)
    else:
        plan = [(th, r) for th in (0.0, 11.25, 22.5, 33.75, 45.0) for r in (60.0, -60.0, 0.0)]
        k = (t // a.dwell_s).astype(int) % len(plan)
        theta_cmd = np.array([plan[i][0] for i in k])
        rate = np.array([plan[i][1] for i in k])
    theta_true = theta_cmd + a.theta_offset_deg + a.theta_offset_c_per_deg * (Tr - TREF) + a.theta_drift_deg_per_h * t / 3600
    zx0, zy0, mkx, mky, bx, by = outputs(theta_true, rate, Tr, a, h)
    if a.settle_tau > 0:
        zx0 = lag1(zx0, a.settle_tau, dt)
        zy0 = lag1(zy0, a.settle_tau, dt)
    e1 = rng.standard_normal(n)
    e2 = rng.standard_normal(n)
    nx = a.sx * e1
    ny = a.sy * (a.rho * e1 + np.sqrt(1 - a.rho**2) * e2)
    if a.flicker > 0:
        nx += flicker(n, dt, a.flicker, rng)
        ny += flicker(n, dt, a.flicker * 1.3, rng)
    if a.rw > 0:
        nx += np.cumsum(rng.standard_normal(n)) * a.rw * np.sqrt(dt)
        ny += np.cumsum(rng.standard_normal(n)) * a.rw * 1.2 * np.sqrt(dt)
    zx = zx0 + nx
    zy = zy0 + ny
    keep = np.ones(n, bool)
    if a.drop_transitions and a.plan == 'plateaus':
        edges = np.cumsum([0.0] + [s[0] for s in segs])
        keep[:] = False
        for (dur, a0, a1), e0 in zip(segs, edges[:-1]):
            if a0 == a1:  # a hold: log only after the soak
                keep |= (t >= e0 + a.soak_s) & (t < e0 + dur)
    if a.drop_frac > 0:
        keep &= rng.uniform(size=n) >= a.drop_frac
    if a.pause_s > 0:
        t0 = a.pause_at_frac * total
        keep &= ~((t >= t0) & (t < t0 + a.pause_s))
    cols = np.column_stack([t, theta_cmd, rate, Tlog, zx, zy])[keep]
    with open(a.out, 'w') as fh:
        fh.write('time_s,theta_deg,table_rate_dps,temperature_c,z_x,z_y\n')
        np.savetxt(fh, cols, fmt=['%.3f', '%.8f', '%.1f', '%.5f', '%.9f', '%.9f'], delimiter=',')
    Tgrid = np.arange(-40, 86, 1.0)
    thb, thmk = angles(Tgrid, a, 0.0)
    truth = dict(T=Tgrid.tolist(), theta_b_deg=thb.tolist(), theta_mk_deg=thmk.tolist(),
                 tres_range=[float(Tr[keep].min()), float(Tr[keep].max())],
                 tlog_range=[float(Tlog[keep].min()), float(Tlog[keep].max())],
                 args=vars(a), n_rows=int(keep.sum()))
    if a.hyst_e != 0:
        for lab, hv in (('heat', 1.0), ('cool', -1.0)):
            b_, m_ = angles(Tgrid, a, hv)
            truth[f'theta_b_deg_{lab}'] = b_.tolist()
            truth[f'theta_mk_deg_{lab}'] = m_.tolist()
    if a.plan == 'follow':
        # true residual differential bias at the commanded angle, deg/s, per sample
        vtrue = (by - bx) / (mkx + mky)
        np.savez(a.out + '.follow.npz', t=t[keep], Tlog=Tlog[keep], Tr=Tr[keep],
                 Tfw=Tfw[keep], theta=theta_cmd[keep], vtrue=vtrue[keep], mksum=(mkx + mky)[keep])
    with open(a.out + '.truth.json', 'w') as fh:
        json.dump(truth, fh)
    print(f'wrote {keep.sum()} rows ({total/3600:.2f} h) to {a.out}; T_res {Tr.min():.1f}..{Tr.max():.1f};'
          f' theta_B {thb.min():.4f}..{thb.max():.4f}, theta_MK {thmk.min():.4f}..{thmk.max():.4f}',
          file=sys.stderr)


if __name__ == '__main__':
    main()
