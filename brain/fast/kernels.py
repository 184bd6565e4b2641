"""Numba kernels: PV-RNN forward pass and hand-derived backward pass (BPTT), fused matvecs.

The maths is exactly brain/model.py's (the specification); only the order differs. Every
quantity computed from one step's state S_t = [d^0_t, ..., d^{L-1}_t] goes through ONE
dense matrix M (see layout.py): rows [0, D) are step t+1's recurrent pre-activations
(W_up | W_dd | W_down blocks), rows [D, D+Z) / [D+Z, D+2Z) step t+1's prior mu / log sigma
pre-activations, rows [D+2Z, D+2Z+n_x) step t's output X_t. So step t of the forward pass is
y = c + M S_{t-1} (giving X_{t-1} too), then z_t, then h_t, d_t; one extra matvec after the
last step yields X_{T-1}. The forward matvec runs over MT (M transposed, row-padded) as
axpys and the backward over M as axpys: unit-stride inner loops of a padded length, which
LLVM vectorises without horizontal reductions. Both passes go through time with all B
sequences of a step together (stores are time-major): a slice of M then serves every
sequence while it is in L1, the tanh/exp calls run over a step's whole batch, and the
short per-latent loops over one layer's units run 4 sequences at a time. (Skipping M's
zero blocks in the backward with per-row column bounds cut its multiply-adds by a third and
measured no faster: 1.00x side by side; the dense loops were 1.03x faster.)

Backward, per step t going back in time (g* = dF/d*), D units with 1/tau per unit:
    g_rows(t) = [gpre_{t+1}, gprior_{t+1}, dX_t]           dX_t = 2 r_t (X_t - Xbar_t)
    gd_t = M^T g_rows(t);  dM += g_rows(t) S_t^T;  dc += g_rows(t)
    gh_t = gd_t (1 - d_t^2) + (1 - 1/tau) gh_{t+1};  gpre_t = gh_t / tau;  gz_t = W_zd^T gpre_t
    KL (k = w/N_z, rho = exp(-2 log sig^p), diff = mu^q - mu^p):
        gA^mu = (k diff rho + gz) (1 - mu^q^2)     gA^sig = k (sig^q^2 rho - 1) + gz sig^q eps
        gprior_mu = -k diff rho (1 - mu^p^2)      gprior_logsig = k (1 - (sig^q^2 + diff^2) rho)
        (gprior = 0 where the prior is the fixed N(0, I) of a sequence's first step)
and g_rows(-1) meets S_{-1} = the carried state d_init. dM, dc are scattered back into the
flat weight gradient (only the real blocks; zero blocks and padding are dropped).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from brain.fast.layout import (
    G_BOUT,
    G_DTOT,
    G_NX,
    G_WOUT,
    G_ZTOT,
    L_B,
    L_BP,
    L_D,
    L_DOFF,
    L_HI,
    L_LO,
    L_WP,
    L_WREC,
    L_WZD,
    L_Z,
    L_ZOFF,
)
from brain.fast.vmath import _FLAGS, vexp, vtanh

# Fast-math without `reassoc` (vmath's flags): with it LLVM may reorder a sum differently
# in different compilation contexts, and did: a kernel compiled in a process calls its
# callees' own compiled code, the same kernel loaded from numba's cache carries callees
# compiled into it, and the two computed other last bits (a resumed training run was then
# not bit-exact; tests/brain/test_sweep.py). The hot loops are vector loops over outputs
# (axpys) and explicit sum trees, which need no reassociation to vectorise.
_JIT = {"cache": True, "fastmath": _FLAGS, "nogil": True, "error_model": "numpy"}


@njit(**_JIT)
def fuse(theta, lay, glob, M, MT, c, Wz):
    """Build M (Rp, Kp), MT (Kp, Rp), c (Rp,), Wz (Z, Kp) from the flat weights theta."""
    D, Z, nx = glob[G_DTOT], glob[G_ZTOT], glob[G_NX]
    M[:] = 0.0
    c[:] = 0.0
    Wz[:] = 0.0
    for l in range(lay.shape[0]):
        dl, zl, doff, zoff = lay[l, L_D], lay[l, L_Z], lay[l, L_DOFF], lay[l, L_ZOFF]
        lo, span = lay[l, L_LO], lay[l, L_HI] - lay[l, L_LO]
        owr, ob, owz, owp, obp = (
            lay[l, L_WREC],
            lay[l, L_B],
            lay[l, L_WZD],
            lay[l, L_WP],
            lay[l, L_BP],
        )
        for i in range(dl):
            c[doff + i] = theta[ob + i]
            for k in range(span):
                M[doff + i, lo + k] = theta[owr + i * span + k]
            for j in range(zl):
                Wz[zoff + j, doff + i] = theta[owz + i * zl + j]
        for j in range(zl):
            c[D + zoff + j] = theta[obp + j]
            c[D + Z + zoff + j] = theta[obp + zl + j]
            for k in range(dl):
                M[D + zoff + j, doff + k] = theta[owp + j * dl + k]
                M[D + Z + zoff + j, doff + k] = theta[owp + (zl + j) * dl + k]
    d0, owo, obo, ro = lay[0, L_D], glob[G_WOUT], glob[G_BOUT], D + 2 * Z
    for k in range(nx):
        c[ro + k] = theta[obo + k]
        for i in range(d0):
            M[ro + k, i] = theta[owo + k * d0 + i]
    MT[:] = M.T


@njit(**_JIT)
def unfuse_grad(dM, dc, dWz, lay, glob, G):
    """Add the fused-space gradients dM, dc, dWz into the flat weight gradient G."""
    D, Z, nx = glob[G_DTOT], glob[G_ZTOT], glob[G_NX]
    for l in range(lay.shape[0]):
        dl, zl, doff, zoff = lay[l, L_D], lay[l, L_Z], lay[l, L_DOFF], lay[l, L_ZOFF]
        lo, span = lay[l, L_LO], lay[l, L_HI] - lay[l, L_LO]
        owr, ob, owz, owp, obp = (
            lay[l, L_WREC],
            lay[l, L_B],
            lay[l, L_WZD],
            lay[l, L_WP],
            lay[l, L_BP],
        )
        for i in range(dl):
            G[ob + i] += dc[doff + i]
            for k in range(span):
                G[owr + i * span + k] += dM[doff + i, lo + k]
            for j in range(zl):
                G[owz + i * zl + j] += dWz[zoff + j, doff + i]
        for j in range(zl):
            G[obp + j] += dc[D + zoff + j]
            G[obp + zl + j] += dc[D + Z + zoff + j]
            for k in range(dl):
                G[owp + j * dl + k] += dM[D + zoff + j, doff + k]
                G[owp + (zl + j) * dl + k] += dM[D + Z + zoff + j, doff + k]
    d0, owo, obo, ro = lay[0, L_D], glob[G_WOUT], glob[G_BOUT], D + 2 * Z
    for k in range(nx):
        G[obo + k] += dc[ro + k]
        for i in range(d0):
            G[owo + k * d0 + i] += dM[ro + k, i]


@njit(**_JIT)
def forward(MT, c, Wz, glob, zrows, tiu, kw_first, kw, prior_first, A_mu, A_ls, eps,
            X_tgt, rec_w, d_init, h_init, Ds, Hs, Zs, MQ, SQ, MP, RHO, Xp, Y, klq, tmp, ibuf,
            fbuf):  # fmt: skip
    """Posterior pass over steps t, all sequences b of a step together. Returns the
    reconstruction term and adds each latent's weighted KL (summed over b, t) into klq (Z,):
    F = rec + sum(klq).

    Stores for the backward pass, time-major (t, b indexed): Ds/Hs (T, B, Kp) d and h
    (padding 0); Zs, MQ, SQ, MP, RHO (T, B, Z) latent, posterior mean/sigma, prior mean,
    exp(-2 log sigma^p); Xp (T, B, n_x) outputs. d_init, h_init (B, Kp). Scratch: Y (B, Rp),
    tmp (>= B max(Kp, 2Z)), ibuf (same) int64 and fbuf = ibuf.view(float64) for the vector
    math.

    Why time-major with the sequences inside: each 4-column slice of MT is then used by all
    B sequences while it is in L1 (MT does not fit there), and the tanh/exp calls run over
    B x 80 and B x 14 values at once instead of B times over short vectors (with the
    backward's like change the training epoch went 25.8 -> 20.1 ms, benchmarks/
    bench_fast_ab.py); a window (B = 1) runs the same loops as one sequence.
    """
    B, T = A_mu.shape[0], A_mu.shape[1]
    D, Z, nx = glob[G_DTOT], glob[G_ZTOT], glob[G_NX]
    Kp, Rp = MT.shape[0], MT.shape[1]
    kq = (D + 3) // 4 * 4  # <= Kp; the padding of MT and of the states is zero
    ro = D + 2 * Z
    Z2 = 2 * Z
    rec = 0.0
    lat_in, lat_out = np.empty((2, B * Z2)), np.empty((2, B * Z2))
    for t in range(T + 1):
        dprev = d_init if t == 0 else Ds[t - 1]
        for b in range(B):
            for r in range(Rp):
                Y[b, r] = c[r]
        for k in range(0, kq, 4):  # 4 columns per pass: 4 FMAs per load/store of y
            for b in range(B):
                yb = Y[b]
                x0, x1, x2, x3 = dprev[b, k], dprev[b, k + 1], dprev[b, k + 2], dprev[b, k + 3]
                for r in range(Rp):
                    yb[r] += (
                        x0 * MT[k, r] + x1 * MT[k + 1, r] + x2 * MT[k + 2, r] + x3 * MT[k + 3, r]
                    )
        if t > 0:
            for b in range(B):
                for k in range(nx):
                    x = Y[b, ro + k]
                    Xp[t - 1, b, k] = x
                    e = x - X_tgt[b, t - 1, k]
                    rec += rec_w[b, t - 1, k] * e * e
        if t == T:
            break
        # latents of every layer and sequence at once: one vtanh over [prior mean
        # pre-activation | A_mu] and one vexp over [-2 log sigma^p | A_ls] per sequence
        first = prior_first and t == 0
        for b in range(B):
            o = b * Z2
            for q in range(Z):
                if first:  # a sequence's t = 1: prior N(0, I)
                    Y[b, D + q] = 0.0
                    Y[b, D + Z + q] = 0.0
                lat_in[0, o + q] = Y[b, D + q]
                lat_in[0, o + Z + q] = A_mu[b, t, q]
                lat_in[1, o + q] = -2.0 * Y[b, D + Z + q]
                lat_in[1, o + Z + q] = A_ls[b, t, q]
        vtanh(lat_in[0], B * Z2, lat_out[0], tmp, ibuf, fbuf)
        vexp(lat_in[1], B * Z2, lat_out[1], ibuf, fbuf)
        kt = kw_first if t == 0 else kw
        for b in range(B):
            o = b * Z2
            yb = Y[b]
            mq, sq, mp, rho = MQ[t, b], SQ[t, b], MP[t, b], RHO[t, b]
            for q in range(Z):
                mp[q] = lat_out[0, o + q]
                mq[q] = lat_out[0, o + Z + q]
                rho[q] = lat_out[1, o + q]
                sq[q] = lat_out[1, o + Z + q]
            for q in range(Z):
                s, lp = A_ls[b, t, q], yb[D + Z + q]
                zq = mq[q] + sq[q] * eps[b, t, q]
                Zs[t, b, q] = zq
                diff = mq[q] - mp[q]
                klv = lp - s + 0.5 * (sq[q] * sq[q] + diff * diff) * rho[q] - 0.5
                klq[q] += kt[q] * klv
        # y += W_zd z per latent over its layer's units, 4 sequences per pass (as backward)
        for q in range(Z):
            lo, hi = zrows[q, 0], zrows[q, 1]
            wq = Wz[q, lo:hi]
            b0 = 0
            while b0 + 4 <= B:
                z0, z1, z2, z3 = Zs[t, b0, q], Zs[t, b0 + 1, q], Zs[t, b0 + 2, q], Zs[t, b0 + 3, q]
                y0, y1 = Y[b0, lo:hi], Y[b0 + 1, lo:hi]
                y2, y3 = Y[b0 + 2, lo:hi], Y[b0 + 3, lo:hi]
                for i in range(hi - lo):
                    w = wq[i]
                    y0[i] += z0 * w
                    y1[i] += z1 * w
                    y2[i] += z2 * w
                    y3[i] += z3 * w
                b0 += 4
            for b in range(b0, B):
                zq, yq = Zs[t, b, q], Y[b, lo:hi]
                for i in range(hi - lo):
                    yq[i] += zq * wq[i]
        for b in range(B):
            yb = Y[b]
            hprev = h_init[b] if t == 0 else Hs[t - 1, b]
            hcur = Hs[t, b]
            for i in range(D):
                hcur[i] = (1.0 - tiu[i]) * hprev[i] + tiu[i] * yb[i]
        # d = tanh(h) of the whole (B, Kp) block: the padding of h is 0 and stays 0
        vtanh(Hs[t].reshape(B * Kp), B * Kp, Ds[t].reshape(B * Kp), tmp, ibuf, fbuf)
    return rec


@njit(**_JIT)
def backward(M, Wz, glob, zrows, tiu, kw_first, kw, prior_first, A_mu, eps, X_tgt, rec_w,
             d_init, Ds, Zs, MQ, SQ, MP, RHO, Xp, dM, dc, dWz, gA_mu, gA_ls, G, GD,
             carry):  # fmt: skip
    """BPTT through the pass `forward` stored (time-major stores, as there). Writes gA_mu,
    gA_ls (B, T, Z) and adds the fused weight gradients into dM (Rp, Kp), dc (Rp,), dWz
    (Z, Kp) (caller zeroes them); empty dM (0 rows) skips every weight gradient (frozen
    weights, inference). G (B, Rp), GD, carry (B, Kp) are scratch (only the small GZ is
    allocated here).
    All B sequences go back through a step together, as in forward: each 4-row slice of M
    serves every sequence from L1, and dM += G_t^T S_t is a rank-B update per step applied
    4 sequences at a time (4 FMAs per load/store of dM)."""
    B, T = A_mu.shape[0], A_mu.shape[1]
    D, Z, nx = glob[G_DTOT], glob[G_ZTOT], glob[G_NX]
    Kp = M.shape[1]
    want_w = dM.shape[0] > 0  # a runtime flag, not a literal: one compiled specialisation
    ro = D + 2 * Z
    rq = (ro + nx + 3) // 4 * 4  # <= Rp; padding rows of G stay zero
    carry[:] = 0.0
    G[:] = 0.0
    GZ = np.empty((B, Z))  # dF/dz of the step, per sequence
    for b in range(B):
        for k in range(nx):
            G[b, ro + k] = 2.0 * rec_w[b, T - 1, k] * (Xp[T - 1, b, k] - X_tgt[b, T - 1, k])
    for t in range(T - 1, -2, -1):
        dt = d_init if t < 0 else Ds[t]
        if want_w:
            for b in range(B):
                for r in range(rq):
                    dc[r] += G[b, r]
            b0 = 0
            while b0 + 4 <= B:
                s0, s1, s2, s3 = dt[b0], dt[b0 + 1], dt[b0 + 2], dt[b0 + 3]
                for r in range(rq):
                    g0, g1, g2, g3 = G[b0, r], G[b0 + 1, r], G[b0 + 2, r], G[b0 + 3, r]
                    dr = dM[r]
                    for k in range(Kp):
                        dr[k] += g0 * s0[k] + g1 * s1[k] + g2 * s2[k] + g3 * s3[k]
                b0 += 4
            for b in range(b0, B):  # the last B mod 4 sequences, one at a time
                sb = dt[b]
                for r in range(rq):
                    gr = G[b, r]
                    dr = dM[r]
                    for k in range(Kp):
                        dr[k] += gr * sb[k]
        if t < 0:
            break
        GD[:] = 0.0
        for r in range(0, rq, 4):  # 4 rows per pass, as in forward
            m0, m1, m2, m3 = M[r], M[r + 1], M[r + 2], M[r + 3]
            for b in range(B):
                g0, g1, g2, g3 = G[b, r], G[b, r + 1], G[b, r + 2], G[b, r + 3]
                if g0 == 0.0 and g1 == 0.0 and g2 == 0.0 and g3 == 0.0:
                    continue  # e.g. unobserved output dims
                gdb = GD[b]
                for k in range(Kp):
                    gdb[k] += g0 * m0[k] + g1 * m1[k] + g2 * m2[k] + g3 * m3[k]
        for b in range(B):
            gb, gdb, cb, db = G[b], GD[b], carry[b], dt[b]
            for i in range(D):
                x = db[i]
                gh = gdb[i] * (1.0 - x * x) + cb[i]
                cb[i] = (1.0 - tiu[i]) * gh
                gb[i] = tiu[i] * gh
        # gz = W_zd^T gpre and dW_zd += gpre z^T per latent, 4 sequences per pass: short
        # loops over one layer's units, whose setup (not their few FMAs) had cost ~4 ms an
        # epoch when run once per sequence and latent
        for q in range(Z):
            lo, hi = zrows[q, 0], zrows[q, 1]
            wq = Wz[q, lo:hi]
            dq = dWz[q, lo:hi] if want_w else wq  # (not written when not want_w)
            b0 = 0
            while b0 + 4 <= B:
                g0, g1 = G[b0, lo:hi], G[b0 + 1, lo:hi]
                g2, g3 = G[b0 + 2, lo:hi], G[b0 + 3, lo:hi]
                a0 = a1 = a2 = a3 = 0.0
                for i in range(hi - lo):
                    w = wq[i]
                    a0 += g0[i] * w
                    a1 += g1[i] * w
                    a2 += g2[i] * w
                    a3 += g3[i] * w
                GZ[b0, q], GZ[b0 + 1, q], GZ[b0 + 2, q], GZ[b0 + 3, q] = a0, a1, a2, a3
                if want_w:
                    z0, z1 = Zs[t, b0, q], Zs[t, b0 + 1, q]
                    z2, z3 = Zs[t, b0 + 2, q], Zs[t, b0 + 3, q]
                    for i in range(hi - lo):
                        dq[i] += z0 * g0[i] + z1 * g1[i] + z2 * g2[i] + z3 * g3[i]
                b0 += 4
            for b in range(b0, B):
                gq = G[b, lo:hi]
                a = 0.0
                for i in range(hi - lo):
                    a += gq[i] * wq[i]
                GZ[b, q] = a
                if want_w:
                    zq = Zs[t, b, q]
                    for i in range(hi - lo):
                        dq[i] += zq * gq[i]
        fixed = prior_first and t == 0
        kt = kw_first if t == 0 else kw
        for b in range(B):
            gb = G[b]
            for q in range(Z):
                gz, k_ = GZ[b, q], kt[q]
                mq, sq, mp, rho = MQ[t, b, q], SQ[t, b, q], MP[t, b, q], RHO[t, b, q]
                diff = mq - mp
                gA_mu[b, t, q] = (k_ * diff * rho + gz) * (1.0 - mq * mq)
                gA_ls[b, t, q] = k_ * (sq * sq * rho - 1.0) + gz * sq * eps[b, t, q]
                if fixed:
                    gb[D + q], gb[D + Z + q] = 0.0, 0.0
                else:
                    gb[D + q] = -k_ * diff * rho * (1.0 - mp * mp)
                    gb[D + Z + q] = k_ * (1.0 - (sq * sq + diff * diff) * rho)
            for k in range(nx):
                if t > 0:
                    gb[ro + k] = 2.0 * rec_w[b, t - 1, k] * (Xp[t - 1, b, k] - X_tgt[b, t - 1, k])
                else:
                    gb[ro + k] = 0.0


@njit(**_JIT)
def adam(p, g, m, v, step, lr, beta1, beta2, eps):
    """torch.optim.Adam's update (no weight decay, not amsgrad), in place, same formula:
    p -= (lr / (1 - b1^n)) * m / (sqrt(v) / sqrt(1 - b2^n) + eps). All arrays 1-D."""
    bc1 = 1.0 - beta1**step
    bc2s = math.sqrt(1.0 - beta2**step)
    sz = lr / bc1
    for i in range(p.size):
        gi = g[i]
        mi = beta1 * m[i] + (1.0 - beta1) * gi
        vi = beta2 * v[i] + (1.0 - beta2) * gi * gi
        m[i] = mi
        v[i] = vi
        p[i] -= sz * mi / (math.sqrt(vi) / bc2s + eps)
