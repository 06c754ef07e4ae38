"""Compiled (numba) versions of the analysis's per-sample loops.

Each kernel does what a numpy function of :mod:`.separation`, :mod:`.lobe`, :mod:`.ramp` or
:mod:`.specular` does (named in its docstring), for a whole batch of functions, but visits
each function's samples once per step in a tight loop instead of making a dozen passes over
``(P, m)`` temporaries. The numpy versions stay the reference: ``AnalysisOptions(backend=
"numpy")`` uses them, the tests check that both agree, and ``bench_analysis.py`` times both.

All kernels loop over the functions serially (one core): tiles are parallelised a level up.
Compiled code is cached on disk (numba's ``cache=True``) after the first use.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from lightstage.core.brdf_jit import beckmann, fresnel, vgroove_g
from lightstage.core.colour import LUMINANCE
from lightstage.core.frame import frame_from_z_scalar

_JIT = dict(cache=True, fastmath=True, nogil=True, error_model="numpy")
#: the luminance weights as the float32 kernels use them (a compile-time constant)
_LUMINANCE32 = LUMINANCE.astype(np.float32)


@njit(**_JIT)
def shadow_map(R, tau, percentile, epsilon, k_noise):
    """:func:`lightstage.core.colour.luminance` and :func:`.shadow.shadow_map`. Returns
    ``(lum (P, m) float32, lit (P, m) bool)``."""
    P, m, _ = R.shape
    lum = np.empty((P, m), np.float32)
    lit = np.zeros((P, m), np.bool_)
    buf = np.empty(m, np.float32)
    w0, w1, w2 = _LUMINANCE32[0], _LUMINANCE32[1], _LUMINANCE32[2]
    for p in range(P):
        neg = 0.0
        nneg = 0
        top = 0.0
        for i in range(m):
            v = R[p, i, 0] * w0 + R[p, i, 1] * w1 + R[p, i, 2] * w2
            lum[p, i] = v
            if v < 0:
                neg += v * v
                nneg += 1
            if v > top:
                top = v
        floor = max(epsilon * top, k_noise * math.sqrt(neg / max(nneg, 1)))
        cnt = 0
        for i in range(m):
            if lum[p, i] > floor:
                buf[cnt] = lum[p, i]
                cnt += 1
        bright = 0.0
        if cnt > 0:
            k = int(round(percentile / 100.0 * (cnt - 1)))
            bright = np.partition(buf[:cnt], k)[k]
        thr = max(tau * bright, floor)
        for i in range(m):
            lit[p, i] = lum[p, i] > thr
    return lum, lit


@njit(**_JIT)
def separate_uniform(R, d0, s, lit):
    """:func:`.separation.separate` with one ``d0 (P, 3)`` per function. Returns
    ``(S (P, m) float32, |D| (P, m) float32)``."""
    P, m, _ = R.shape
    S = np.zeros((P, m), np.float32)
    y = np.zeros((P, m), np.float32)
    for p in range(P):
        d0x, d0y, d0z = d0[p, 0], d0[p, 1], d0[p, 2]
        ds = d0x * s[0] + d0y * s[1] + d0z * s[2]
        det = max(1.0 - ds * ds, 1e-12)
        for i in range(m):
            r0, r1, r2 = R[p, i, 0], R[p, i, 1], R[p, i, 2]
            a = 0.0
            if lit[p, i]:
                rs = r0 * s[0] + r1 * s[1] + r2 * s[2]
                rd = r0 * d0x + r1 * d0y + r2 * d0z
                room = min(r0 / s[0], min(r1 / s[1], r2 / s[2]))
                a = max(min((rs - ds * rd) / det, room), 0.0)
            a32 = np.float32(a)
            e0 = r0 - a32 * np.float32(s[0])
            e1 = r1 - a32 * np.float32(s[1])
            e2 = r2 - a32 * np.float32(s[2])
            S[p, i] = a32
            y[p, i] = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    return S, y


@njit(**_JIT)
def separate_ramp(R, lit, L, normal, views, s, base, alpha0, alpha1, noise_k, neighbour):
    """The final separation of section 4.2 with eq. 6's ramp as each value's diffuse colour
    and the noise floor of :func:`.separation.separate` (``noise_k``). Returns
    ``(S, y)``, each ``(P, m)`` float32, ``y = |R - a_s s|`` the diffuse magnitude the lobe is
    fitted to (see ``functions._Steps.separate_ramp``)."""
    P, m, _ = R.shape
    S = np.zeros((P, m), np.float32)
    y = np.zeros((P, m), np.float32)
    a_s = np.zeros(m)
    diff = np.empty(m)
    for p in range(P):
        nx, ny, nz = normal[p, 0], normal[p, 1], normal[p, 2]
        cos_r = min(max(nx * views[p, 0] + ny * views[p, 1] + nz * views[p, 2], 0.0), 1.0)
        bx, by, bz = base[p, 0], base[p, 1], base[p, 2]
        bs = bx * s[0] + by * s[1] + bz * s[2]
        a0, a1 = alpha0[p], alpha1[p]
        for i in range(m):
            a_s[i] = 0.0
            if lit[p, i]:
                r0, r1, r2 = R[p, i, 0], R[p, i, 1], R[p, i, 2]
                ci = min(max(nx * L[i, 0] + ny * L[i, 1] + nz * L[i, 2], 0.0), 1.0)
                c = ci * cos_r
                f = a0 * c + a1 * (1.0 - c)                              # eq. 7
                # eq. 6 unnormalised, d = (1 + f) base - f s: a_s of R = a_d d + a_s s + a_e e
                # is (|d|^2 R.s - (d.s)(R.d)) / (|d|^2 - (d.s)^2), no square root needed
                q = 1.0 + f
                rs = r0 * s[0] + r1 * s[1] + r2 * s[2]
                rb = r0 * bx + r1 * by + r2 * bz
                ds = q * bs - f
                rd = q * rb - f * rs
                dd = q * q - 2.0 * f * q * bs + f * f
                det = max(dd - ds * ds, 1e-12 * dd)
                a_s[i] = (dd * rs - ds * rd) / det
        # the noise of a_s from the light-to-light scatter (noise_from_scatter in separation.py)
        cnt = 0
        for i in range(m):
            j = neighbour[i, 0]
            k = neighbour[i, 1]
            if lit[p, i] and lit[p, j] and lit[p, k]:
                diff[cnt] = abs(a_s[j] + a_s[k] - 2.0 * a_s[i])
                cnt += 1
        floor = 0.0
        if cnt > 0 and noise_k > 0:
            q = int(round(0.5 * (cnt - 1)))
            floor = noise_k * 1.4826 / math.sqrt(6.0) * np.partition(diff[:cnt], q)[q]
        for i in range(m):
            r0, r1, r2 = R[p, i, 0], R[p, i, 1], R[p, i, 2]
            # S s <= R in every channel (the diffuse part stays non-negative)
            room = min(r0 / s[0], min(r1 / s[1], r2 / s[2]))
            S[p, i] = np.float32(max(min(a_s[i] - floor, room), 0.0))
            # the diffuse magnitude for the lobe fit: R - a_s s, unclamped (unbiased by noise)
            a = a_s[i]
            e0 = r0 - a * s[0]
            e1 = r1 - a * s[1]
            e2 = r2 - a * s[2]
            y[p, i] = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    return S, y


@njit(**_JIT)
def _score(yy, ww, lx, ly, lz, cnt, nx, ny, nz):
    num = 0.0
    den = 0.0
    for j in range(cnt):
        c = nx * lx[j] + ny * ly[j] + nz * lz[j]
        if c > 0.0:
            wc = ww[j] * c
            num += wc * yy[j]
            den += wc * c
    return num, den


@njit(**_JIT)
def lobe_fit(y, w, L, normal, steps, iterations):
    """:func:`.lobe.refine` at the angular ``steps`` (radians) then :func:`.lobe.polish` with
    ``iterations`` closed-form steps. Returns ``(normal (P, 3), k (P,), E (P,), total (P,))``
    with ``total = sum w y^2`` (so ``E / total`` is the relative residual)."""
    P, m = y.shape
    out_n = np.empty((P, 3))
    out_k = np.zeros(P)
    out_E = np.zeros(P)
    out_T = np.zeros(P)
    yy = np.empty(m)
    ww = np.empty(m)
    lx = np.empty(m)
    ly = np.empty(m)
    lz = np.empty(m)
    for p in range(P):
        cnt = 0
        total = 0.0
        for i in range(m):
            if w[p, i] > 0:
                yy[cnt] = y[p, i]
                ww[cnt] = w[p, i]
                lx[cnt] = L[i, 0]
                ly[cnt] = L[i, 1]
                lz[cnt] = L[i, 2]
                total += ww[cnt] * yy[cnt] * yy[cnt]
                cnt += 1
        nx, ny, nz = normal[p, 0], normal[p, 1], normal[p, 2]
        num, den = _score(yy, ww, lx, ly, lz, cnt, nx, ny, nz)
        best = num * num / den if (num > 0 and den > 0) else 0.0
        # -- direct search refinement: 8 neighbours per step
        for step in steps:
            ax, ay, az, bx, by, bz = frame_from_z_scalar(nx, ny, nz)
            cs, sn = math.cos(step), math.sin(step)
            cx, cy, cz = nx, ny, nz
            for q in range(8):
                ang = q * (math.pi / 4.0)
                ca, sa = math.cos(ang) * sn, math.sin(ang) * sn
                tx = cs * cx + ca * ax + sa * bx
                ty = cs * cy + ca * ay + sa * by
                tz = cs * cz + ca * az + sa * bz
                tn = math.sqrt(tx * tx + ty * ty + tz * tz)
                tx, ty, tz = tx / tn, ty / tn, tz / tn
                num, den = _score(yy, ww, lx, ly, lz, cnt, tx, ty, tz)
                sc = num * num / den if (num > 0 and den > 0) else 0.0
                if sc > best:
                    best = sc
                    nx, ny, nz = tx, ty, tz
        E = total - best
        # -- closed-form Gauss-Newton steps on the active set
        for _ in range(iterations):
            m00 = m11 = m22 = m01 = m02 = m12 = 0.0
            r0 = r1 = r2 = 0.0
            for j in range(cnt):
                c = nx * lx[j] + ny * ly[j] + nz * lz[j]
                if c > 0.0:
                    wj = ww[j]
                    m00 += wj * lx[j] * lx[j]
                    m11 += wj * ly[j] * ly[j]
                    m22 += wj * lz[j] * lz[j]
                    m01 += wj * lx[j] * ly[j]
                    m02 += wj * lx[j] * lz[j]
                    m12 += wj * ly[j] * lz[j]
                    wy = wj * yy[j]
                    r0 += wy * lx[j]
                    r1 += wy * ly[j]
                    r2 += wy * lz[j]
            c00 = m11 * m22 - m12 * m12
            c01 = m02 * m12 - m01 * m22
            c02 = m01 * m12 - m02 * m11
            det = m00 * c00 + m01 * c01 + m02 * c02
            tr = m00 + m11 + m22
            if not (det > 1e-9 * tr * tr * tr) or tr <= 0:
                break
            c11 = m00 * m22 - m02 * m02
            c12 = m01 * m02 - m00 * m12
            c22 = m00 * m11 - m01 * m01
            b0 = (c00 * r0 + c01 * r1 + c02 * r2) / det
            b1 = (c01 * r0 + c11 * r1 + c12 * r2) / det
            b2 = (c02 * r0 + c12 * r1 + c22 * r2) / det
            bn = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
            if bn <= 0:
                break
            tx, ty, tz = b0 / bn, b1 / bn, b2 / bn
            num, den = _score(yy, ww, lx, ly, lz, cnt, tx, ty, tz)
            sc = num * num / den if (num > 0 and den > 0) else 0.0
            if total - sc < E:
                E = total - sc
                best = sc
                nx, ny, nz = tx, ty, tz
            else:
                break
        num, den = _score(yy, ww, lx, ly, lz, cnt, nx, ny, nz)
        out_n[p, 0], out_n[p, 1], out_n[p, 2] = nx, ny, nz
        out_k[p] = max(num, 0.0) / den if den > 0 else 0.0
        out_E[p] = total - (num * num / den if (num > 0 and den > 0) else 0.0)
        out_T[p] = total
    return out_n, out_k, out_E, out_T


@njit(**_JIT)
def _specular(nx, ny, nz, vx, vy, vz, lx, ly, lz, m, rho, eta):
    """:func:`lightstage.core.brdf.specular_radiance` for one light."""
    if rho <= 0.0:
        return 0.0
    gf, nh = _specular_geometry(nx, ny, nz, vx, vy, vz, lx, ly, lz, eta)
    if gf <= 0.0:
        return 0.0
    return rho * gf * beckmann(nh, m)


@njit(**_JIT)
def _specular_geometry(nx, ny, nz, vx, vy, vz, lx, ly, lz, eta):
    """The parts of :func:`_specular` that do not depend on the roughness:
    ``(G F / (4 n.v), n.h)``; ``G F = 0`` where the lobe is 0."""
    nl = nx * lx + ny * ly + nz * lz
    nv = nx * vx + ny * vy + nz * vz
    if nl <= 0.0 or nv <= 0.0:
        return 0.0, 0.0
    hx, hy, hz = vx + lx, vy + ly, vz + lz
    hn = math.sqrt(hx * hx + hy * hy + hz * hz)
    if hn < 1e-30:
        return 0.0, 0.0
    hx, hy, hz = hx / hn, hy / hn, hz / hn
    nh = nx * hx + ny * hy + nz * hz
    if nh <= 0.0:
        return 0.0, 0.0
    vh = vx * hx + vy * hy + vz * hz
    G = vgroove_g(nh, nv, nl, vh)
    F = fresnel(vh, eta)
    return G * F / (4.0 * max(nv, 1e-4)), nh


@njit(**_JIT)
def fit_lobe(S, L, solid_angles, normal, views, eta, lobe_fraction, max_half_angle,
             min_samples, default_m, m_lo, m_hi):
    """:func:`.specular.fit_lobe`. Returns ``(m, rho_s, fitted)``."""
    P, n = S.shape
    out_m = np.full(P, default_m)
    out_rho = np.zeros(P)
    out_fit = np.zeros(P, np.bool_)
    cos_max = math.cos(max_half_angle)
    for p in range(P):
        peak = 0.0
        for i in range(n):
            if S[p, i] > peak:
                peak = S[p, i]
        if peak <= 0.0:
            continue
        nx, ny, nz = normal[p, 0], normal[p, 1], normal[p, 2]
        vx, vy, vz = views[p, 0], views[p, 1], views[p, 2]
        nv = min(max(nx * vx + ny * vy + nz * vz, 1e-3), 1.0)
        W = Wx = Wy = Wxx = Wxy = 0.0
        cnt = 0
        for i in range(n):
            Si = S[p, i]
            if not (Si > lobe_fraction * peak and Si > 0.0):
                continue
            lx, ly, lz = L[i, 0], L[i, 1], L[i, 2]
            nl = nx * lx + ny * ly + nz * lz
            if nl <= 0.0:
                continue
            hx, hy, hz = vx + lx, vy + ly, vz + lz
            hn = math.sqrt(hx * hx + hy * hy + hz * hz)
            if hn < 1e-30:
                continue
            hx, hy, hz = hx / hn, hy / hn, hz / hn
            nh = nx * hx + ny * hy + nz * hz
            if nh <= cos_max:
                continue
            vh = vx * hx + vy * hy + vz * hz
            G = vgroove_g(nh, nv, nl, vh)
            if G <= 1e-3:
                continue
            F = fresnel(vh, eta)
            ch = min(max(nh, 1e-3), 1.0)
            x = (1.0 - ch * ch) / (ch * ch)
            yv = math.log(Si * 4.0 * nv * ch ** 4 / (G * F))
            wi = Si * solid_angles[i]
            W += wi
            Wx += wi * x
            Wy += wi * yv
            Wxx += wi * x * x
            Wxy += wi * x * yv
            cnt += 1
        det = W * Wxx - Wx * Wx
        if cnt < min_samples or not (det > 1e-12 * W * Wxx):
            continue
        slope = (W * Wxy - Wx * Wy) / det
        if slope >= 0.0:
            continue
        icpt = (Wy - slope * Wx) / W
        mm = min(max(math.sqrt(-1.0 / slope), m_lo), m_hi)
        out_m[p] = mm
        out_rho[p] = math.pi * mm * mm * math.exp(icpt)
        out_fit[p] = True
    return out_m, out_rho, out_fit


@njit(**_JIT)
def ramp_moments(Rs, w_sub, Ls, normal, views, s, m_soft, m_hard, rho, eta, ratio_soft,
                 ratio_hard, u_in, have_u, hard, degree, min_values):
    """The ramp fit's samples and moments (``functions._ramp_moments`` followed by
    :meth:`.ramp.RampMoments.of`), for the down-weighted set and, with ``hard``, the strict
    set in the same pass. Returns ``(u, soft, hard)`` with each set a tuple ``(mu, nu, tau,
    psi_ref, weight, n_eff, c_span)``."""
    P, r, _ = Rs.shape
    K = degree
    u_out = np.empty((P, 3))
    mu = np.zeros((2, P, 2 * K + 1))
    nu = np.zeros((2, P, K + 1))
    tau = np.zeros((2, P))
    psi_ref = np.zeros((2, P))
    W = np.zeros((2, P))
    n_eff = np.zeros((2, P))
    c_span = np.zeros((2, P))
    cbuf = np.empty(r)
    om = np.empty((2, r))
    psib = np.empty(r)
    relb = np.empty(r)
    rbuf = np.empty(r)
    xb = np.empty(r)
    od = np.empty(r)
    t0 = np.empty(r)
    t1 = np.empty(r)
    for p in range(P):
        nx, ny, nz = normal[p, 0], normal[p, 1], normal[p, 2]
        vx, vy, vz = views[p, 0], views[p, 1], views[p, 2]
        cos_r = min(max(nx * vx + ny * vy + nz * vz, 0.0), 1.0)
        ux = uy = uz = 0.0
        nrel = 0
        for i in range(r):
            r0, r1, r2 = Rs[p, i, 0], Rs[p, i, 1], Rs[p, i, 2]
            mag = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
            lx, ly, lz = Ls[i, 0], Ls[i, 1], Ls[i, 2]
            ci = min(max(nx * lx + ny * ly + nz * lz, 0.0), 1.0)
            cbuf[i] = ci * cos_r
            base = w_sub[p, i] * mag
            rs = r0 * s[0] + r1 * s[1] + r2 * s[2]
            if base > 0.0 and rs > 1e-30:
                gf, nh = _specular_geometry(nx, ny, nz, vx, vy, vz, lx, ly, lz, eta)
                pred = rho[p] * gf * beckmann(nh, m_soft[p])
                relb[i] = pred / max(mag, 1e-30)
                nrel += 1
                om[0, i] = base
                if hard:
                    pred_h = rho[p] * gf * beckmann(nh, m_hard[p])
                    om[1, i] = base if pred_h < ratio_hard * max(mag, 1e-30) else 0.0
                else:
                    om[1, i] = 0.0
            else:
                om[0, i] = 0.0
                om[1, i] = 0.0
                relb[i] = -1.0
        # down-weight the values the lobe reaches: 1 / (1 + (rel / ratio)^8), the ratio raised
        # where fewer than min(min_values, max(8, 20% of the lit values)) lie below it
        # (frontal views: the lobe's tails reach everything)
        ratio = ratio_soft
        if nrel > 0:
            cnt = 0
            for i in range(r):
                if relb[i] >= 0.0:
                    rbuf[cnt] = relb[i]
                    cnt += 1
            need = min(max(int(0.2 * cnt), 8), min_values)
            if cnt > need:
                kth = np.partition(rbuf[:cnt], need - 1)[need - 1]
                ratio = max(ratio, kth)
            elif cnt > 0:
                ratio = max(ratio, np.max(rbuf[:cnt]))
        for i in range(r):
            if relb[i] >= 0.0:
                q8 = (relb[i] / ratio) ** 8
                om[0, i] = om[0, i] / (1.0 + q8)
        for i in range(r):
            r0, r1, r2 = Rs[p, i, 0], Rs[p, i, 1], Rs[p, i, 2]
            rs = r0 * s[0] + r1 * s[1] + r2 * s[2]
            if not have_u:
                ux += om[0, i] * (r0 - rs * s[0])
                uy += om[0, i] * (r1 - rs * s[1])
                uz += om[0, i] * (r2 - rs * s[2])
        if have_u:
            ux, uy, uz = u_in[p, 0], u_in[p, 1], u_in[p, 2]
        else:
            us = ux * s[0] + uy * s[1] + uz * s[2]
            ux, uy, uz = ux - us * s[0], uy - us * s[1], uz - us * s[2]
            un = math.sqrt(ux * ux + uy * uy + uz * uz)
            if un > 1e-300:
                ux, uy, uz = ux / un, uy / un, uz / un
        u_out[p, 0], u_out[p, 1], u_out[p, 2] = ux, uy, uz
        for i in range(r):
            # the arc coordinate t = tan(psi) and the weight factor cos^4(psi)
            r0, r1, r2 = Rs[p, i, 0], Rs[p, i, 1], Rs[p, i, 2]
            a_s = r0 * s[0] + r1 * s[1] + r2 * s[2]
            a_u = r0 * ux + r1 * uy + r2 * uz
            if a_s > 1e-30:
                psib[i] = a_u / a_s
                c2 = a_s * a_s / (a_s * a_s + a_u * a_u)
                om[0, i] *= c2 * c2
                om[1, i] *= c2 * c2
            else:
                psib[i] = 0.0
                om[0, i] = 0.0
                om[1, i] = 0.0
        for i in range(r):
            xb[i] = 2.0 * min(max(cbuf[i], 0.0), 1.0) - 1.0
        for q in range(2 if hard else 1):
            Wq = 0.0
            W2 = 0.0
            Wp = 0.0
            Wc = 0.0
            for i in range(r):
                o = om[q, i]
                Wq += o
                W2 += o * o
                Wp += o * psib[i]
                Wc += o * cbuf[i]
            if Wq <= 0.0:
                continue
            ref = Wp / Wq
            cm = Wc / Wq
            cv = 0.0
            tq = 0.0
            for i in range(r):
                o = om[q, i]
                dp = psib[i] - ref
                dc = cbuf[i] - cm
                cv += o * dc * dc
                tq += o * dp * dp
                od[i] = o * dp
                t0[i] = 1.0
                t1[i] = xb[i]
            tau[q, p] = tq
            # Chebyshev moments, one degree at a time over all samples (vectorisable)
            s_mu = 0.0
            s_nu = 0.0
            for i in range(r):
                s_mu += om[q, i]
                s_nu += od[i]
            mu[q, p, 0] = s_mu
            nu[q, p, 0] = s_nu
            for k in range(1, 2 * K + 1):
                s_mu = 0.0
                s_nu = 0.0
                for i in range(r):
                    t = t1[i]
                    s_mu += om[q, i] * t
                    s_nu += od[i] * t
                    t1[i] = 2.0 * xb[i] * t - t0[i]
                    t0[i] = t
                mu[q, p, k] = s_mu
                if k <= K:
                    nu[q, p, k] = s_nu
            psi_ref[q, p] = ref
            W[q, p] = Wq
            n_eff[q, p] = Wq * Wq / max(W2, 1e-300)
            c_span[q, p] = 2.0 * math.sqrt(max(cv / Wq, 0.0))
    return u_out, mu, nu, tau, psi_ref, W, n_eff, c_span


@njit(**_JIT)
def initial_chromaticity(R, lum, lit, low, high):
    """:func:`.separation.initial_chromaticity` (``low, high`` relative to the median lit
    luminance). Returns ``d0 (P, 3)``."""
    P, m, _ = R.shape
    out = np.empty((P, 3))
    buf = np.empty(m)
    rg = np.empty(m)
    gb = np.empty(m)
    for p in range(P):
        cnt = 0
        for i in range(m):
            if lit[p, i]:
                buf[cnt] = lum[p, i]
                cnt += 1
        if cnt == 0:
            out[p, 0] = out[p, 1] = out[p, 2] = 1.0 / math.sqrt(3.0)
            continue
        k = int(round(0.5 * (cnt - 1)))
        top = np.partition(buf[:cnt], k)[k]
        nin = 0
        for i in range(m):
            if lit[p, i] and lum[p, i] >= low * top and lum[p, i] <= high * top:
                nin += 1
        use_all = nin < 3
        j = 0
        for i in range(m):
            if lit[p, i] and (use_all or (lum[p, i] >= low * top and lum[p, i] <= high * top)):
                r = max(R[p, i, 0], 1e-12)
                g = max(R[p, i, 1], 1e-12)
                b = max(R[p, i, 2], 1e-12)
                rg[j] = r / g
                gb[j] = g / b
                j += 1
        a = _nearest_rank_median(rg[:j])
        b = _nearest_rank_median(gb[:j])
        x, y, z = a * b, b, 1.0
        nrm = math.sqrt(x * x + y * y + z * z)
        out[p, 0], out[p, 1], out[p, 2] = x / nrm, y / nrm, z / nrm
    return out


@njit(**_JIT)
def _nearest_rank_median(v):
    k = int(round(0.5 * (len(v) - 1)))
    return np.partition(v, k)[k]


@njit(**_JIT)
def ramp_solve(Mn, nun, tau, psi_ref, nodes_c, alpha0, alpha1, theta, iterations,
               fit_alpha1, alpha_lo, alpha_hi, prior_weight, prior_mean):
    """:func:`.ramp.solve` (``fit_alpha1``) or :func:`.ramp.residual` (``theta`` only) for
    candidates ``(P, C)``, with the moments in nodal form: ``Mn = Q^T M Q``, ``nun = Q^T nu``
    (so a candidate's residual is ``tau - 2 p . nun + p^T Mn p`` for its values ``p`` at the
    Chebyshev nodes). Returns ``(alpha1, theta, rss)``."""
    P, C = alpha0.shape
    N = len(nodes_c)
    out_a1 = np.empty((P, C))
    out_th = np.empty((P, C))
    out_rss = np.empty((P, C))
    psi = np.empty(N)
    b1 = np.empty(N)
    b2 = np.empty(N)
    Mp = np.empty(N)
    Mb1 = np.empty(N)
    Mb2 = np.empty(N)
    for p in range(P):
        ref = psi_ref[p]
        for q in range(C):
            a0 = alpha0[p, q]
            a1 = alpha1[p, q]
            th = theta[p, q]
            for it in range(iterations + 1):
                ct, st = math.cos(th), math.sin(th)
                for j in range(N):
                    c = nodes_c[j]
                    f = a0 * c + a1 * (1.0 - c)
                    opf = max(1.0 + f, 1e-6)
                    g = f / opf
                    den = max(ct - g, 1e-6)
                    psi[j] = st / den - ref
                    qq = den * den
                    b1[j] = (1.0 - g * ct) / qq
                    b2[j] = st / qq / (opf * opf) * (1.0 - c)
                for j in range(N):
                    s0 = 0.0
                    s1 = 0.0
                    s2 = 0.0
                    for k in range(N):
                        mjk = Mn[p, j, k]
                        s0 += mjk * psi[k]
                        s1 += mjk * b1[k]
                        s2 += mjk * b2[k]
                    Mp[j] = s0
                    Mb1[j] = s1
                    Mb2[j] = s2
                if it == iterations:
                    rss = tau[p]
                    for j in range(N):
                        rss += psi[j] * (Mp[j] - 2.0 * nun[p, j])
                    out_rss[p, q] = max(rss, 0.0)
                    break
                g1 = 0.0
                g2 = 0.0
                h11 = 0.0
                h12 = 0.0
                h22 = 0.0
                for j in range(N):
                    r = nun[p, j] - Mp[j]
                    g1 += b1[j] * r
                    g2 += b2[j] * r
                    h11 += b1[j] * Mb1[j]
                    h12 += b1[j] * Mb2[j]
                    h22 += b2[j] * Mb2[j]
                if fit_alpha1:
                    h22 += prior_weight[p]
                    g2 -= prior_weight[p] * (a1 - prior_mean)
                    det = h11 * h22 - h12 * h12
                    if det > 1e-12 * h11 * h22 and det > 0:
                        s1 = (h22 * g1 - h12 * g2) / det
                        s2 = (h11 * g2 - h12 * g1) / det
                    else:
                        s1 = g1 / h11 if h11 > 0 else 0.0
                        s2 = 0.0
                    th += min(max(s1, -0.2), 0.2)
                    a1 = min(max(a1 + min(max(s2, -0.2), 0.2), alpha_lo), alpha_hi)
                else:
                    s1 = g1 / h11 if h11 > 0 else 0.0
                    th += min(max(s1, -0.2), 0.2)
            out_a1[p, q] = a1
            out_th[p, q] = th
    return out_a1, out_th, out_rss


@njit(**_JIT)
def peak_direction(S, L, solid_angles, fraction, cos_near):
    """:func:`.specular.peak_direction`. Returns ``(l_peak (P, 3), has_peak (P,))``."""
    P, m = S.shape
    out = np.zeros((P, 3))
    has = np.zeros(P, np.bool_)
    for p in range(P):
        peak = 0.0
        top = 0
        for i in range(m):
            if S[p, i] > peak:
                peak = S[p, i]
                top = i
        tx, ty, tz = L[top, 0], L[top, 1], L[top, 2]
        if peak <= 0.0:
            out[p, 0], out[p, 1], out[p, 2] = tx, ty, tz
            continue
        has[p] = True
        x = y = z = 0.0
        for i in range(m):
            if S[p, i] >= fraction * peak and L[i, 0] * tx + L[i, 1] * ty + L[i, 2] * tz > cos_near:
                wi = S[p, i] * solid_angles[i]
                x += wi * L[i, 0]
                y += wi * L[i, 1]
                z += wi * L[i, 2]
        nrm = math.sqrt(x * x + y * y + z * z)
        out[p, 0], out[p, 1], out[p, 2] = x / nrm, y / nrm, z / nrm
    return out, has


@njit(**_JIT)
def tukey_weights(y, w, L, normal, k, tukey, scale_floor):
    """The reweighting of :func:`.lobe.robust_fit`: ``w`` times Tukey's biweight of the
    residuals ``y - k max(n.l, 0)`` at ``tukey`` robust scales (``1.4826 median |r|`` over the
    weighted samples, at least ``scale_floor * k``). Returns ``(P, m)`` float32."""
    P, m = y.shape
    out = np.zeros((P, m), np.float32)
    r = np.empty(m)
    buf = np.empty(m)
    for p in range(P):
        nx, ny, nz = normal[p, 0], normal[p, 1], normal[p, 2]
        cnt = 0
        for i in range(m):
            c = max(nx * L[i, 0] + ny * L[i, 1] + nz * L[i, 2], 0.0)
            r[i] = y[p, i] - k[p] * c
            if w[p, i] > 0:
                buf[cnt] = abs(r[i])
                cnt += 1
        sigma = 0.0
        if cnt > 0:
            q = int(round(0.5 * (cnt - 1)))
            sigma = 1.4826 * np.partition(buf[:cnt], q)[q]
        sigma = max(sigma, scale_floor * k[p])
        scale = tukey * max(sigma, 1e-30)
        for i in range(m):
            u = min(max(r[i] / scale, -1.0), 1.0)
            b = 1.0 - u * u
            out[p, i] = w[p, i] * b * b
    return out


@njit(**_JIT)
def lobe_prediction(L, normal, views, m, rho, eta):
    """:func:`.specular.lobe_prediction`: ``(P, n)`` float64."""
    P = normal.shape[0]
    n = L.shape[0]
    out = np.zeros((P, n))
    for p in range(P):
        if rho[p] <= 0:
            continue
        for i in range(n):
            out[p, i] = _specular(normal[p, 0], normal[p, 1], normal[p, 2], views[p, 0],
                                  views[p, 1], views[p, 2], L[i, 0], L[i, 1], L[i, 2], m[p],
                                  rho[p], eta)
    return out
