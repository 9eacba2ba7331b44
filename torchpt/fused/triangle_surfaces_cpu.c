/* The surface at triangle hits on the CPU, for rows [r0, r1): the same steps as
 * SurfaceEvaluator._triangles in torchpt/geometry/surface.py, in float32. From the hit
 * triangle tri[i] and its barycentrics (b1, b2): the position v0 + b1 e1 + b2 e2, the face
 * normal, the shading normal (the corner normals interpolated and normalised, the face
 * normal where that points into the surface or there are none), the material and the uv
 * (the corner uvs interpolated, or (b1, b2) where there are none).
 */
#include <math.h>
#include <stdint.h>

int triangle_surface_rows(int64_t r0, int64_t r1, const int64_t *tri, const float *bary, const float *v0,
                          const float *e1, const float *e2, const float *ng, const float *nrm, const float *uvs,
                          const int64_t *mat, float *out_p, float *out_ng, float *out_ns, int64_t *out_mat,
                          float *out_uv) {
    for (int64_t i = r0; i < r1; ++i) {
        int64_t t = tri[i];
        float b1 = bary[2 * i], b2 = bary[2 * i + 1];
        float b0 = 1 - b1 - b2;
        const float *v = v0 + 3 * t, *a = e1 + 3 * t, *c = e2 + 3 * t, *g = ng + 3 * t;
        float s[3] = {g[0], g[1], g[2]};
        for (int k = 0; k < 3; ++k) {
            out_p[3 * i + k] = v[k] + b1 * a[k] + b2 * c[k];
            out_ng[3 * i + k] = g[k];
        }
        if (nrm) {
            const float *n = nrm + 9 * t;
            float l[3];
            for (int k = 0; k < 3; ++k) l[k] = b0 * n[k] + b1 * n[3 + k] + b2 * n[6 + k];
            float norm = fmaxf(sqrtf(l[0] * l[0] + l[1] * l[1] + l[2] * l[2]), 1e-30f);
            for (int k = 0; k < 3; ++k) l[k] /= norm;
            if (l[0] * g[0] + l[1] * g[1] + l[2] * g[2] > 0)
                for (int k = 0; k < 3; ++k) s[k] = l[k];
        }
        for (int k = 0; k < 3; ++k) out_ns[3 * i + k] = s[k];
        out_mat[i] = mat[t];
        if (uvs) {
            const float *u = uvs + 6 * t;
            out_uv[2 * i] = b0 * u[0] + b1 * u[2] + b2 * u[4];
            out_uv[2 * i + 1] = b0 * u[1] + b1 * u[3] + b2 * u[5];
        } else {
            out_uv[2 * i] = b1;
            out_uv[2 * i + 1] = b2;
        }
    }
    return 0;
}
