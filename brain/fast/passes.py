"""Compiled single passes of the sliding window, so a fast inference step never enters torch:
the final posterior pass over the window (its outputs, F parts and end state), the state
carried past steps that slide out, and the prior rollout (prediction ahead; the q = p start
of new steps). Same maths as PVRNN.forward / free_energy / PVRNN.prior_rollout.

Arguments as in loops.py; d_init, h_init (B, Kp) padded states; outputs are written into
caller-provided arrays (h_out, d_out (B, Kp) hold the state after the last step).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from brain.fast.kernels import _JIT, forward, fuse
from brain.fast.layout import G_DTOT, G_NX, G_ZTOT
from brain.fast.loops import _scratch


@njit(**_JIT)
def posterior_pass(
    theta, lay, glob, zrows, tiu, kw_first, kw, kw_raw, prior_first, A_mu, A_ls, eps,
    X_tgt, rec_w, d_init, h_init, Xo, MQo, SQo, MPo, SPo, klq, klraw, h_out, d_out,
):  # fmt: skip
    """free_energy's pass: returns rec; klq (Z,) the weighted KL per latent (w1 at a
    sequence's first step), klraw (Z,) the same with weights kw_raw = 1/N_z at every step.
    Xo (B, T, n_x), MQo/SQo/MPo/SPo (B, T, Z) the outputs, posterior and prior per step."""
    B, T = A_mu.shape[0], A_mu.shape[1]
    fz, grads, st, vec, vm = _scratch(glob, B, T)
    M, MT, c, Wz = fz
    Ds, Hs, Zs, MQ, SQ, MP, RHO, Xp = st
    y = vec[0]
    tmp, ib, fb = vm
    fuse(theta, lay, glob, M, MT, c, Wz)
    klq[:] = 0.0
    klraw[:] = 0.0
    # twice (~0.1 ms each for a window of 70): once per KL weighting, both of the same pass
    forward(
        MT, c, Wz, glob, zrows, tiu, kw_raw, kw_raw, prior_first, A_mu, A_ls, eps,
        X_tgt, rec_w, d_init, h_init, Ds, Hs, Zs, MQ, SQ, MP, RHO, Xp, y, klraw, tmp, ib, fb,
    )  # fmt: skip
    rec = forward(
        MT, c, Wz, glob, zrows, tiu, kw_first, kw, prior_first, A_mu, A_ls, eps,
        X_tgt, rec_w, d_init, h_init, Ds, Hs, Zs, MQ, SQ, MP, RHO, Xp, y, klq, tmp, ib, fb,
    )  # fmt: skip
    for b in range(B):  # the stores are time-major (T, B, .)
        for t in range(T):
            Xo[b, t] = Xp[t, b]
            MQo[b, t] = MQ[t, b]
            SQo[b, t] = SQ[t, b]
            MPo[b, t] = MP[t, b]
            for q in range(RHO.shape[2]):
                SPo[b, t, q] = 1.0 / math.sqrt(RHO[t, b, q])  # RHO = sigma_p^-2
        h_out[b] = Hs[T - 1, b]
        d_out[b] = Ds[T - 1, b]
    return rec


@njit(**_JIT)
def prior_pass(theta, lay, glob, zrows, tiu, prior_first, eps, d_init, h_init, Xo, MPo, LPo,
               h_out, d_out):  # fmt: skip
    """PVRNN.prior_rollout: z = mu^p + sigma^p eps from the carried state (prior_first: step
    0 is a sequence's t = 1, N(0, I)). Writes Xo (B, T, n_x), MPo/LPo (B, T, Z) the prior
    mean and log sigma per step. Plain dot products: a rollout is a few steps long."""
    B, T = eps.shape[0], eps.shape[1]
    D, Z, nx = glob[G_DTOT], glob[G_ZTOT], glob[G_NX]
    Kp = d_init.shape[1]
    Rp = (D + 2 * Z + nx + 15) // 16 * 16
    M, MT, c, Wz = np.zeros((Rp, Kp)), np.zeros((Kp, Rp)), np.zeros(Rp), np.zeros((Z, Kp))
    fuse(theta, lay, glob, M, MT, c, Wz)
    ro = D + 2 * Z
    y, s, h = np.zeros(Rp), np.zeros(Kp), np.zeros(Kp)
    for b in range(B):
        s[:] = d_init[b]
        h[:] = h_init[b]
        for t in range(T + 1):
            for r in range(ro + nx):
                acc = c[r]
                for k in range(D):
                    acc += M[r, k] * s[k]
                y[r] = acc
            if t > 0:
                for k in range(nx):
                    Xo[b, t - 1, k] = y[ro + k]
            if t == T:
                break
            first = prior_first and t == 0
            for q in range(Z):
                mp = 0.0 if first else math.tanh(y[D + q])
                lp = 0.0 if first else y[D + Z + q]
                MPo[b, t, q] = mp
                LPo[b, t, q] = lp
                zq = mp + math.exp(lp) * eps[b, t, q]
                for i in range(zrows[q, 0], zrows[q, 1]):
                    y[i] += zq * Wz[q, i]
            for i in range(D):
                h[i] = (1.0 - tiu[i]) * h[i] + tiu[i] * y[i]
                s[i] = math.tanh(h[i])
        h_out[b] = h
        d_out[b] = s
