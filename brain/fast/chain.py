"""Window inference kernels with only the state recurrence inside the time loop, float32 or
float64 (the dtype of the arrays passed in: numba compiles one specialisation per dtype).

Same maths as kernels.forward / kernels.backward (the float64 kernels, checked against the
torch reference) in another order. What must run step after step is the recurrence
h_t = (1 - 1/tau) h_{t-1} + (W_rec d_{t-1} + b + W_zd z_t) / tau, d_t = tanh(h_t) going
forward, and its transpose going back. Everything else depends on the state only as an
output and runs over the whole window at once, outside the time loop:

- z_t = tanh(A^mu_t) + exp(A^sig_t) eps_t does not depend on the state: it is computed for all
  t first and stored in the padding columns of the state rows (S_t = [d_{t-1} | z_t], width
  Kc = pad(D + Z)), so W_zd z_t is four more columns of the one matvec per step (the fused
  matrix Mc has W_zd in those columns of its recurrent rows and zeros in its other rows);
- the prior's tanh/exp, the KL, the reconstruction error and (going back) the prior's and the
  output's gradients are vector loops over T x Z and T x n_x values after / before the loop;
- the backward's matvec Mc^T g yields dF/dz_t in those same columns, so the A gradients are
  one vector loop at the end.

Per step: one (Rp x Kc) matvec, the leaky update and one tanh of D values forward; one
matvec and the tanh' update back (kernels.py had, per step, a dozen short per-latent loops
and tanh/exp calls on 14 values, a third of its time at B = 1).

Stores, time-major (s indexes the state rows, s = 0..T; B sequences inside):
    S (T+1, B, Kc)   [d_{s-1} | z_s]      (d_{-1} = d_init, z_T = 0)
    Y (T+1, B, Rp)   Mc S_s + c = [pre_s | prior pre-activations of step s | X_{s-1}]
    G (T+1, B, Rp)   dF/dY_s = [gpre_s | gprior_s | dX_{s-1}]

Training (chain_train_epoch) runs the same two passes over B sequences and then the weight
gradient from the stores: dMc = sum_s G_s^T S_s, the z and constant-1 columns giving dW_zd
and the biases, so no weight gradient work is left inside the time loop.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from brain.fast.kernels import _JIT, adam, fuse, unfuse_grad
from brain.fast.layout import G_DTOT, G_NX, G_ZTOT, PAD
from brain.fast.vmath import gexp, gtanh, gtanh1, int_view


@njit(**_JIT, inline="always")
def _dot16(x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, xa, xb, xc, xd, xe, xf, m, j):
    """sum_i x_i m[i, j] over a pass's 16 rows of m, as a balanced tree (four chains of
    four products: the order the passes' sums are defined in)."""
    return (
        ((x0 * m[0, j] + x1 * m[1, j]) + (x2 * m[2, j] + x3 * m[3, j]))
        + ((x4 * m[4, j] + x5 * m[5, j]) + (x6 * m[6, j] + x7 * m[7, j]))
    ) + (
        ((x8 * m[8, j] + x9 * m[9, j]) + (xa * m[10, j] + xb * m[11, j]))
        + ((xc * m[12, j] + xd * m[13, j]) + (xe * m[14, j] + xf * m[15, j]))
    )


@njit(**_JIT)
def chain_dims(glob):
    """(Dv, Kc, Rp): units D rounded up to 8 (so the per-unit loops have no scalar
    remainder), state columns pad(Dv + Z + 1) (d, z, a constant 1 for the biases) and fused
    rows pad(Dv + 2Z + n_x)."""
    D, Z, nx = glob[G_DTOT], glob[G_ZTOT], glob[G_NX]
    Dv = (D + 7) // 8 * 8
    return Dv, (Dv + Z + 1 + PAD - 1) // PAD * PAD, (Dv + 2 * Z + nx + PAD - 1) // PAD * PAD


@njit(**_JIT)
def chain_fuse(theta, lay, glob, like):
    """Mc (Rp, Kc), McT (Kc, Rp), c (Rp,) in like's dtype, from the float64 fused matrix:
    kernels.fuse's M with its rows from D on moved down to Dv (rows [D, Dv) and columns
    [D, Dv) are zero padding) and W_zd in columns [Dv, Dv + Z) of the recurrent rows."""
    D, Z, nx = glob[G_DTOT], glob[G_ZTOT], glob[G_NX]
    Kp = (D + PAD - 1) // PAD * PAD
    Dv, Kc, Rp = chain_dims(glob)
    M, MT, c, Wz = np.zeros((Rp, Kp)), np.zeros((Kp, Rp)), np.zeros(Rp), np.zeros((Z, Kp))
    fuse(theta, lay, glob, M, MT, c, Wz)
    Mc, cc = np.zeros((Rp, Kc), dtype=like.dtype), np.zeros(Rp, dtype=like.dtype)
    for r in range(D + 2 * Z + nx):
        rv = r if r < D else r - D + Dv
        cc[rv] = c[r]
        for k in range(D):
            Mc[rv, k] = M[r, k]
    for q in range(Z):
        for i in range(D):
            Mc[i, Dv + q] = Wz[q, i]
    for r in range(Rp):  # the biases as the column that meets S's constant 1
        Mc[r, Dv + Z] = cc[r]
    McT = np.ascontiguousarray(Mc.T)
    return Mc, McT, cc


@njit(**_JIT)
def chain_scratch(glob, B, T, like):
    """Stores and scratch of one window pass (see the module docstring), in like's dtype."""
    Z = glob[G_ZTOT]
    Dv, Kc, Rp = chain_dims(glob)
    dt = like.dtype
    S = np.zeros((T + 1, B, Kc), dt)
    Y, G = np.zeros((T + 1, B, Rp), dt), np.zeros((T + 1, B, Rp), dt)
    n = B * T * Z
    lat = np.zeros((6, n), dt)  # MQ, SQ, MP, RHO, GZ and a gather buffer, each (B, T, Z)
    h, carry = np.zeros((B, Kc), dt), np.zeros((B, Kc), dt)
    # the matvecs' two accumulators (passes alternate between them): forward y, backward gS
    acc_y, acc_g = np.zeros((B, Rp), dt), np.zeros((2, B, Kc), dt)
    nv = max(n, B * Kc)
    vm = np.zeros((2, nv), dt)  # vmath scratch
    return S, Y, G, lat, h, acc_y, acc_g, carry, vm


@njit(**_JIT)
def chain_forward(Mc, McT, c, glob, tiu, kw_first, kw, prior_first, A_mu, A_ls, eps, X_tgt,
                  rec_w, d_init, h_init, scratch, klq):  # fmt: skip
    """Posterior pass: returns the reconstruction term, adds each latent's weighted KL into
    klq (Z,), leaves the stores in scratch for chain_backward. d/h_init (B, >= D)."""
    S, Y, G, lat, h, acc_y, _, carry, vm = scratch
    B, T, Z = A_mu.shape[0], A_mu.shape[1], A_mu.shape[2]
    D, nx = glob[G_DTOT], glob[G_NX]
    Dv, Kc, Rp = chain_dims(glob)
    kc = (Dv + Z + 1 + 15) // 16 * 16  # = Kc (PAD 16); S's columns past Dv + Z + 1 are 0
    ro = Dv + 2 * Z
    n = B * T * Z
    zero, one, two = c.dtype.type(0.0), c.dtype.type(1.0), c.dtype.type(2.0)
    half = c.dtype.type(0.5)
    MQ, SQ, MP, RHO, tmpz = lat[0], lat[1], lat[2], lat[3], lat[5]
    a_mu, a_ls = A_mu.reshape(n), A_ls.reshape(n)
    vt, vf = vm[0], vm[1]
    vi = int_view(vf)
    # The window-wide loops index (B, T, Z) views and column slices of the stores with the
    # loop variables themselves: an index computed from runtime offsets (o + q, Dv + q) may
    # be negative as far as the compiler knows and gets numba's wrap-around at every access
    # (the iterations measured 1.02x faster without it).
    MQ3, SQ3, MP3 = MQ.reshape(B, T, Z), SQ.reshape(B, T, Z), MP.reshape(B, T, Z)
    RHO3, TZ3 = RHO.reshape(B, T, Z), tmpz.reshape(B, T, Z)
    Sz, S1 = S[:, :, Dv : Dv + Z], S[:, :, Dv + Z]
    Ymu, Yls, Yout = Y[:, :, Dv : Dv + Z], Y[:, :, Dv + Z : ro], Y[:, :, ro : ro + nx]
    # the posterior and z of every step at once; z into the state rows' z columns
    gtanh(a_mu, n, MQ, vt, vi, vf)
    gexp(a_ls, n, SQ, vi, vf)
    for b in range(B):
        for t in range(T):
            for q in range(Z):
                Sz[t, b, q] = MQ3[b, t, q] + SQ3[b, t, q] * eps[b, t, q]
        for t in range(T + 1):
            S1[t, b] = one
        for i in range(D):
            S[0, b, i] = d_init[b, i]
            h[b, i] = h_init[b, i]
    # the recurrence: one matvec, the leaky update and tanh per step. The matvec runs 16
    # columns per pass (16 FMAs per load/store of y; with 8 per pass a window's forward
    # pass at B = 1 took 38.6 us against 32.4) and alternates passes between two
    # accumulators: each row's sum is then two dependency chains of half the length (LLVM
    # chains a pass's FMAs through y, and one chain of all passes was the step's bound).
    for s in range(T + 1):
        Ss, Ys = S[s], Y[s]
        for k in range(0, kc, 16):
            m = McT[k : k + 16]
            dst = Ys if (k // 16) % 2 == 0 else acc_y
            for b in range(B):
                yb, sb = dst[b], Ss[b]
                x0, x1, x2, x3 = sb[k], sb[k + 1], sb[k + 2], sb[k + 3]
                x4, x5, x6, x7 = sb[k + 4], sb[k + 5], sb[k + 6], sb[k + 7]
                x8, x9, xa, xb = sb[k + 8], sb[k + 9], sb[k + 10], sb[k + 11]
                xc, xd, xe, xf = sb[k + 12], sb[k + 13], sb[k + 14], sb[k + 15]
                if k < 32:  # each accumulator's first pass stores (no zeroing)
                    for r in range(Rp):
                        yb[r] = _dot16(x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, xa, xb, xc,
                                       xd, xe, xf, m, r)  # fmt: skip
                    continue
                for r in range(Rp):
                    yb[r] += _dot16(x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, xa, xb, xc, xd,
                                    xe, xf, m, r)  # fmt: skip
        if kc > 16:
            for b in range(B):
                yb, ab = Ys[b], acc_y[b]
                for r in range(Rp):
                    yb[r] += ab[r]
        if s == T:
            break
        for b in range(B):
            # the leaky update and tanh in one loop (a scalar tanh that LLVM vectorises):
            # vtanh's two passes through scratch had cost a fifth of the recurrence
            yb, hb, db = Ys[b], h[b], S[s + 1, b]
            for i in range(Dv):  # 1/tau is 0 in the padding, where h stays 0
                hi = (one - tiu[i]) * hb[i] + tiu[i] * yb[i]
                hb[i] = hi
                db[i] = gtanh1(hi)
    # prior of every step (N(0, I) at a sequence's first step), KL, reconstruction
    first = prior_first
    for b in range(B):
        for t in range(T):
            for q in range(Z):
                mpre, lp = Ymu[t, b, q], Yls[t, b, q]
                if first and t == 0:
                    mpre, lp = zero, zero
                    Ymu[t, b, q], Yls[t, b, q] = mpre, lp
                MP3[b, t, q] = mpre
                TZ3[b, t, q] = -two * lp
    gtanh(MP, n, MP, vt, vi, vf)
    gexp(tmpz, n, RHO, vi, vf)
    # The two sums below have fixed orders (the kernels compile without `reassoc`: see
    # kernels._JIT): the KL per latent over (b, t), and the reconstruction error in four
    # partial sums over steps t mod 4, then added in order (one chain through all B T n_x
    # terms was ~1 us of a window pass).
    for b in range(B):
        for t in range(T):
            kt = kw_first if t == 0 else kw
            for q in range(Z):
                sq, dif, rho = SQ3[b, t, q], MQ3[b, t, q] - MP3[b, t, q], RHO3[b, t, q]
                klv = Yls[t, b, q] - A_ls[b, t, q] + half * (sq * sq + dif * dif) * rho - half
                klq[q] += kt[q] * klv
    r0 = r1 = r2 = r3 = zero
    for b in range(B):
        t = 0
        while t + 4 <= T:
            for k in range(nx):
                e0 = Yout[t + 1, b, k] - X_tgt[b, t, k]
                e1 = Yout[t + 2, b, k] - X_tgt[b, t + 1, k]
                e2 = Yout[t + 3, b, k] - X_tgt[b, t + 2, k]
                e3 = Yout[t + 4, b, k] - X_tgt[b, t + 3, k]
                r0 += rec_w[b, t, k] * e0 * e0
                r1 += rec_w[b, t + 1, k] * e1 * e1
                r2 += rec_w[b, t + 2, k] * e2 * e2
                r3 += rec_w[b, t + 3, k] * e3 * e3
            t += 4
        for tt in range(t, T):
            for k in range(nx):
                e = Yout[tt + 1, b, k] - X_tgt[b, tt, k]
                r0 += rec_w[b, tt, k] * e * e
    return (r0 + r1) + (r2 + r3)


@njit(**_JIT)
def chain_backward(Mc, glob, tiu, kw_first, kw, prior_first, A_mu, eps, X_tgt, rec_w,
                   scratch, gA_mu, gA_ls):  # fmt: skip
    """BPTT through the pass chain_forward stored in scratch: writes gA_mu, gA_ls (B, T, Z)
    (weights frozen: no weight gradient)."""
    S, Y, G, lat, h, _, acc_g, carry, vm = scratch
    gS = acc_g[0]
    B, T, Z = A_mu.shape[0], A_mu.shape[1], A_mu.shape[2]
    nx = glob[G_NX]
    Dv, Kc, Rp = chain_dims(glob)
    ro = Dv + 2 * Z
    rq = (ro + nx + 15) // 16 * 16  # = Rp (PAD 16)
    zero, one, two = Mc.dtype.type(0.0), Mc.dtype.type(1.0), Mc.dtype.type(2.0)
    # (B, T, Z) views and column slices indexed by the loop variables: see chain_forward
    MQ3, SQ3, MP3 = lat[0].reshape(B, T, Z), lat[1].reshape(B, T, Z), lat[2].reshape(B, T, Z)
    RHO3, GZ3 = lat[3].reshape(B, T, Z), lat[4].reshape(B, T, Z)
    Gmu, Gls, Gout = G[:, :, Dv : Dv + Z], G[:, :, Dv + Z : ro], G[:, :, ro : ro + nx]
    Yout, gSz = Y[:, :, ro : ro + nx], gS[:, Dv : Dv + Z]
    # dF/d(prior pre-activations) of every step and dF/dX, before the recurrence. Never
    # written, so 0 from chain_scratch: G[T]'s gpre and gprior (no step T), G[0]'s dX.
    for b in range(B):
        for t in range(T):
            kt = kw_first if t == 0 else kw
            fixed = prior_first and t == 0
            for q in range(Z):
                k_, sq, mp, rho = kt[q], SQ3[b, t, q], MP3[b, t, q], RHO3[b, t, q]
                dif = MQ3[b, t, q] - mp
                if fixed:
                    Gmu[t, b, q], Gls[t, b, q] = zero, zero
                else:
                    Gmu[t, b, q] = -k_ * dif * rho * (one - mp * mp)
                    Gls[t, b, q] = k_ * (one - (sq * sq + dif * dif) * rho)
            for k in range(nx):
                Gout[t + 1, b, k] = two * rec_w[b, t, k] * (Yout[t + 1, b, k] - X_tgt[b, t, k])
    carry[:] = zero
    for s in range(T, -1, -1):
        Gs, Ss = G[s], S[s]
        for r in range(0, rq, 16):  # 16 rows per pass, two accumulators, as forward's columns
            m = Mc[r : r + 16]
            dst = acc_g[(r // 16) % 2]
            for b in range(B):
                gr = Gs[b]
                g0, g1, g2, g3 = gr[r], gr[r + 1], gr[r + 2], gr[r + 3]
                g4, g5, g6, g7 = gr[r + 4], gr[r + 5], gr[r + 6], gr[r + 7]
                g8, g9, ga, gb_ = gr[r + 8], gr[r + 9], gr[r + 10], gr[r + 11]
                gc, gd, ge, gf = gr[r + 12], gr[r + 13], gr[r + 14], gr[r + 15]
                gb = dst[b]
                if r < 32:
                    for k in range(Kc):
                        gb[k] = _dot16(g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, ga, gb_, gc,
                                       gd, ge, gf, m, k)  # fmt: skip
                    continue
                for k in range(Kc):
                    gb[k] += _dot16(g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, ga, gb_, gc, gd,
                                    ge, gf, m, k)  # fmt: skip
        if rq > 16:
            for b in range(B):
                gb, ab = gS[b], acc_g[1, b]
                for k in range(Kc):
                    gb[k] += ab[k]
        for b in range(B):
            gb = gS[b]
            if s < T:
                for q in range(Z):
                    GZ3[b, s, q] = gSz[b, q]
            if s > 0:  # gb[:Dv] = dF/dd_{s-1}: through tanh and the leak into gpre_{s-1}
                cb, db, gp = carry[b], Ss[b], G[s - 1, b]
                for i in range(Dv):  # padding: Mc's columns are 0 there, so gh stays 0
                    x = db[i]
                    gh = gb[i] * (one - x * x) + cb[i]
                    cb[i] = (one - tiu[i]) * gh
                    gp[i] = tiu[i] * gh
    for b in range(B):
        for t in range(T):
            kt = kw_first if t == 0 else kw
            for q in range(Z):
                gz, k_, mq, sq = GZ3[b, t, q], kt[q], MQ3[b, t, q], SQ3[b, t, q]
                rho, dif = RHO3[b, t, q], mq - MP3[b, t, q]
                gA_mu[b, t, q] = (k_ * dif * rho + gz) * (one - mq * mq)
                gA_ls[b, t, q] = k_ * (sq * sq * rho - one) + gz * sq * eps[b, t, q]


@njit(**_JIT)
def adam_g(p, g, m, v, step, lr, beta1, beta2, eps):
    """kernels.adam in the arrays' dtype (the step's scalars are rounded to it once)."""
    dt = p.dtype.type
    one = dt(1.0)
    b1, b2 = dt(beta1), dt(beta2)
    sz = dt(lr / (1.0 - beta1**step))
    bc2s = dt(np.sqrt(1.0 - beta2**step))
    e = dt(eps)
    for i in range(p.size):
        gi = g[i]
        mi = b1 * m[i] + (one - b1) * gi
        vi = b2 * v[i] + (one - b2) * gi * gi
        m[i] = mi
        v[i] = vi
        p[i] -= sz * mi / (np.sqrt(vi) / bc2s + e)


@njit(**_JIT)
def chain_infer(theta, lay, glob, tiu, kw_first, kw, prior_first, A_mu, A_ls, eps, X_tgt,
                rec_w, d_init, h_init, lr, beta1, beta2, adam_eps):  # fmt: skip
    """loops.infer on these kernels, in A_mu's dtype (every array argument but theta of that
    dtype): one Adam step (fresh moments) on A_mu, A_ls (B, T, Z) in place per noise draw
    eps[i] (I, B, T, Z). Returns F before each step (I,) in float64."""
    I, B, T = eps.shape[0], A_mu.shape[0], A_mu.shape[1]
    Mc, McT, c = chain_fuse(theta, lay, glob, A_mu)
    scratch = chain_scratch(glob, B, T, A_mu)
    n = A_mu.size
    dt = A_mu.dtype
    gA_mu, gA_ls = np.zeros(A_mu.shape, dt), np.zeros(A_mu.shape, dt)
    mom = np.zeros((4, n), dt)
    a_mu, a_ls, g_mu, g_ls = A_mu.reshape(n), A_ls.reshape(n), gA_mu.reshape(n), gA_ls.reshape(n)
    klq = np.zeros(A_mu.shape[2], dt)
    Fs = np.empty(I)
    for it in range(I):
        klq[:] = 0
        rec = chain_forward(Mc, McT, c, glob, tiu, kw_first, kw, prior_first, A_mu, A_ls,
                            eps[it], X_tgt, rec_w, d_init, h_init, scratch, klq)  # fmt: skip
        Fs[it] = rec + klq.sum()
        chain_backward(Mc, glob, tiu, kw_first, kw, prior_first, A_mu, eps[it], X_tgt, rec_w,
                       scratch, gA_mu, gA_ls)  # fmt: skip
        adam_g(a_mu, g_mu, mom[0], mom[1], it + 1, lr, beta1, beta2, adam_eps)
        adam_g(a_ls, g_ls, mom[2], mom[3], it + 1, lr, beta1, beta2, adam_eps)
    return Fs


# -- training: the batched epoch with weight gradients --------------------------------------


@njit(**_JIT)
def chain_train_scratch(glob, B, T, P, like):
    """Scratch of chain_train_epoch, allocated once per trainer: the window stores for B
    sequences in like's dtype, the work copies of A, noise, targets (like's dtype), the
    gradients of A, the chunked dMc accumulator, and the float64 fused-space and flat weight
    gradients."""
    D, Z = glob[G_DTOT], glob[G_ZTOT]
    Dv, Kc, Rp = chain_dims(glob)
    Kp = (D + PAD - 1) // PAD * PAD
    Rp0 = (D + 2 * Z + glob[G_NX] + PAD - 1) // PAD * PAD
    dt = like.dtype
    win = chain_scratch(glob, B, T, like)
    nx = glob[G_NX]
    work = (np.zeros((B, T, Z), dt), np.zeros((B, T, Z), dt), np.zeros((B, T, Z), dt),
            np.zeros((B, T, nx), dt), np.zeros((B, T, nx), dt), np.zeros((B, T, Z), dt),
            np.zeros((B, T, Z), dt), np.zeros((B, Kc), dt))  # fmt: skip
    grads = (np.zeros((Rp, Kc), dt), np.zeros((Rp, Kc)), np.zeros((Rp0, Kp)), np.zeros(Rp0),
             np.zeros((Z, Kp)), np.zeros(P), np.zeros(B * T * Z), np.zeros(B * T * Z))  # fmt: skip
    return win, work, grads


@njit(**_JIT)
def chain_weight_grad(S, G, rq, kc, acc, dMc64):
    """dMc64 (Rp, Kc) float64 += sum over steps s and sequences b of G[s, b]^T S[s, b]
    (G, S the stores of chain_backward / chain_forward), rows < rq and columns < kc (the rest
    is zero). Eight state rows per pass (8 FMAs per load/store of acc), accumulated in the
    stores' dtype over chunks of 32 steps, each chunk's sum added to the float64 total (a
    float32 sum over all 8,000 rows lost ~3 digits)."""
    Ts, B = S.shape[0], S.shape[1]
    J = Ts * B
    Sf, Gf = S.reshape(J, S.shape[2]), G.reshape(J, G.shape[2])
    chunk = 32 * B
    for j0 in range(0, J, chunk):
        j1 = min(J, j0 + chunk)
        acc[:] = 0
        j = j0
        while j + 8 <= j1:
            s0, s1, s2, s3 = Sf[j], Sf[j + 1], Sf[j + 2], Sf[j + 3]
            s4, s5, s6, s7 = Sf[j + 4], Sf[j + 5], Sf[j + 6], Sf[j + 7]
            for r in range(rq):
                g0, g1, g2, g3 = Gf[j, r], Gf[j + 1, r], Gf[j + 2, r], Gf[j + 3, r]
                g4, g5, g6, g7 = Gf[j + 4, r], Gf[j + 5, r], Gf[j + 6, r], Gf[j + 7, r]
                ar = acc[r]
                for k in range(kc):
                    ar[k] += (
                        (g0 * s0[k] + g1 * s1[k]) + (g2 * s2[k] + g3 * s3[k])
                        + (g4 * s4[k] + g5 * s5[k]) + (g6 * s6[k] + g7 * s7[k])
                    )  # fmt: skip
            j += 8
        while j < j1:
            sj = Sf[j]
            for r in range(rq):
                gr = Gf[j, r]
                ar = acc[r]
                for k in range(kc):
                    ar[k] += gr * sj[k]
            j += 1
        for r in range(rq):
            for k in range(kc):
                dMc64[r, k] += acc[r, k]


@njit(**_JIT)
def chain_unfuse(dMc64, glob, dM, dc, dWz):
    """The gradient of chain_fuse's Mc (Rp, Kc) back in kernels.fuse's terms: dM (Rp0, Kp),
    dc (Rp0,), dWz (Z, Kp) (overwritten), for kernels.unfuse_grad."""
    D, Z, nx = glob[G_DTOT], glob[G_ZTOT], glob[G_NX]
    Dv = chain_dims(glob)[0]
    dM[:] = 0.0
    dc[:] = 0.0
    dWz[:] = 0.0
    for r in range(D + 2 * Z + nx):
        rv = r if r < D else r - D + Dv
        dc[r] = dMc64[rv, Dv + Z]
        for k in range(D):
            dM[r, k] = dMc64[rv, k]
    for q in range(Z):
        for i in range(D):
            dWz[q, i] = dMc64[i, Dv + q]


@njit(**_JIT)
def chain_train_epoch(
    theta, m_th, v_th, A_mu, A_ls, m_A, v_A, step, lay, glob, tiu, kw_first, kw, eps,
    X_tgt, rec_w, lr, beta1, beta2, adam_eps, rec_out, klq_out, scratch,
):  # fmt: skip
    """loops.train_epoch on the chain kernels: forward and BPTT of the N networks' B
    sequences in the work dtype of scratch (chain_train_scratch's `like`), the weight
    gradient as one pass over the stores after the recurrence, and Adam in float64 on the
    float64 master weights and A (theta, A_mu, A_ls and the moments stay float64 whatever
    the work dtype). tiu, kw_first, kw: (N, >= Dv) / (N, Z) in the work dtype; X_tgt, rec_w
    (N, B, T, n_x) and eps (N, B, T, Z) in the work dtype. Sequences start at h = d = 0 with
    the N(0, I) prior at their first step, as brain.train trains."""
    N = theta.shape[0]
    win, work, grads = scratch
    Am, Al, Ew, _, _, gA_mu, gA_ls, zero = work
    acc, dMc64, dM, dc, dWz, Gflat, g64mu, g64ls = grads
    S, G = win[0], win[2]
    B, T, Z = Am.shape[0], Am.shape[1], Am.shape[2]
    Dv, Kc, Rp = chain_dims(glob)
    nx = glob[G_NX]
    rq = (Dv + 2 * Z + nx + 7) // 8 * 8
    kc = (Dv + Z + 1 + 7) // 8 * 8
    n = B * T * Z
    klw = np.zeros(Z, Am.dtype)
    for q in range(N):
        Mc, McT, c = chain_fuse(theta[q], lay, glob, Am)
        am, al = A_mu[q].reshape(n), A_ls[q].reshape(n)
        amw, alw = Am.reshape(n), Al.reshape(n)
        for i in range(n):
            amw[i] = am[i]
            alw[i] = al[i]
        klw[:] = 0
        rec = chain_forward(Mc, McT, c, glob, tiu[q], kw_first[q], kw[q], True, Am, Al,
                            eps[q], X_tgt[q], rec_w[q], zero, zero, win, klw)  # fmt: skip
        rec_out[q] = rec
        for z in range(Z):
            klq_out[q, z] = klw[z]
        chain_backward(Mc, glob, tiu[q], kw_first[q], kw[q], True, Am, eps[q], X_tgt[q],
                       rec_w[q], win, gA_mu, gA_ls)  # fmt: skip
        dMc64[:] = 0.0
        chain_weight_grad(S, G, rq, kc, acc, dMc64)
        chain_unfuse(dMc64, glob, dM, dc, dWz)
        Gflat[:] = 0.0
        unfuse_grad(dM, dc, dWz, lay, glob, Gflat)
        ga, gl = gA_mu.reshape(n), gA_ls.reshape(n)
        for i in range(n):
            g64mu[i] = ga[i]
            g64ls[i] = gl[i]
        adam(theta[q], Gflat, m_th[q], v_th[q], step, lr, beta1, beta2, adam_eps)
        adam(am, g64mu, m_A[q, 0], v_A[q, 0], step, lr, beta1, beta2, adam_eps)
        adam(al, g64ls, m_A[q, 1], v_A[q, 1], step, lr, beta1, beta2, adam_eps)
