"""Triton kernels of the fused À-Trous path (the CUDA fast path); the host side that
launches them is :mod:`torchpt.denoise.triton_atrous`.

* ``pack_kernel`` reads colour, normal, position (and albedo) once, in any dtype and
  strides, and writes the float32 row-planar workspace: colour c / max(albedo, ε) with
  the validity mask as a fourth channel (NaN/Inf colour → 0, mask 0) and the guide
  [n, x] with NaN/Inf → 0, all scaled so that a tap's exponent is a plain sum of squared
  differences. It also counts the non-finite pixels, so the filter never waits for the
  host.
* ``level_kernel`` filters one level. Each thread owns ROWS = 8 pixels of one column,
  2^i rows apart, whose 5 tap rows overlap: the ROWS + 4 distinct rows of each tap
  column are loaded once and each load serves every stacked pixel it is a tap of (7.5
  neighbour loads per pixel instead of 25). Without the level-0 validity mask the
  dx = 0 column is computed from the stacked pixels themselves: two pixels 1 or 2 stack
  rows apart are each other's taps with one weight, and the centre tap (9/64) needs no
  exp. The last level writes the caller's B×3×H×W output directly, unscaled,
  remodulated by the albedo and cast to the output dtype.

  Two switches (constexprs) of the same kernel serve the learned model: PIXEL_PHI
  (per-pixel φ's: each stacked pixel reads its own three factors of the exponent, on
  unscaled features; the dx = 0 shortcut above needs symmetric weights, so it takes all
  25 taps in the loop, as level 0 does) and BLEND (a per-pixel blend of the levels:
  each level adds w_{i+1}·c_{i+1} to a running sum, and the last level stores
  albedo × the sum + w_0·c_0, so no level image is written).

Workspace layout ("row-planar"): one B×H×14×pitch float32 buffer whose image rows hold
each channel's values in turn (colour sets A and B, the ping-pong partners, 4 channels
each, then the 6 guide channels), so a neighbour's 9–10 loads share one 64-bit address
with the channel offsets as immediates, while a warp's load of one channel stays one
contiguous run of a row. docs/denoiser.md lists the layouts, tiles and kernels this one
was measured against.
"""

from __future__ import annotations

try:  # triton is optional: the torch path covers every case
    import triton
    import triton.language as tl

    HAVE_TRITON = True
except Exception:  # pragma: no cover - depends on the environment
    HAVE_TRITON = False

#: Pixels of one column each thread of ``level_kernel`` filters (2^i rows apart).
ROWS = 8
#: Channels of one colour set in the workspace (colour + mask), and where the guide starts.
RP_SET = 4
RP_GUIDE = 2 * RP_SET
RP_CHANNELS = RP_GUIDE + 6

if HAVE_TRITON:

    @triton.jit
    def _tile(pid, H, W, BLOCK_H: tl.constexpr, BLOCK_W: tl.constexpr):
        """Program id → the tile's rows (BLOCK_H×1) and columns (1×BLOCK_W)."""
        tiles_w = tl.cdiv(W, BLOCK_W)
        ys = (pid // tiles_w) * BLOCK_H + tl.arange(0, BLOCK_H)[:, None]
        xs = (pid % tiles_w) * BLOCK_W + tl.arange(0, BLOCK_W)[None, :]
        return ys, xs

    @triton.jit
    def _finite(v):
        return (v == v) & (tl.abs(v) <= 3.4028234663852886e38)

    @triton.jit
    def _bounded(v, lim):
        """v clamped to ±lim (params.MAX_VALUE): scaled, it stays finite (see there)."""
        return tl.minimum(tl.maximum(v, -lim), lim)

    @triton.jit
    def _albedo(ptr, off, sac, eps):
        """Demodulation factor max(nan_to_num(albedo, 1), ε) of 3 channels (sac = 0: one)."""
        a0 = tl.load(ptr + off).to(tl.float32)
        a1 = tl.load(ptr + off + sac).to(tl.float32)
        a2 = tl.load(ptr + off + 2 * sac).to(tl.float32)
        a0 = tl.maximum(tl.where(_finite(a0), a0, 1.0), eps)
        a1 = tl.maximum(tl.where(_finite(a1), a1, 1.0), eps)
        a2 = tl.maximum(tl.where(_finite(a2), a2, 1.0), eps)
        return a0, a1, a2

    @triton.jit
    def _log2_b3(d):
        """log2 of the B3 weight k(d) for d ∈ {−2 … 2}: log2(3/8), −2, −4 at |d| = 0, 1, 2
        (a quadratic in d², so it folds to a constant when d is one)."""
        u = d * d
        return -1.4150374992788437 - 0.5645364592624306 * u - 0.020426040458725576 * u * u

    @triton.jit
    def _pixel(cb, y, x, g_off, RP_ROW: tl.constexpr, RP_PITCH: tl.constexpr, HAS_MASK: tl.constexpr):
        """A pixel's 10 features (colour, mask, normal, position) at in-range (y, x) of the
        row-planar workspace: one 64-bit address for the colour set and one for the guide,
        g_off elements on (which set a level reads is a runtime value, so the two
        ping-pong directions share one compile), the channel offsets immediates."""
        p = cb + (y * RP_ROW + x).to(tl.int64)
        c0 = tl.load(p)
        c1 = tl.load(p + RP_PITCH)
        c2 = tl.load(p + 2 * RP_PITCH)
        if HAS_MASK:
            m = tl.load(p + 3 * RP_PITCH)
        else:
            m = c0
        g = p + g_off
        n0 = tl.load(g)
        n1 = tl.load(g + RP_PITCH)
        n2 = tl.load(g + 2 * RP_PITCH)
        x0 = tl.load(g + 3 * RP_PITCH)
        x1 = tl.load(g + 4 * RP_PITCH)
        x2 = tl.load(g + 5 * RP_PITCH)
        return c0, c1, c2, m, n0, n1, n2, x0, x1, x2

    @triton.jit
    def _weight(
        c0, c1, c2, mc, n0, n1, n2, x0, x1, x2,
        d0, d1, d2, mq, p0, p1, p2, q0, q1, q2, log2h, kc, rn, rx,
        HAS_MASK: tl.constexpr, X_RATIO: tl.constexpr, PIXEL_PHI: tl.constexpr,
    ):  # fmt: skip
        """Weight h·w of neighbour (d, p, q) for centre (c, n, x): 2 to the power
        log2 h − ‖Δx‖² − rn·‖Δn‖² − ‖Δc‖² (see _row). PIXEL_PHI: the features are
        unscaled and (kc, rn, rx) are the centre's own factors log2 e/φ of its level, so
        the power is log2 h − rx·‖Δx‖² − rn·‖Δn‖² − kc·‖Δc‖²."""
        e0 = d0 - c0
        e1 = d1 - c1
        e2 = d2 - c2
        f0 = p0 - n0
        f1 = p1 - n1
        f2 = p2 - n2
        g0 = q0 - x0
        g1 = q1 - x1
        g2 = q2 - x2
        if PIXEL_PHI:
            # every factor is ≥ log2 e/PHI_MAX > 0, so an overflowed ‖Δ‖² = inf gives
            # weight 0, never 0·inf
            t = log2h - rx * (g0 * g0 + g1 * g1 + g2 * g2) - rn * (f0 * f0 + f1 * f1 + f2 * f2)
            ec = kc * (e0 * e0 + e1 * e1 + e2 * e2)
            if HAS_MASK:
                w = tl.exp2(t - tl.where(mc > 0, ec, 0.0)) * mq
            else:
                w = tl.exp2(t - ec)
        else:
            if X_RATIO:
                t = log2h - rx * (g0 * g0 + g1 * g1 + g2 * g2)
            else:
                t = log2h - g0 * g0 - g1 * g1 - g2 * g2
            t = t - rn * (f0 * f0 + f1 * f1 + f2 * f2)
            if HAS_MASK:
                # invalid centre: no colour term (a where: the sum may be inf, and 0·inf is NaN);
                # invalid neighbour: weight 0
                w = tl.exp2(t - tl.where(mc > 0, e0 * e0 + e1 * e1 + e2 * e2, 0.0)) * mq
            else:
                w = tl.exp2(t - e0 * e0 - e1 * e1 - e2 * e2)
        return w


    @triton.jit
    def _tap(
        a0, a1, a2, den, c0, c1, c2, mc, n0, n1, n2, x0, x1, x2,
        d0, d1, d2, mq, p0, p1, p2, q0, q1, q2, log2h, kc, rn, rx,
        HAS_MASK: tl.constexpr, X_RATIO: tl.constexpr, PIXEL_PHI: tl.constexpr,
    ):  # fmt: skip
        """Add one tap (neighbour d, p, q with log2 of its B3 weight) to the sums of the
        centre (c, n, x)."""
        w = _weight(c0, c1, c2, mc, n0, n1, n2, x0, x1, x2, d0, d1, d2, mq, p0, p1, p2, q0, q1, q2, log2h, kc, rn, rx,
                    HAS_MASK, X_RATIO, PIXEL_PHI)  # fmt: skip
        return a0 + w * d0, a1 + w * d1, a2 + w * d2, den + w


    @triton.jit
    def _pair(
        dy: tl.constexpr,
        ka0, ka1, ka2, kd, k0, k1, k2, kn0, kn1, kn2, kx0, kx1, kx2,
        ja0, ja1, ja2, jd, j0, j1, j2, jn0, jn1, jn2, jx0, jx1, jx2, rn, rx,
        X_RATIO: tl.constexpr,
    ):  # fmt: skip
        """Stacked pixels k and j = k + dy of one column are each other's taps (dx = 0, dy
        and −dy): without the validity mask their weight is symmetric, so it is computed
        once and added to both sums."""
        w = _weight(k0, k1, k2, k0, kn0, kn1, kn2, kx0, kx1, kx2, j0, j1, j2, j0, jn0, jn1, jn2, jx0, jx1, jx2,
                    _log2_b3(0) + _log2_b3(dy), rn, rn, rx, False, X_RATIO, False)  # fmt: skip
        return ka0 + w * j0, ka1 + w * j1, ka2 + w * j2, kd + w, ja0 + w * k0, ja1 + w * k1, ja2 + w * k2, jd + w


    @triton.jit
    def _stack_tap(
        m: tl.constexpr, k: tl.constexpr, ROWS: tl.constexpr, lx,
        a0, a1, a2, den, c0, c1, c2, mc, n0, n1, n2, x0, x1, x2,
        d0, d1, d2, mq, p0, p1, p2, q0, q1, q2, kc, rn, rx,
        HAS_MASK: tl.constexpr, X_RATIO: tl.constexpr, PIXEL_PHI: tl.constexpr,
    ):  # fmt: skip
        """Stacked pixel k's use of loaded row m (row m is k's tap row m − k, if in 0 … 4)."""
        if k < ROWS and m - k >= 0 and m - k <= 4:
            a0, a1, a2, den = _tap(
                a0, a1, a2, den, c0, c1, c2, mc, n0, n1, n2, x0, x1, x2,
                d0, d1, d2, mq, p0, p1, p2, q0, q1, q2, lx + _log2_b3(m - k - 2), kc, rn, rx, HAS_MASK, X_RATIO,
                PIXEL_PHI,
            )  # fmt: skip
        return a0, a1, a2, den


    @triton.jit
    def _row_taps(
        m: tl.constexpr, ROWS: tl.constexpr, lx, cb, yq, xq,
        a0, a1, a2, ad, b0, b1, b2, bd, c0, c1, c2, cd, d0, d1, d2, dd, r0, r1, r2, rd, s0, s1, s2, sd, t0, t1, t2, td, u0, u1, u2, ud,
        A0, A1, A2, Am, An0, An1, An2, Ax0, Ax1, Ax2, B0, B1, B2, Bm, Bn0, Bn1, Bn2, Bx0, Bx1, Bx2, C0, C1, C2, Cm, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2, D0, D1, D2, Dm, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2, E0, E1, E2, Em, En0, En1, En2, Ex0, Ex1, Ex2, F0, F1, F2, Fm, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2, G0, G1, G2, Gm, Gn0, Gn1, Gn2, Gx0, Gx1, Gx2, H0, H1, H2, Hm, Hn0, Hn1, Hn2, Hx0, Hx1, Hx2,
        Akc, Akn, Akx, Bkc, Bkn, Bkx, Ckc, Ckn, Ckx, Dkc, Dkn, Dkx, Ekc, Ekn, Ekx, Fkc, Fkn, Fkx, Gkc, Gkn, Gkx, Hkc, Hkn, Hkx,
        HAS_MASK: tl.constexpr, X_RATIO: tl.constexpr, PIXEL_PHI: tl.constexpr,
        RP_ROW: tl.constexpr, RP_PITCH: tl.constexpr, g_off,
    ):  # fmt: skip
        """Load tap row m of the stack (image row yq, column xq) once and add it to the sums of every
        stacked pixel it is a tap of (A … H, sums a … u; factors Akc, Akn, Akx … of each:
        see _factors)."""
        e0, e1, e2, eq, p0, p1, p2, q0, q1, q2 = _pixel(cb, yq, xq, g_off, RP_ROW, RP_PITCH, HAS_MASK)  # fmt: skip
        a0, a1, a2, ad = _stack_tap(m, 0, ROWS, lx, a0, a1, a2, ad, A0, A1, A2, Am, An0, An1, An2, Ax0, Ax1, Ax2, e0, e1, e2, eq, p0, p1, p2, q0, q1, q2, Akc, Akn, Akx, HAS_MASK, X_RATIO, PIXEL_PHI)  # fmt: skip
        b0, b1, b2, bd = _stack_tap(m, 1, ROWS, lx, b0, b1, b2, bd, B0, B1, B2, Bm, Bn0, Bn1, Bn2, Bx0, Bx1, Bx2, e0, e1, e2, eq, p0, p1, p2, q0, q1, q2, Bkc, Bkn, Bkx, HAS_MASK, X_RATIO, PIXEL_PHI)  # fmt: skip
        c0, c1, c2, cd = _stack_tap(m, 2, ROWS, lx, c0, c1, c2, cd, C0, C1, C2, Cm, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2, e0, e1, e2, eq, p0, p1, p2, q0, q1, q2, Ckc, Ckn, Ckx, HAS_MASK, X_RATIO, PIXEL_PHI)  # fmt: skip
        d0, d1, d2, dd = _stack_tap(m, 3, ROWS, lx, d0, d1, d2, dd, D0, D1, D2, Dm, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2, e0, e1, e2, eq, p0, p1, p2, q0, q1, q2, Dkc, Dkn, Dkx, HAS_MASK, X_RATIO, PIXEL_PHI)  # fmt: skip
        r0, r1, r2, rd = _stack_tap(m, 4, ROWS, lx, r0, r1, r2, rd, E0, E1, E2, Em, En0, En1, En2, Ex0, Ex1, Ex2, e0, e1, e2, eq, p0, p1, p2, q0, q1, q2, Ekc, Ekn, Ekx, HAS_MASK, X_RATIO, PIXEL_PHI)  # fmt: skip
        s0, s1, s2, sd = _stack_tap(m, 5, ROWS, lx, s0, s1, s2, sd, F0, F1, F2, Fm, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2, e0, e1, e2, eq, p0, p1, p2, q0, q1, q2, Fkc, Fkn, Fkx, HAS_MASK, X_RATIO, PIXEL_PHI)  # fmt: skip
        t0, t1, t2, td = _stack_tap(m, 6, ROWS, lx, t0, t1, t2, td, G0, G1, G2, Gm, Gn0, Gn1, Gn2, Gx0, Gx1, Gx2, e0, e1, e2, eq, p0, p1, p2, q0, q1, q2, Gkc, Gkn, Gkx, HAS_MASK, X_RATIO, PIXEL_PHI)  # fmt: skip
        u0, u1, u2, ud = _stack_tap(m, 7, ROWS, lx, u0, u1, u2, ud, H0, H1, H2, Hm, Hn0, Hn1, Hn2, Hx0, Hx1, Hx2, e0, e1, e2, eq, p0, p1, p2, q0, q1, q2, Hkc, Hkn, Hkx, HAS_MASK, X_RATIO, PIXEL_PHI)  # fmt: skip
        return a0, a1, a2, ad, b0, b1, b2, bd, c0, c1, c2, cd, d0, d1, d2, dd, r0, r1, r2, rd, s0, s1, s2, sd, t0, t1, t2, td, u0, u1, u2, ud


    @triton.jit
    def _level_setup(c_ptr, coef_ptr, level, b, scb):
        """Image b's workspace and level i's row of the coefficient table:
        (base, σ_{i+1}/σ_i, 1/σ_i, r_n, r_x)."""
        cb = c_ptr + b * scb
        to_next = tl.load(coef_ptr + level * 4 + 0)  # colour scale of level i+1 / of level i
        unscale = tl.load(coef_ptr + level * 4 + 1)  # 1 / colour scale of level i
        rn = tl.load(coef_ptr + level * 4 + 2)
        rx = tl.load(coef_ptr + level * 4 + 3)
        return cb, to_next, unscale, rn, rx

    @triton.jit
    def _factors(fb, y, x, sfg, sfy, sfx, rn, rx, PIXEL_PHI: tl.constexpr):
        """A stacked pixel's factors (kc, kn, kx) of the exponent: with PIXEL_PHI its own
        log2 e/φ_c,i, log2 e/(4^i φ_n,i), log2 e/φ_x,i at in-range (y, x) of the level's
        plane group fb of the factor map, else the level's shared (unused, r_n, r_x)."""
        if PIXEL_PHI:
            p = fb + y * sfy + x * sfx
            kc = tl.load(p)
            kn = tl.load(p + sfg)
            kx = tl.load(p + 2 * sfg)
        else:
            kc = rn
            kn = rn
            kx = rx
        return kc, kn, kx

    @triton.jit
    def _epilogue(
        a0, a1, a2, den, ys, xs, b, H, W, level, w_ptr, o_ptr, a_ptr, s_ptr, bl_ptr, g_ptr, to_next, unscale,
        albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax, sbb, sbc, sby, sbx, sgb, sgc, sgy, sgx,
        WORK: tl.constexpr, FINAL: tl.constexpr, HAS_ALBEDO: tl.constexpr, BLEND: tl.constexpr,
    ):  # fmt: skip
        """Normalise the sums of pixels (ys, xs) and store those inside the image: WORK →
        the next level's working colour (scaled by to_next), FINAL → the caller's output
        (unscaled, × albedo, its dtype). BLEND: the level's image c_{i+1} joins the
        running blend Σ_j w_j·c_j (weights: plane j of bl; sum: s, B×3×H×W float32 with
        the output's strides, demodulated), and FINAL stores albedo × the blend plus
        w_0·c_0, c_0 the caller's colour g with NaN/Inf → 0."""
        inside = (ys < H) & (xs < W)
        yc = tl.minimum(ys, H - 1)
        xc = tl.minimum(xs, W - 1)
        # den ≥ 9/64 for a valid centre; an invalid one with no valid neighbour has
        # num = den = 0 and gives 0.
        inv = 1.0 / tl.maximum(den, 1e-30)
        if WORK:  # scaled for the next level
            wb = w_ptr + b * scb
            off = ys * scy + xs * scx
            tl.store(wb + off, a0 * inv * to_next, mask=inside)
            tl.store(wb + off + scc, a1 * inv * to_next, mask=inside)
            tl.store(wb + off + 2 * scc, a2 * inv * to_next, mask=inside)
        if FINAL or BLEND:
            r0 = a0 * inv * unscale
            r1 = a1 * inv * unscale
            r2 = a2 * inv * unscale
        if BLEND:
            bb = bl_ptr + b * sbb + yc * sby + xc * sbx
            wq = tl.load(bb + (level + 1) * sbc).to(tl.float32)
            sb = s_ptr + b * sob + ys * soy + xs * sox
            r0 = wq * r0
            r1 = wq * r1
            r2 = wq * r2
            if level > 0:  # level 0 starts the sum
                r0 = r0 + tl.load(sb, mask=inside, other=0.0)
                r1 = r1 + tl.load(sb + soc, mask=inside, other=0.0)
                r2 = r2 + tl.load(sb + 2 * soc, mask=inside, other=0.0)
            if not FINAL:
                tl.store(sb, r0, mask=inside)
                tl.store(sb + soc, r1, mask=inside)
                tl.store(sb + 2 * soc, r2, mask=inside)
        if FINAL:
            if HAS_ALBEDO:
                f0, f1, f2 = _albedo(a_ptr + b * sab, yc * say + xc * sax, sac, albedo_eps)
                r0 = r0 * f0
                r1 = r1 * f1
                r2 = r2 * f2
            if BLEND:
                w0 = tl.load(bb).to(tl.float32)
                gb = g_ptr + b * sgb + yc * sgy + xc * sgx
                g0 = tl.load(gb).to(tl.float32)
                g1 = tl.load(gb + sgc).to(tl.float32)
                g2 = tl.load(gb + 2 * sgc).to(tl.float32)
                r0 = r0 + w0 * tl.where(_finite(g0), g0, 0.0)
                r1 = r1 + w0 * tl.where(_finite(g1), g1, 0.0)
                r2 = r2 + w0 * tl.where(_finite(g2), g2, 0.0)
            ob = o_ptr + b * sob
            off = ys * soy + xs * sox
            dt = o_ptr.dtype.element_ty
            tl.store(ob + off, r0.to(dt), mask=inside)
            tl.store(ob + off + soc, r1.to(dt), mask=inside)
            tl.store(ob + off + 2 * soc, r2.to(dt), mask=inside)

    # Image sizes and the outer strides of the caller's tensors are runtime values, not
    # specialisations: a new image size or layout reuses the compile (seconds of MLIR
    # each); the innermost strides stay specialised, as a stride of 1 is what makes a row
    # contiguous. The workspace's strides are multiples of 128 whatever the size.
    @triton.jit(do_not_specialize=["level", "step", "n_base", "g_off", "H", "W", "sob", "soc", "soy",
                                   "sab", "sac", "say", "sfb", "sfl", "sfg", "sfy", "sbb", "sbc", "sby",
                                   "sgb", "sgc", "sgy"])
    def level_kernel(
        c_ptr, w_ptr, o_ptr, a_ptr, coef_ptr, f_ptr, bl_ptr, s_ptr, g_ptr,
        H, W, level, step, n_base, g_off, albedo_eps,
        scb, scc, scy, scx,
        sob, soc, soy, sox,
        sab, sac, say, sax,
        sfb, sfl, sfg, sfy, sfx,
        sbb, sbc, sby, sbx,
        sgb, sgc, sgy, sgx,
        HAS_MASK: tl.constexpr, X_RATIO: tl.constexpr, PIXEL_PHI: tl.constexpr, BLEND: tl.constexpr,
        WORK: tl.constexpr, FINAL: tl.constexpr, HAS_ALBEDO: tl.constexpr,
        ROWS: tl.constexpr, BLOCK_H: tl.constexpr, BLOCK_W: tl.constexpr,
        RP_ROW: tl.constexpr, RP_PITCH: tl.constexpr,
    ):  # fmt: skip
        """One level, each thread owning ROWS = 8 pixels of a column at rows y, y + s, …
        (s = step): their 5 tap rows overlap, so the ROWS + 4 distinct rows of each tap
        column are loaded once and every load serves all the pixels it is a tap of (held
        in registers, not re-read through L1). Reads the working colour c (4 channels,
        the 4th the level-0 mask) and the guide of the workspace; WORK writes c_{i+1} to
        w (the partner colour set, scaled for level i+1), FINAL writes the caller's
        output o (unscaled, × albedo, in o's dtype). coef: the (L+1)×4 table of
        ``triton_atrous.coefficients``. Strides are in elements.

        PIXEL_PHI: each pixel weighs its taps with its own φ's, the factors of plane
        group ``level`` of f (B×L×3×H×W, strides sfb, sfl, sfg, sfy, sfx; see
        ``triton_atrous.pixel_factors``), on unscaled features. BLEND: the per-pixel
        blend across levels of ``_epilogue`` (weights bl, B×(L+1)×H×W; running sum s;
        the caller's colour g for w_0).

        Base rows t = 0 … n_base − 1 map to y(t) = (t // s)·ROWS·s + t % s, so the stacks
        tile the image: super-rows of ROWS·s rows, each with s stacks. A tile is BLOCK_H
        base rows × BLOCK_W columns."""
        ts, xs = _tile(tl.program_id(0), n_base, W, BLOCK_H, BLOCK_W)
        # base rows t ≥ n_base give y(t) ≥ H (y is increasing): their stores are masked
        y0 = (ts // step) * (ROWS * step) + ts % step
        b = tl.program_id(1).to(tl.int64)
        xc = tl.minimum(xs, W - 1)
        cb, to_next, unscale, rn, rx = _level_setup(c_ptr, coef_ptr, level, b, scb)

        # the stacked pixels k = 0 … 7
        y1 = y0 + 1 * step
        y2 = y0 + 2 * step
        y3 = y0 + 3 * step
        y4 = y0 + 4 * step
        y5 = y0 + 5 * step
        y6 = y0 + 6 * step
        y7 = y0 + 7 * step
        A0, A1, A2, Am, An0, An1, An2, Ax0, Ax1, Ax2 = _pixel(cb, tl.minimum(y0, H - 1), xc, g_off, RP_ROW, RP_PITCH, HAS_MASK)  # fmt: skip
        B0, B1, B2, Bm, Bn0, Bn1, Bn2, Bx0, Bx1, Bx2 = _pixel(cb, tl.minimum(y1, H - 1), xc, g_off, RP_ROW, RP_PITCH, HAS_MASK)  # fmt: skip
        C0, C1, C2, Cm, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2 = _pixel(cb, tl.minimum(y2, H - 1), xc, g_off, RP_ROW, RP_PITCH, HAS_MASK)  # fmt: skip
        D0, D1, D2, Dm, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2 = _pixel(cb, tl.minimum(y3, H - 1), xc, g_off, RP_ROW, RP_PITCH, HAS_MASK)  # fmt: skip
        E0, E1, E2, Em, En0, En1, En2, Ex0, Ex1, Ex2 = _pixel(cb, tl.minimum(y4, H - 1), xc, g_off, RP_ROW, RP_PITCH, HAS_MASK)  # fmt: skip
        F0, F1, F2, Fm, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2 = _pixel(cb, tl.minimum(y5, H - 1), xc, g_off, RP_ROW, RP_PITCH, HAS_MASK)  # fmt: skip
        G0, G1, G2, Gm, Gn0, Gn1, Gn2, Gx0, Gx1, Gx2 = _pixel(cb, tl.minimum(y6, H - 1), xc, g_off, RP_ROW, RP_PITCH, HAS_MASK)  # fmt: skip
        H0, H1, H2, Hm, Hn0, Hn1, Hn2, Hx0, Hx1, Hx2 = _pixel(cb, tl.minimum(y7, H - 1), xc, g_off, RP_ROW, RP_PITCH, HAS_MASK)  # fmt: skip
        # each stacked pixel's factors of the exponent (the centre's own with PIXEL_PHI)
        fb = f_ptr + b * sfb + level * sfl
        Akc, Akn, Akx = _factors(fb, tl.minimum(y0, H - 1), xc, sfg, sfy, sfx, rn, rx, PIXEL_PHI)
        Bkc, Bkn, Bkx = _factors(fb, tl.minimum(y1, H - 1), xc, sfg, sfy, sfx, rn, rx, PIXEL_PHI)
        Ckc, Ckn, Ckx = _factors(fb, tl.minimum(y2, H - 1), xc, sfg, sfy, sfx, rn, rx, PIXEL_PHI)
        Dkc, Dkn, Dkx = _factors(fb, tl.minimum(y3, H - 1), xc, sfg, sfy, sfx, rn, rx, PIXEL_PHI)
        Ekc, Ekn, Ekx = _factors(fb, tl.minimum(y4, H - 1), xc, sfg, sfy, sfx, rn, rx, PIXEL_PHI)
        Fkc, Fkn, Fkx = _factors(fb, tl.minimum(y5, H - 1), xc, sfg, sfy, sfx, rn, rx, PIXEL_PHI)
        Gkc, Gkn, Gkx = _factors(fb, tl.minimum(y6, H - 1), xc, sfg, sfy, sfx, rn, rx, PIXEL_PHI)
        Hkc, Hkn, Hkx = _factors(fb, tl.minimum(y7, H - 1), xc, sfg, sfy, sfx, rn, rx, PIXEL_PHI)

        z = tl.zeros((BLOCK_H, BLOCK_W), dtype=tl.float32)
        a0, a1, a2, ad = z, z, z, z
        b0, b1, b2, bd = z, z, z, z
        c0, c1, c2, cd = z, z, z, z
        d0, d1, d2, dd = z, z, z, z
        r0, r1, r2, rd = z, z, z, z
        s0, s1, s2, sd = z, z, z, z
        t0, t1, t2, td = z, z, z, z
        u0, u1, u2, ud = z, z, z, z
        # Without the mask and with shared φ's the dx = 0 column is done after the loop,
        # from the stacked pixels themselves (a weight is then symmetric: w(p, q) = w(q, p)).
        # Per-pixel φ's break that symmetry, so they take all 25 taps in the loop.
        for jx in tl.range(0, 5 if (HAS_MASK or PIXEL_PHI) else 4):
            if HAS_MASK or PIXEL_PHI:
                ix = jx
            else:
                ix = jx + jx // 2  # 0, 1, 3, 4
            xq = tl.minimum(tl.maximum(xc + (ix - 2) * step, 0), W - 1)
            lx = _log2_b3(ix - 2)
            for m in tl.static_range(ROWS + 4):
                yq = tl.minimum(tl.maximum(y0 + (m - 2) * step, 0), H - 1)
                a0, a1, a2, ad, b0, b1, b2, bd, c0, c1, c2, cd, d0, d1, d2, dd, r0, r1, r2, rd, s0, s1, s2, sd, t0, t1, t2, td, u0, u1, u2, ud = _row_taps(
                    m, ROWS, lx, cb, yq, xq, a0, a1, a2, ad, b0, b1, b2, bd, c0, c1, c2, cd, d0, d1, d2, dd, r0, r1, r2, rd, s0, s1, s2, sd, t0, t1, t2, td, u0, u1, u2, ud,
                    A0, A1, A2, Am, An0, An1, An2, Ax0, Ax1, Ax2, B0, B1, B2, Bm, Bn0, Bn1, Bn2, Bx0, Bx1, Bx2, C0, C1, C2, Cm, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2, D0, D1, D2, Dm, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2, E0, E1, E2, Em, En0, En1, En2, Ex0, Ex1, Ex2, F0, F1, F2, Fm, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2, G0, G1, G2, Gm, Gn0, Gn1, Gn2, Gx0, Gx1, Gx2, H0, H1, H2, Hm, Hn0, Hn1, Hn2, Hx0, Hx1, Hx2,
                    Akc, Akn, Akx, Bkc, Bkn, Bkx, Ckc, Ckn, Ckx, Dkc, Dkn, Dkx, Ekc, Ekn, Ekx, Fkc, Fkn, Fkx, Gkc, Gkn, Gkx, Hkc, Hkn, Hkx, HAS_MASK, X_RATIO, PIXEL_PHI, RP_ROW, RP_PITCH, g_off,
                )  # fmt: skip

        if not (HAS_MASK or PIXEL_PHI):
            # dx = 0 without the mask (levels ≥ 1) and with shared φ's: the centre tap
            # (h = 9/64, w = 1), the pairs of stacked pixels 1 or 2 rows of the stack apart
            # (one weight for two taps), and the 4 rows above and below the stack, which
            # are loaded.
            a0, a1, a2, ad = a0 + 0.140625 * A0, a1 + 0.140625 * A1, a2 + 0.140625 * A2, ad + 0.140625
            b0, b1, b2, bd = b0 + 0.140625 * B0, b1 + 0.140625 * B1, b2 + 0.140625 * B2, bd + 0.140625
            c0, c1, c2, cd = c0 + 0.140625 * C0, c1 + 0.140625 * C1, c2 + 0.140625 * C2, cd + 0.140625
            d0, d1, d2, dd = d0 + 0.140625 * D0, d1 + 0.140625 * D1, d2 + 0.140625 * D2, dd + 0.140625
            r0, r1, r2, rd = r0 + 0.140625 * E0, r1 + 0.140625 * E1, r2 + 0.140625 * E2, rd + 0.140625
            s0, s1, s2, sd = s0 + 0.140625 * F0, s1 + 0.140625 * F1, s2 + 0.140625 * F2, sd + 0.140625
            t0, t1, t2, td = t0 + 0.140625 * G0, t1 + 0.140625 * G1, t2 + 0.140625 * G2, td + 0.140625
            u0, u1, u2, ud = u0 + 0.140625 * H0, u1 + 0.140625 * H1, u2 + 0.140625 * H2, ud + 0.140625
            a0, a1, a2, ad, b0, b1, b2, bd = _pair(1, a0, a1, a2, ad, A0, A1, A2, An0, An1, An2, Ax0, Ax1, Ax2, b0, b1, b2, bd, B0, B1, B2, Bn0, Bn1, Bn2, Bx0, Bx1, Bx2, rn, rx, X_RATIO)  # fmt: skip
            a0, a1, a2, ad, c0, c1, c2, cd = _pair(2, a0, a1, a2, ad, A0, A1, A2, An0, An1, An2, Ax0, Ax1, Ax2, c0, c1, c2, cd, C0, C1, C2, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2, rn, rx, X_RATIO)  # fmt: skip
            b0, b1, b2, bd, c0, c1, c2, cd = _pair(1, b0, b1, b2, bd, B0, B1, B2, Bn0, Bn1, Bn2, Bx0, Bx1, Bx2, c0, c1, c2, cd, C0, C1, C2, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2, rn, rx, X_RATIO)  # fmt: skip
            b0, b1, b2, bd, d0, d1, d2, dd = _pair(2, b0, b1, b2, bd, B0, B1, B2, Bn0, Bn1, Bn2, Bx0, Bx1, Bx2, d0, d1, d2, dd, D0, D1, D2, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2, rn, rx, X_RATIO)  # fmt: skip
            c0, c1, c2, cd, d0, d1, d2, dd = _pair(1, c0, c1, c2, cd, C0, C1, C2, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2, d0, d1, d2, dd, D0, D1, D2, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2, rn, rx, X_RATIO)  # fmt: skip
            c0, c1, c2, cd, r0, r1, r2, rd = _pair(2, c0, c1, c2, cd, C0, C1, C2, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2, r0, r1, r2, rd, E0, E1, E2, En0, En1, En2, Ex0, Ex1, Ex2, rn, rx, X_RATIO)  # fmt: skip
            d0, d1, d2, dd, r0, r1, r2, rd = _pair(1, d0, d1, d2, dd, D0, D1, D2, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2, r0, r1, r2, rd, E0, E1, E2, En0, En1, En2, Ex0, Ex1, Ex2, rn, rx, X_RATIO)  # fmt: skip
            d0, d1, d2, dd, s0, s1, s2, sd = _pair(2, d0, d1, d2, dd, D0, D1, D2, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2, s0, s1, s2, sd, F0, F1, F2, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2, rn, rx, X_RATIO)  # fmt: skip
            r0, r1, r2, rd, s0, s1, s2, sd = _pair(1, r0, r1, r2, rd, E0, E1, E2, En0, En1, En2, Ex0, Ex1, Ex2, s0, s1, s2, sd, F0, F1, F2, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2, rn, rx, X_RATIO)  # fmt: skip
            r0, r1, r2, rd, t0, t1, t2, td = _pair(2, r0, r1, r2, rd, E0, E1, E2, En0, En1, En2, Ex0, Ex1, Ex2, t0, t1, t2, td, G0, G1, G2, Gn0, Gn1, Gn2, Gx0, Gx1, Gx2, rn, rx, X_RATIO)  # fmt: skip
            s0, s1, s2, sd, t0, t1, t2, td = _pair(1, s0, s1, s2, sd, F0, F1, F2, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2, t0, t1, t2, td, G0, G1, G2, Gn0, Gn1, Gn2, Gx0, Gx1, Gx2, rn, rx, X_RATIO)  # fmt: skip
            s0, s1, s2, sd, u0, u1, u2, ud = _pair(2, s0, s1, s2, sd, F0, F1, F2, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2, u0, u1, u2, ud, H0, H1, H2, Hn0, Hn1, Hn2, Hx0, Hx1, Hx2, rn, rx, X_RATIO)  # fmt: skip
            t0, t1, t2, td, u0, u1, u2, ud = _pair(1, t0, t1, t2, td, G0, G1, G2, Gn0, Gn1, Gn2, Gx0, Gx1, Gx2, u0, u1, u2, ud, H0, H1, H2, Hn0, Hn1, Hn2, Hx0, Hx1, Hx2, rn, rx, X_RATIO)  # fmt: skip
            lx = _log2_b3(0)
            for m in tl.static_range(ROWS + 4):
                if m < 2 or m >= ROWS + 2:
                    yq = tl.minimum(tl.maximum(y0 + (m - 2) * step, 0), H - 1)
                    a0, a1, a2, ad, b0, b1, b2, bd, c0, c1, c2, cd, d0, d1, d2, dd, r0, r1, r2, rd, s0, s1, s2, sd, t0, t1, t2, td, u0, u1, u2, ud = _row_taps(
                        m, ROWS, lx, cb, yq, xc, a0, a1, a2, ad, b0, b1, b2, bd, c0, c1, c2, cd, d0, d1, d2, dd, r0, r1, r2, rd, s0, s1, s2, sd, t0, t1, t2, td, u0, u1, u2, ud,
                        A0, A1, A2, Am, An0, An1, An2, Ax0, Ax1, Ax2, B0, B1, B2, Bm, Bn0, Bn1, Bn2, Bx0, Bx1, Bx2, C0, C1, C2, Cm, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2, D0, D1, D2, Dm, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2, E0, E1, E2, Em, En0, En1, En2, Ex0, Ex1, Ex2, F0, F1, F2, Fm, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2, G0, G1, G2, Gm, Gn0, Gn1, Gn2, Gx0, Gx1, Gx2, H0, H1, H2, Hm, Hn0, Hn1, Hn2, Hx0, Hx1, Hx2,
                        Akc, Akn, Akx, Bkc, Bkn, Bkx, Ckc, Ckn, Ckx, Dkc, Dkn, Dkx, Ekc, Ekn, Ekx, Fkc, Fkn, Fkx, Gkc, Gkn, Gkx, Hkc, Hkn, Hkx, HAS_MASK, X_RATIO, PIXEL_PHI, RP_ROW, RP_PITCH, g_off,
                    )  # fmt: skip

        # one store per stacked pixel (triton has no lists of tiles to loop over)
        _epilogue(a0, a1, a2, ad, y0, xs, b, H, W, level, w_ptr, o_ptr, a_ptr, s_ptr, bl_ptr, g_ptr, to_next, unscale, albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax, sbb, sbc, sby, sbx, sgb, sgc, sgy, sgx, WORK, FINAL, HAS_ALBEDO, BLEND)  # fmt: skip
        _epilogue(b0, b1, b2, bd, y1, xs, b, H, W, level, w_ptr, o_ptr, a_ptr, s_ptr, bl_ptr, g_ptr, to_next, unscale, albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax, sbb, sbc, sby, sbx, sgb, sgc, sgy, sgx, WORK, FINAL, HAS_ALBEDO, BLEND)  # fmt: skip
        _epilogue(c0, c1, c2, cd, y2, xs, b, H, W, level, w_ptr, o_ptr, a_ptr, s_ptr, bl_ptr, g_ptr, to_next, unscale, albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax, sbb, sbc, sby, sbx, sgb, sgc, sgy, sgx, WORK, FINAL, HAS_ALBEDO, BLEND)  # fmt: skip
        _epilogue(d0, d1, d2, dd, y3, xs, b, H, W, level, w_ptr, o_ptr, a_ptr, s_ptr, bl_ptr, g_ptr, to_next, unscale, albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax, sbb, sbc, sby, sbx, sgb, sgc, sgy, sgx, WORK, FINAL, HAS_ALBEDO, BLEND)  # fmt: skip
        _epilogue(r0, r1, r2, rd, y4, xs, b, H, W, level, w_ptr, o_ptr, a_ptr, s_ptr, bl_ptr, g_ptr, to_next, unscale, albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax, sbb, sbc, sby, sbx, sgb, sgc, sgy, sgx, WORK, FINAL, HAS_ALBEDO, BLEND)  # fmt: skip
        _epilogue(s0, s1, s2, sd, y5, xs, b, H, W, level, w_ptr, o_ptr, a_ptr, s_ptr, bl_ptr, g_ptr, to_next, unscale, albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax, sbb, sbc, sby, sbx, sgb, sgc, sgy, sgx, WORK, FINAL, HAS_ALBEDO, BLEND)  # fmt: skip
        _epilogue(t0, t1, t2, td, y6, xs, b, H, W, level, w_ptr, o_ptr, a_ptr, s_ptr, bl_ptr, g_ptr, to_next, unscale, albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax, sbb, sbc, sby, sbx, sgb, sgc, sgy, sgx, WORK, FINAL, HAS_ALBEDO, BLEND)  # fmt: skip
        _epilogue(u0, u1, u2, ud, y7, xs, b, H, W, level, w_ptr, o_ptr, a_ptr, s_ptr, bl_ptr, g_ptr, to_next, unscale, albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax, sbb, sbc, sby, sbx, sgb, sgc, sgy, sgx, WORK, FINAL, HAS_ALBEDO, BLEND)  # fmt: skip


    @triton.jit(do_not_specialize=["H", "W", "scb", "scc", "scy", "snb", "snc", "sny", "sxb", "sxc", "sxy",
                                   "sab", "sac", "say"])
    def pack_kernel(
        c_ptr, n_ptr, x_ptr, a_ptr, cw_ptr, gw_ptr, cnt_ptr, scale_ptr,
        H, W, albedo_eps, max_value,
        scb, scc, scy, scx,
        snb, snc, sny, snx,
        sxb, sxc, sxy, sxx,
        sab, sac, say, sax,
        wcb, wcc, wcy, wcx,
        wgb, wgc, wgy, wgx,
        HAS_ALBEDO: tl.constexpr, COUNT: tl.constexpr,
        BLOCK_H: tl.constexpr, BLOCK_W: tl.constexpr,
    ):  # fmt: skip
        """Inputs (any dtype/strides) → float32 working colour [σ_c·c/a, mask] and guide
        [σ_n·n, σ_x·x]; scale_ptr holds σ_c, σ_n, σ_x (level 0's √(log2 e/φ))."""
        ys, xs = _tile(tl.program_id(0), H, W, BLOCK_H, BLOCK_W)
        b = tl.program_id(1).to(tl.int64)
        inside = (ys < H) & (xs < W)
        yc = tl.minimum(ys, H - 1)
        xc = tl.minimum(xs, W - 1)

        cb = c_ptr + b * scb + yc * scy + xc * scx
        c0 = tl.load(cb).to(tl.float32)
        c1 = tl.load(cb + scc).to(tl.float32)
        c2 = tl.load(cb + 2 * scc).to(tl.float32)
        ok = _finite(c0) & _finite(c1) & _finite(c2)
        c0 = tl.where(ok, c0, 0.0)
        c1 = tl.where(ok, c1, 0.0)
        c2 = tl.where(ok, c2, 0.0)
        if HAS_ALBEDO:
            f0, f1, f2 = _albedo(a_ptr + b * sab, yc * say + xc * sax, sac, albedo_eps)
            c0 = c0 / f0
            c1 = c1 / f1
            c2 = c2 / f2
        sc = tl.load(scale_ptr)
        c0 = _bounded(c0, max_value) * sc
        c1 = _bounded(c1, max_value) * sc
        c2 = _bounded(c2, max_value) * sc
        if COUNT:
            bad = (inside & (ok == 0)).to(tl.int32)
            tl.atomic_add(cnt_ptr, tl.sum(tl.sum(bad, axis=1), axis=0))
        wc = cw_ptr + b * wcb + ys * wcy + xs * wcx
        tl.store(wc, c0, mask=inside)
        tl.store(wc + wcc, c1, mask=inside)
        tl.store(wc + 2 * wcc, c2, mask=inside)
        tl.store(wc + 3 * wcc, ok.to(tl.float32), mask=inside)

        wg = gw_ptr + b * wgb + ys * wgy + xs * wgx
        sn = tl.load(scale_ptr + 1)
        sx = tl.load(scale_ptr + 2)
        for k in tl.static_range(3):
            v = tl.load(n_ptr + b * snb + k * snc + yc * sny + xc * snx).to(tl.float32)
            tl.store(wg + k * wgc, _bounded(tl.where(_finite(v), v, 0.0), max_value) * sn, mask=inside)
            v = tl.load(x_ptr + b * sxb + k * sxc + yc * sxy + xc * sxx).to(tl.float32)
            tl.store(wg + (3 + k) * wgc, _bounded(tl.where(_finite(v), v, 0.0), max_value) * sx, mask=inside)
