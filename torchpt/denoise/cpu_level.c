/* One edge-avoiding À-Trous level on the CPU: the fast path of
 * torchpt.denoise.level.atrous_level (see cpu_level.py, which builds and calls it).
 *
 * Every image is float32, B×C×H×W, contiguous. For the output pixel p = (y, x) and the
 * 25 taps q = p + step·(dy, dx) (coordinates clamped to the image, i.e. replicate
 * padding) the weight is h(dy, dx)·exp(−e) with
 *
 *     e = Σ_ch a_ch(p)·(f_ch(q) − f_ch(p))²            (squared feature distance)
 *       + colour term (mode 1: k·a_c(p)·Σ (g(q) − g(p))², mode 2: k·lis(p)·|g(q) − g(p)|)
 *
 * a_ch(p) = k_g·m_g(p) for the group g of channel ch: k_g its scale (1 without a scale
 * array) and m_g(p) the factor map's plane for g at p (1 without a map). A mask
 * switches the colour term off at an invalid centre and multiplies each tap by the
 * neighbour's mask. Outputs: Σ w·c(q) / Σ w (Σ w clamped to 1e-30), Σ w, and with a
 * variance Σ w²·v(q) / (Σ w)² (0 where Σ w ≤ 1e-15).
 *
 * Rows are processed independently ([row0, row1) of the B·H rows), so the caller runs
 * row ranges on several threads.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

static const float B3[5] = {1.0f / 16.0f, 1.0f / 4.0f, 3.0f / 8.0f, 1.0f / 4.0f, 1.0f / 16.0f};

/* exp(−e) for e ≥ 0 (or +inf): 2^n·p(r) with r = x − n·ln2 in two parts and a
 * degree-6 Taylor polynomial; relative error below 2.5e-7. 0 beyond e = 87 (the float32
 * weight is below 2^-125 there). Branch-free, so the loops calling it vectorise. */
static inline float exp_neg(float e) {
    float x = -e;
    float xc = x < -87.0f ? -87.0f : x;
    float n = (xc * 1.44269504088896341f + 12582912.0f) - 12582912.0f;  /* round to nearest: 1.5·2^23 */
    float r = xc - n * 0.693145751953125f;
    r = r - n * 1.428606765330187e-6f;
    float p = 1.0f / 720.0f;
    p = p * r + 1.0f / 120.0f;
    p = p * r + 1.0f / 24.0f;
    p = p * r + 1.0f / 6.0f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    union { int32_t i; float f; } scale;
    scale.i = ((int32_t)n + 127) << 23;
    return p * scale.f * (float)(x >= -87.0f);
}

static inline int clampi(int v, int lo, int hi) { return v < lo ? lo : (v > hi ? hi : v); }

/* src row (W floats) → dst (W + 2·pad floats), replicate-padded. */
static void pad_row(float *restrict dst, const float *restrict src, int w, int pad) {
    for (int i = 0; i < pad; ++i) dst[i] = src[0];
    memcpy(dst + pad, src, (size_t)w * sizeof(float));
    for (int i = 0; i < pad; ++i) dst[pad + w + i] = src[w - 1];
}

#define MAX_GROUPS 3

/* Rows [row0, row1) of the B·H rows. feat's channels form NG contiguous groups of
 * gsize[g] channels, group g weighed by gscale[g] (NULL: 1) and by factor plane gplane[g]
 * (factor: B×NGF×H×W, or NULL: 1). cmode 0: no separate colour term; 1: squared distance of cfeat's NCF
 * channels; 2: its L1 distance; either times cscale and cfactor (B×1×H×W) where given. Each row
 * first copies its five source rows of every input into replicate-padded scratch rows
 * (channel order: colour, features, colour features, mask, variance), so every tap
 * then streams contiguous memory through loops over x that the compiler vectorises.
 * Returns 0, 1 when the scratch could not be allocated, 2 for bad counts. */
int atrous_level_rows(
    int B, int H, int W, int step, int row0, int row1,
    int NC, const float *color,
    int NF, const float *feat, int NG, const int32_t *gsize, const float *gscale, const float *factor, int NGF,
    const int32_t *gplane,
    int cmode, int NCF, const float *cfeat, const float *cfactor, float cscale,
    const float *mask, const float *var,
    float *out, float *den_out, float *var_out)
{
    (void)B;
    int group_of[64], gindex[64];
    if (NC < 1 || NF > 64 || NG < 1 || NG > MAX_GROUPS || (cmode == 2 && NCF != 1) || (cmode && NCF < 1)) return 2;
    for (int g = 0, c = 0; g < NG; ++g)
        for (int m = 0; m < gsize[g]; ++m, ++c) {
            if (c >= NF) return 2;
            group_of[c] = gplane ? gplane[g] : g;
            gindex[c] = g;
        }
    {
        int total = 0;
        for (int g = 0; g < NG; ++g) total += gsize[g];
        if (total != NF) return 2;
    }
    if (!cmode) NCF = 0;
    const int pad = 2 * step, wp = W + 2 * pad;
    const size_t plane = (size_t)H * W;
    const int n_in = NC + NF + NCF + (mask ? 1 : 0) + (var ? 1 : 0);
    float *rows = malloc(sizeof(float) * (size_t)5 * n_in * wp);
    float *acc = malloc(sizeof(float) * (size_t)W * (5 + NC));
    if (!rows || !acc) { free(rows); free(acc); return 1; }
    float *e = acc, *ec = acc + W, *wq = acc + 2 * W, *den = acc + 3 * W, *vnum = acc + 4 * W, *num = acc + 5 * W;
    const int o_feat = NC, o_cf = NC + NF, o_mask = o_cf + NCF, o_var = o_mask + (mask ? 1 : 0);

    for (int row = row0; row < row1; ++row) {
        const int b = row / H, y = row % H;
        for (int j = 0; j < 5; ++j) {
            const int qy = clampi(y + (j - 2) * step, 0, H - 1);
            float *base = rows + (size_t)j * n_in * wp;
            int ch = 0;
            for (int c = 0; c < NC; ++c, ++ch)
                pad_row(base + (size_t)ch * wp, color + ((size_t)b * NC + c) * plane + (size_t)qy * W, W, pad);
            for (int c = 0; c < NF; ++c, ++ch)
                pad_row(base + (size_t)ch * wp, feat + ((size_t)b * NF + c) * plane + (size_t)qy * W, W, pad);
            for (int c = 0; c < NCF; ++c, ++ch)
                pad_row(base + (size_t)ch * wp, cfeat + ((size_t)b * NCF + c) * plane + (size_t)qy * W, W, pad);
            if (mask) { pad_row(base + (size_t)ch * wp, mask + (size_t)b * plane + (size_t)qy * W, W, pad); ++ch; }
            if (var) pad_row(base + (size_t)ch * wp, var + (size_t)b * plane + (size_t)qy * W, W, pad);
        }
        const float *centre = rows + (size_t)2 * n_in * wp + pad;  /* row y, unshifted */
        const float *m_c = mask ? centre + (size_t)o_mask * wp : NULL;
        const size_t at = (size_t)b * plane + (size_t)y * W;
        const float *cfac = cfactor ? cfactor + at : NULL;

        for (int x = 0; x < W; ++x) { den[x] = 0.0f; vnum[x] = 0.0f; }
        for (int x = 0; x < W * NC; ++x) num[x] = 0.0f;
        for (int j = 0; j < 5; ++j) {
            const float *src = rows + (size_t)j * n_in * wp + pad;
            for (int i = 0; i < 5; ++i) {
                const int ox = (i - 2) * step;
                const float h = B3[j] * B3[i];
                for (int x = 0; x < W; ++x) e[x] = 0.0f;
                for (int c = 0; c < NF; ++c) {
                    const float *restrict fq = src + (size_t)(o_feat + c) * wp + ox;
                    const float *restrict fp = centre + (size_t)(o_feat + c) * wp;
                    const float k = gscale ? gscale[gindex[c]] : 1.0f;
                    if (factor) {
                        const float *restrict a = factor + ((size_t)b * NGF + group_of[c]) * plane + (size_t)y * W;
                        for (int x = 0; x < W; ++x) { float d = fq[x] - fp[x]; e[x] += (k * a[x]) * (d * d); }
                    } else {
                        for (int x = 0; x < W; ++x) { float d = fq[x] - fp[x]; e[x] += k * (d * d); }
                    }
                }
                if (NCF) {
                    for (int x = 0; x < W; ++x) ec[x] = 0.0f;
                    for (int c = 0; c < NCF; ++c) {
                        const float *restrict gq = src + (size_t)(o_cf + c) * wp + ox;
                        const float *restrict gp = centre + (size_t)(o_cf + c) * wp;
                        if (cmode == 1)
                            for (int x = 0; x < W; ++x) { float d = gq[x] - gp[x]; ec[x] += d * d; }
                        else
                            for (int x = 0; x < W; ++x) ec[x] += fabsf(gq[x] - gp[x]);
                    }
                    if (cfac)
                        for (int x = 0; x < W; ++x) ec[x] *= cscale * cfac[x];
                    else if (cscale != 1.0f)
                        for (int x = 0; x < W; ++x) ec[x] *= cscale;
                    if (m_c)  /* an invalid centre has no colour to compare */
                        for (int x = 0; x < W; ++x) e[x] += m_c[x] > 0.0f ? ec[x] : 0.0f;
                    else
                        for (int x = 0; x < W; ++x) e[x] += ec[x];
                }
                for (int x = 0; x < W; ++x) wq[x] = exp_neg(e[x]) * h;
                if (mask) {
                    const float *restrict mq = src + (size_t)o_mask * wp + ox;
                    for (int x = 0; x < W; ++x) wq[x] *= mq[x];
                }
                for (int x = 0; x < W; ++x) den[x] += wq[x];
                for (int c = 0; c < NC; ++c) {
                    const float *restrict cq = src + (size_t)c * wp + ox;
                    float *restrict nm = num + (size_t)c * W;
                    for (int x = 0; x < W; ++x) nm[x] += wq[x] * cq[x];
                }
                if (var) {
                    const float *restrict vq = src + (size_t)o_var * wp + ox;
                    for (int x = 0; x < W; ++x) vnum[x] += wq[x] * wq[x] * vq[x];
                }
            }
        }
        for (int c = 0; c < NC; ++c) {
            float *restrict o = out + ((size_t)b * NC + c) * plane + (size_t)y * W;
            const float *restrict nm = num + (size_t)c * W;
            for (int x = 0; x < W; ++x) o[x] = nm[x] / (den[x] > 1e-30f ? den[x] : 1e-30f);
        }
        if (den_out) memcpy(den_out + at, den, (size_t)W * sizeof(float));
        if (var && var_out)
            for (int x = 0; x < W; ++x) {
                float d = den[x];
                var_out[at + x] = d > 1e-15f ? vnum[x] / (d * d) : 0.0f;
            }
    }
    free(rows);
    free(acc);
    return 0;
}
