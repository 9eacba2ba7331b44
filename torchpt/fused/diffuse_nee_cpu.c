/* The diffuse bounce with next-event estimation on the CPU, for rows [r0, r1): the same
 * steps as torchpt/fused/diffuse_nee.py's Triton kernel and, in the same order, as the
 * torch reference (PathTracer._scatter_rows with LightSampler._sample_area), in float32.
 *
 * Per row: the shading frame of n (Duff et al.), the cosine sample of u[1..2] on wi's
 * side and its leak guard, the offset ray origin; the light group by power (u[4] against
 * the group CDF), a closed convex group's facing face by its alias table, the point on
 * the light triangle (u[5..6]), the BSDF's value and density there, the power-heuristic
 * weight and the shadow ray (t_max 0 and no contribution where it is unusable).
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

typedef struct {
    const float *cdf, *pmf, *pack, *emission, *group_pmf, *plane_n, *plane_off, *alias_prob, *face_pmf;
    const int64_t *group_prim, *local, *tri_mat, *slot, *code_base, *alias_col, *cull_prim;
    int64_t groups, planes, faces;
    int culled;
} Lights;

static inline float offset1(float p, float n, float absolute, float near, float int_scale) {
    /* rays.offset_origin for float32, one component. */
    int32_t of_i = (int32_t)(int_scale * n);
    int32_t bits;
    memcpy(&bits, &p, 4);
    bits = p < 0 ? bits - of_i : bits + of_i;
    float p_i;
    memcpy(&p_i, &bits, 4);
    return fabsf(p) < near ? p + absolute * n : p_i;
}

int diffuse_nee_rows(int64_t r0, int64_t r1, const float *dir, const float *thr, const float *pos, const float *nrm,
                     const float *geo, const int64_t *mid, const float *u, int64_t u_stride, const uint8_t *valid,
                     const float *color, const Lights *L, float absolute, float near, float int_scale,
                     float *out_dir, float *out_org, float *out_w, float *out_pdf, float *sh_org, float *sh_dir,
                     float *sh_tmax, float *sh_c, uint8_t *usable_out) {
    const float INV_PI = 0.3183098861837907f;
    for (int64_t i = r0; i < r1; ++i) {
        const float *d = dir + 3 * i, *n = nrm + 3 * i, *g = geo + 3 * i, *p = pos + 3 * i, *ui = u + i * u_stride;
        const float *a = color + 3 * mid[i];
        float sign = n[2] >= 0 ? 1.0f : -1.0f;
        float fa = -1.0f / (sign + n[2]);
        float fb = n[0] * n[1] * fa;
        float s[3] = {1.0f + sign * n[0] * n[0] * fa, sign * fb, -sign * n[0]};
        float t[3] = {fb, sign + n[1] * n[1] * fa, -n[1]};
        float ww[3] = {-d[0], -d[1], -d[2]};
        /* Only wi's normal component is read: the diffuse lobe does not depend on the rest. */
        float wiz = n[0] * ww[0] + n[1] * ww[1] + n[2] * ww[2];
        float cos_i_geo = ww[0] * g[0] + ww[1] * g[1] + ww[2] * g[2];

        /* cosine sample: sampling.concentric_disk, cosine_hemisphere */
        float cx = 2.0f * ui[1] - 1.0f, cy = 2.0f * ui[2] - 1.0f;
        int use_x = fabsf(cx) > fabsf(cy);
        float safe_x = cx == 0 ? 1.0f : cx, safe_y = cy == 0 ? 1.0f : cy;
        float r = use_x ? cx : cy;
        float phi = use_x ? 0.7853981633974483f * (cy / safe_x) : 1.5707963267948966f - 0.7853981633974483f * (cx / safe_y);
        if (cx == 0 && cy == 0) r = 0.0f;
        float lx = r * cosf(phi), ly = r * sinf(phi);
        float lz = sqrtf(fmaxf(1.0f - (lx * lx + ly * ly), 0.0f));
        if (wiz < 0) lz = -lz;
        float pdf = fabsf(lz) * INV_PI;
        float ox = s[0] * lx + t[0] * ly + n[0] * lz;
        float oy = s[1] * lx + t[1] * ly + n[1] * lz;
        float oz = s[2] * lx + t[2] * ly + n[2] * lz;
        float norm = fmaxf(sqrtf(ox * ox + oy * oy + oz * oz), 1e-30f);
        ox /= norm;
        oy /= norm;
        oz /= norm;
        float cos_o_geo = ox * g[0] + oy * g[1] + oz * g[2];
        int ok = ((lz * wiz < 0) == (cos_o_geo * cos_i_geo < 0)) && cos_o_geo != 0 && pdf > 0;
        float side = cos_o_geo >= 0 ? 1.0f : -1.0f;
        out_dir[3 * i] = ox;
        out_dir[3 * i + 1] = oy;
        out_dir[3 * i + 2] = oz;
        for (int k = 0; k < 3; ++k) {
            out_org[3 * i + k] = offset1(p[k], g[k] * side, absolute, near, int_scale);
            out_w[3 * i + k] = ok ? a[k] : 0.0f;
        }
        out_pdf[i] = pdf;

        /* the light: a group by power, then (culled groups) the facing face, then its point */
        float x = ui[4] * L->cdf[L->groups - 1];
        int64_t lo = 0, hi = L->groups;
        while (lo < hi) { /* searchsorted(cdf, x, right=True) */
            int64_t m = (lo + hi) / 2;
            if (L->cdf[m] <= x) lo = m + 1; else hi = m;
        }
        int64_t gi = lo < L->groups - 1 ? lo : L->groups - 1;
        int64_t prim = L->group_prim[gi];
        float pmf = L->pmf[prim];
        if (L->culled) {
            float g_pmf = L->group_pmf[gi];
            float v = ui[4];
            if (L->groups > 1) {
                float below = gi > 0 ? L->cdf[gi - 1] : 0.0f;
                v = fminf(fmaxf((x - below) / fmaxf(g_pmf, 1e-30f), 0.0f), 1.0f - 5.960464477539063e-08f);
            }
            int64_t sl = L->slot[prim];
            int culled = sl >= 0;
            if (sl < 0) sl = 0;
            int64_t code = 0;
            for (int64_t j = 0; j < L->planes; ++j) {
                const float *pn = L->plane_n + 3 * (sl * L->planes + j);
                float dist = p[0] * pn[0] + p[1] * pn[1] + p[2] * pn[2] - L->plane_off[sl * L->planes + j];
                if (dist > 0) code += (int64_t)1 << j;
            }
            int64_t row = L->code_base[sl] + code;
            float xk = v * (float)L->faces;
            int64_t col = (int64_t)xk;
            if (col > L->faces - 1) col = L->faces - 1;
            int64_t at = row * L->faces + col;
            if (!((xk - (float)col) < L->alias_prob[at])) col = L->alias_col[at];
            if (culled) {
                prim = L->cull_prim[sl * L->faces + col];
                pmf = g_pmf * L->face_pmf[row * L->faces + col];
            }
        }
        float su = sqrtf(ui[5]);
        float b1 = su * (1.0f - ui[6]), b2 = su * ui[6];
        const float *pk = L->pack + 13 * L->local[prim];
        float e[3], q[3];
        for (int k = 0; k < 3; ++k) {
            q[k] = pk[k] + b1 * pk[3 + k] + b2 * pk[6 + k];
            e[k] = q[k] - p[k];
        }
        float dist = sqrtf(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
        float inv = 1.0f / fmaxf(dist, 1e-30f);
        e[0] *= inv;
        e[1] *= inv;
        e[2] *= inv;
        float cos_l = fabsf(e[0] * pk[9] + e[1] * pk[10] + e[2] * pk[11]);
        float l_pdf = dist * dist / (fmaxf(pk[12], 1e-30f) * fmaxf(cos_l, 1e-30f));
        l_pdf = (cos_l > 1e-7f ? l_pdf : 0.0f) * pmf;
        int lit = isfinite(l_pdf) && l_pdf > 0 && dist > 0;
        if (!lit) {
            l_pdf = 0.0f;
            dist = 0.0f;
        }
        const float *em = L->emission + 3 * L->tri_mat[prim];

        float woz = n[0] * e[0] + n[1] * e[1] + n[2] * e[2];
        int same = wiz * woz > 0;
        float cos_o = fabsf(woz) * INV_PI;
        float b_pdf = same ? cos_o : 0.0f;
        float l2 = l_pdf * l_pdf;
        float w_mis = l2 / fmaxf(l2 + b_pdf * b_pdf, 1e-30f);
        float cos_l_geo = e[0] * g[0] + e[1] * g[1] + e[2] * g[2];
        int use = l_pdf > 0 && ((cos_l_geo * cos_i_geo > 0) == (woz * wiz > 0));
        if (valid) use = use && valid[i];
        float scale = w_mis / fmaxf(l_pdf, 1e-30f);
        float c[3], cmax = 0.0f;
        for (int k = 0; k < 3; ++k) {
            c[k] = thr[3 * i + k] * (same ? a[k] * cos_o : 0.0f) * (lit ? em[k] : 0.0f) * scale;
            cmax = fmaxf(cmax, fabsf(c[k]));
        }
        use = use && cmax > 0;
        float side_l = cos_l_geo >= 0 ? 1.0f : -1.0f;
        for (int k = 0; k < 3; ++k) {
            sh_org[3 * i + k] = offset1(p[k], g[k] * side_l, absolute, near, int_scale);
            sh_dir[3 * i + k] = e[k];
            sh_c[3 * i + k] = use ? c[k] : 0.0f;
        }
        sh_tmax[i] = use ? dist * (1.0f - 1e-4f) : 0.0f;
        usable_out[i] = (uint8_t)use;
    }
    return 0;
}
