/* The analytic sphere tests of torchpt/geometry/spheres.py on the CPU, for rays
 * [r0, r1): every sphere against a ray in registers, where eager torch makes some forty
 * passes over (rays x spheres) arrays.
 *
 *   closest:  t[i] = the nearest sphere hit (inf: none), idx[i] = its sphere (-1: none;
 *             ties go to the lower index)
 *   occluded: hit[i] = some sphere lies at t < t_max[i]
 *
 * Sphere s is |u| = 0.5 for u = A[s] x + b[s] (A (S, 3, 3) row-major, b (S, 3)); the ray
 * is mapped into that space and met there with the stable form of Ray Tracing Gems
 * ch. 7, step for step as kernels.ray_unit_sphere (the results agree to rounding).
 * Each function exists for float and double (suffix _f32 / _f64).
 */
#include <math.h>
#include <stdint.h>

#define DEFINE_SPHERES(T, SUFFIX, SQRT)                                                                 \
    static inline T unit_sphere_##SUFFIX(const T o[3], const T d[3]) {                                  \
        const T a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];                                            \
        const T b = o[0] * d[0] + o[1] * d[1] + o[2] * d[2];                                            \
        const T a_safe = a > 0 ? a : (T)1;                                                              \
        const T k = b / a_safe;                                                                         \
        const T c0 = o[0] - k * d[0], c1 = o[1] - k * d[1], c2 = o[2] - k * d[2];                       \
        const T disc = a * ((T)0.25 - (c0 * c0 + c1 * c1 + c2 * c2));                                   \
        if (!(disc >= 0 && a > 0)) return (T)INFINITY;                                                  \
        const T sq = SQRT(disc);                                                                        \
        const T c = (o[0] * o[0] + o[1] * o[1] + o[2] * o[2]) - (T)0.25;                                \
        const T qq = -(b + (b >= 0 ? sq : -sq));                                                        \
        const T t0 = c / (qq == 0 ? (T)1 : qq), t1 = qq / a_safe;                                       \
        if (t0 != t0 || t1 != t1) return (T)INFINITY;                                                   \
        const T lo = t0 < t1 ? t0 : t1, hi = t0 < t1 ? t1 : t0;                                         \
        return lo > 0 ? lo : (hi > 0 ? hi : (T)INFINITY);                                               \
    }                                                                                                   \
                                                                                                        \
    static inline T sphere_t_##SUFFIX(const T *A, const T *b, const T *o, const T *d) {                 \
        T oo[3], dd[3];                                                                                 \
        for (int r = 0; r < 3; ++r) {                                                                   \
            oo[r] = A[3 * r] * o[0] + A[3 * r + 1] * o[1] + A[3 * r + 2] * o[2] + b[r];                 \
            dd[r] = A[3 * r] * d[0] + A[3 * r + 1] * d[1] + A[3 * r + 2] * d[2];                        \
        }                                                                                               \
        return unit_sphere_##SUFFIX(oo, dd);                                                            \
    }                                                                                                   \
                                                                                                        \
    int spheres_closest_##SUFFIX(int64_t r0, int64_t r1, const T *o, const T *d, int S, const T *A,     \
                                 const T *b, T *t_out, int64_t *idx_out) {                              \
        for (int64_t i = r0; i < r1; ++i) {                                                             \
            T best = (T)INFINITY;                                                                       \
            int64_t arg = -1;                                                                           \
            for (int s = 0; s < S; ++s) {                                                               \
                const T t = sphere_t_##SUFFIX(A + 9 * s, b + 3 * s, o + 3 * i, d + 3 * i);              \
                if (t < best) {                                                                         \
                    best = t;                                                                           \
                    arg = s;                                                                            \
                }                                                                                       \
            }                                                                                           \
            t_out[i] = best;                                                                            \
            idx_out[i] = arg;                                                                           \
        }                                                                                               \
        return 0;                                                                                       \
    }                                                                                                   \
                                                                                                        \
    int spheres_occluded_##SUFFIX(int64_t r0, int64_t r1, const T *o, const T *d, const T *t_max, int S, \
                                  const T *A, const T *b, uint8_t *hit) {                               \
        for (int64_t i = r0; i < r1; ++i) {                                                             \
            uint8_t h = 0;                                                                              \
            for (int s = 0; s < S && !h; ++s)                                                           \
                h = sphere_t_##SUFFIX(A + 9 * s, b + 3 * s, o + 3 * i, d + 3 * i) < t_max[i];           \
            hit[i] = h;                                                                                 \
        }                                                                                               \
        return 0;                                                                                       \
    }

DEFINE_SPHERES(float, f32, sqrtf)
DEFINE_SPHERES(double, f64, sqrt)
