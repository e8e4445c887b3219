"""The 100 Hz integration of driver and car: one lean loop over the steps."""

from __future__ import annotations

import math

import numpy as np

from phvehicle.datasets.simulator.parameters import (
    _DRIVE, _ENGAGE, _HALT, _STAND, G, INTERNAL_RATE_HZ, NEUTRAL, Car, Driver,
)
from phvehicle.datasets.simulator.route import Route


def _torque_table(car: Car, step: float = 10.0) -> list[float]:
    """Max engine torque on a 10 rpm grid up to 6000 rpm (index = int(rpm / 10))."""
    rpm = np.arange(0.0, 6000.0 + step, step)
    return np.interp(rpm, car.torque_curve_rpm, car.torque_curve_Nm).tolist()


def _shift_durations(rng: np.random.Generator, n: int) -> list[tuple[float, float, float]]:
    """Pre-drawn (lift, neutral, engage) durations of each shift [s]: total 0.34-0.60 s."""
    d = np.column_stack([rng.uniform(0.10, 0.15, n), rng.uniform(0.12, 0.25, n), rng.uniform(0.12, 0.20, n)])
    return [tuple(row) for row in d.tolist()]


def integrate(car: Car, driver: Driver, route: Route, plan: np.ndarray, n_steps: int,
              shifts: list[tuple[float, float, float]]) -> dict[str, np.ndarray]:
    """Run driver + car at 100 Hz; returns the per-step histories (forces close M_eff a exactly).

    One lean Python loop over the steps (scalars and lists only, no numpy inside): perception with
    reaction delay, force demand, neuromuscular lag, pedal mapping, shift state machine, actuators
    (drivability rate limiter, fuel-path lag, rpm-dependent turbo boost, brake hydraulics), forces
    (direction-dependent driveline efficiency, gearbox drag, speed-dependent pad friction) and
    semi-implicit Euler with a no-reversing stop rule.
    """
    dt = 1.0 / INTERNAL_RATE_HZ
    m, r, eta = car.mass_kg, car.tyre_radius_m, car.driveline_efficiency
    ratio = [0.0, *car.gear_ratios]
    m_eff = car.effective_mass()
    rpm_per_mps = [i * 60.0 / (2.0 * math.pi * r) for i in ratio]
    # Wheel force per engine torque [N/(N m)] with the engine driving (also the driver's pedal map),
    # and under engine braking, when the power flows backwards and the wheels also supply the losses.
    gain = [eta * i / r for i in ratio]
    gain_rev = [i / (eta * r) for i in ratio]
    lever = [i / r for i in ratio]
    sp0, sp1, sp2 = car.gearbox_drag_Nm
    t_na = car.na_torque_Nm
    tb_ref, tb_n0, tb_exp = car.boost_lag_s, car.boost_lag_ref_rpm, car.boost_lag_exponent
    tb_lo, tb_hi = car.boost_lag_range_s
    al_rel = dt / car.boost_release_s
    d_up, d_dn = car.torque_rate_limits_Nm_per_s[0] * dt, car.torque_rate_limits_Nm_per_s[1] * dt
    mu_k = car.brake_mu_speed_coeff
    mu_ref = 1.0 + mu_k * car.brake_mu_ref_speed_mps
    tmax = _torque_table(car)
    d0, d1 = car.drag_torque_Nm
    big_a, big_c = car.road_load_A_N, car.road_load_C_N_per_mps2
    k_b = car.brake_gain_N_per_bar
    al_e, al_b = dt / car.engine_lag_s, dt / car.brake_lag_s
    al_h = dt / driver.neuromuscular_lag_s
    f_grade = (-m * G * route.grade / np.sqrt(1.0 + route.grade**2)).tolist()
    vplan = plan.tolist()
    n_grid = len(vplan) - 1
    stops, waits = route.stops.tolist(), route.waits.tolist()
    stop_dec, hold = route.stop_decel.tolist(), (route.hold_bar * k_b).tolist()
    n_stops = len(stops)

    nd = int(round(driver.reaction_delay_s / dt))
    t_prev, inv_track = driver.preview_s, 1.0 / driver.tracking_time_s
    a_max0, a_slope, a_dec = driver.max_accel_mps2, driver.accel_speed_slope, driver.max_decel_mps2
    m_hat_a, m_hat_c = driver.road_load_belief * big_a, driver.road_load_belief * big_c
    grade_belief, f_db = driver.grade_belief, driver.brake_deadband_N
    v_declutch, rpm_dn, rpm_min_up = driver.declutch_speed_mps, driver.downshift_rpm, driver.min_rpm_after_upshift
    rpm_up0, rpm_up1, t_gap = driver.upshift_rpm, driver.upshift_rpm_pedal, driver.min_shift_interval_s
    f_halt = m * driver.halt_decel_mps2
    idle, launch = car.idle_rpm, car.launch_rpm
    kap_rate = dt / driver.clutch_time_s

    # state
    s = v = te = pw = f_f = 0.0
    boost = 0.0  # boost fraction 0..1 of the (T_max - T_na) range
    t_flt = 0.0  # request after the drivability rate limiter
    te_lin = 0.0  # what a plain first-order lag of the request would deliver (statistics only)
    gear, mode, t_mode, stop_i = NEUTRAL, _STAND, 0.0, 0
    wait_now, hold_now = 3.0, hold[0]
    kap, slipping, phi = 0.0, False, 1.0
    sh_on, sh_t, sh_from, sh_to, sh_k, t_last = False, 0.0, 0, 0, 0, -10.0
    t_l = t_n = t_e = 0.0
    thr = 0.0

    v_hist = [0.0] * nd
    o_v, o_a, o_s = [0.0] * n_steps, [0.0] * n_steps, [0.0] * n_steps
    o_fd, o_fr, o_fb, o_fg = [0.0] * n_steps, [0.0] * n_steps, [0.0] * n_steps, [0.0] * n_steps
    o_trq, o_brk, o_gear = [0.0] * n_steps, [0.0] * n_steps, [0] * n_steps
    o_tdev, o_fspin = [0.0] * n_steps, [0.0] * n_steps  # statistics of the nonlinear effects
    sqrt = math.sqrt

    for i in range(n_steps):
        t = i * dt
        vp = v_hist[i]
        js = int(s)
        fg = f_grade[js]

        # ---- driver: force demand -------------------------------------------------------
        if mode == _DRIVE:
            sp = s + v * t_prev
            vr = vplan[min(int(sp), n_grid)]
            if stop_i < n_stops:
                dn = stops[stop_i] - s
                d = dn - v * t_prev - 1.0
                vs = sqrt(2.0 * stop_dec[stop_i] * d) if d > 0.0 else 0.0
                if vs < vr:
                    vr = vs
                if dn < 3.0 or (v < 1.0 and dn < 15.0):
                    mode = _HALT
                elif gear != NEUTRAL and not sh_on and not slipping and v < v_declutch and dn < 80.0:
                    sh_on, sh_t, sh_from, sh_to = True, 0.0, gear, NEUTRAL
                    t_l, t_n, t_e = shifts[sh_k % len(shifts)]
                    sh_k += 1
            a_des = (vr - vp) * inv_track
            a_hi = a_max0 - a_slope * v
            if a_hi < 0.6:
                a_hi = 0.6
            if a_des > a_hi:
                a_des = a_hi
            elif a_des < -a_dec:
                a_des = -a_dec
            f_dem = m * a_des + m_hat_a + m_hat_c * v * v - grade_belief * fg
        elif mode == _HALT:
            f_dem = -f_halt
            if v == 0.0:
                mode, t_mode = _STAND, 0.0
                if stop_i < n_stops:
                    wait_now, hold_now = waits[stop_i], hold[stop_i + 1]
                stop_i += 1  # reached: the next stop becomes the target
        elif mode == _STAND:
            f_dem = -hold_now - f_db
            t_mode += dt
            if t_mode >= wait_now:
                mode, t_mode, gear = _ENGAGE, 0.0, 1
                kap, slipping, phi = 0.0, True, 1.0
        else:  # _ENGAGE: 1st gear selected, clutch still open, brake still held
            f_dem = -hold_now - f_db
            t_mode += dt
            if t_mode >= driver.engage_time_s:
                mode = _DRIVE
        f_f += (f_dem - f_f) * al_h

        # ---- gearbox / clutch state ---------------------------------------------------------
        if sh_on:
            sh_t += dt
            if sh_t < t_l:
                phi, gear = 1.0 - sh_t / t_l, sh_from
            elif sh_to == NEUTRAL or sh_t < t_l + t_n:
                phi, gear = 0.0, NEUTRAL
                if sh_to == NEUTRAL:
                    sh_on, t_last = False, t
            elif sh_t < t_l + t_n + t_e:
                phi, gear = (sh_t - t_l - t_n) / t_e, sh_to
            else:
                phi, gear, sh_on, t_last = 1.0, sh_to, False, t
        if slipping and mode == _DRIVE:
            kap += kap_rate
            if kap >= 1.0:
                kap = 1.0
                if v * rpm_per_mps[1] >= launch:
                    slipping = False
        elif gear != NEUTRAL and not slipping:
            kap = 1.0
        if gear == NEUTRAL:
            kap = 0.0

        # ---- pedals -> commands -------------------------------------------------------------
        if gear == NEUTRAL or mode != _DRIVE:
            rpm, t_drag, k = idle, 0.0, 0.0
        else:
            rpm = v * rpm_per_mps[gear]
            if slipping and rpm < launch:
                rpm = launch
            elif rpm < idle:
                rpm = idle
            t_drag = 0.0 if slipping else -(d0 + d1 * rpm)
            k = gain[gear]
        t_top = tmax[int(rpm * 0.1)] if rpm < 6000.0 else 0.0
        f_coast = k * t_drag
        if k > 0.0 and f_f >= f_coast:
            t_req = f_f / k
            if t_req > t_top:
                t_req = t_top
            p_cmd = 0.0
            thr = t_req / t_top
        else:
            t_req = t_drag
            p_cmd = (f_coast - f_f - f_db) / k_b
            if p_cmd < 0.0:
                p_cmd = 0.0
            thr = 0.0
        t_cmd = phi * t_req if k > 0.0 else 0.0

        # ---- automatic-like shift decisions of the driver (rpm thresholds) ------------------
        if mode == _DRIVE and not sh_on and not slipping and gear != NEUTRAL and t - t_last > t_gap:
            if gear < 6 and rpm > rpm_up0 + rpm_up1 * thr and v * rpm_per_mps[gear + 1] > rpm_min_up:
                sh_on, sh_t, sh_from, sh_to = True, 0.0, gear, gear + 1
            elif gear > 1 and rpm < rpm_dn:
                sh_on, sh_t, sh_from, sh_to = True, 0.0, gear, gear - 1
            if sh_on:
                t_l, t_n, t_e = shifts[sh_k % len(shifts)]
                sh_k += 1
        elif mode == _DRIVE and gear == NEUTRAL and not sh_on and t - t_last > t_gap and v >= v_declutch:
            # re-engage after an aborted stop approach (rare): pick the gear that gives ~1500 rpm
            sh_on, sh_t, sh_from, t_last = True, 0.0, NEUTRAL, t
            sh_to = max(1, min(6, int(np.argmin([abs(v * q - 1500.0) for q in rpm_per_mps[1:]])) + 1))
            t_l, t_n, t_e = 1e-3, 0.1, 0.2

        # ---- actuators -------------------------------------------------------------------
        dq = t_cmd - t_flt
        if dq > d_up:
            dq = d_up
        elif dq < -d_dn:
            dq = -d_dn
        t_flt += dq
        te += (t_flt - te) * al_e
        te_lin += (t_cmd - te_lin) * al_e  # the plain first-order response, for the truth statistics
        pw += (p_cmd - pw) * al_b
        if t_top > t_na:
            b_tgt = (t_cmd - t_na) / (t_top - t_na)
            if b_tgt > 1.0:
                b_tgt = 1.0
            elif b_tgt < 0.0:
                b_tgt = 0.0
        else:
            b_tgt = 0.0
        if b_tgt > boost:
            tau_b = tb_ref * (tb_n0 / rpm) ** tb_exp
            if tau_b < tb_lo:
                tau_b = tb_lo
            elif tau_b > tb_hi:
                tau_b = tb_hi
            boost += (b_tgt - boost) * dt / tau_b
        else:
            boost += (b_tgt - boost) * al_rel

        # ---- forces and motion -----------------------------------------------------------
        t_del = te
        if t_top > t_na:
            t_avail = t_na + boost * (t_top - t_na)
            if t_del > t_avail:
                t_del = t_avail
        if gear != NEUTRAL:
            n_in = v * rpm_per_mps[gear]  # gearbox input speed, also while the clutch slips
            t_spin = sp0 * (n_in / 300.0 if n_in < 300.0 else 1.0) + (sp1 + sp2 * n_in) * n_in
            f_spin = lever[gear] * t_spin
            fd = kap * t_del * (gain[gear] if t_del >= 0.0 else gain_rev[gear]) - f_spin
        else:
            fd = f_spin = 0.0
        fb = k_b * pw * mu_ref / (1.0 + mu_k * v)
        me = m_eff[gear]
        if v > 0.0:
            fr = big_a + big_c * v * v
            a = (fd - fr - fb + fg) / me
            v_new = v + a * dt
            if v_new < 0.0:  # friction stops the car within this step: no reversing
                a = -v / dt
                f_diss = fd + fg + me * v / dt
                if f_diss < 0.0:
                    f_diss = 0.0
                if fr > f_diss:
                    fr = f_diss
                fb = f_diss - fr
                v_new = 0.0
        else:
            f_push = fd + fg
            if f_push > fb + big_a:
                fr = big_a
                a = (f_push - fr - fb) / me
                v_new = a * dt
            else:  # held by static friction: rolling resistance first, then the brake
                a, v_new = 0.0, 0.0
                f_push = f_push if f_push > 0.0 else 0.0
                fr = big_a if f_push > big_a else f_push
                fb = f_push - fr

        o_v[i], o_a[i], o_s[i] = v, a, s
        o_fd[i], o_fr[i], o_fb[i], o_fg[i] = fd, fr, fb, fg
        o_trq[i], o_brk[i], o_gear[i] = t_cmd, p_cmd, gear
        o_tdev[i], o_fspin[i] = (t_del - te_lin) * kap, f_spin
        v_hist.append(v)
        v = v_new
        s += v * dt
        if s >= n_grid:
            s = float(n_grid) - 1e-6

    return {
        "v": np.asarray(o_v), "a": np.asarray(o_a), "s": np.asarray(o_s),
        "F_drive": np.asarray(o_fd), "F_road": np.asarray(o_fr), "F_brake": np.asarray(o_fb),
        "F_grade": np.asarray(o_fg), "trq": np.asarray(o_trq), "brk": np.asarray(o_brk),
        "gear": np.asarray(o_gear, dtype=np.int64),
        "torque_deviation": np.asarray(o_tdev), "F_spin": np.asarray(o_fspin),
    }

