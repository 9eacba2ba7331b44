/* The sampler's integer work on the CPU, for rows [r0, r1): the same 32-bit arithmetic
 * as torchpt/sampling.py (which states each step), so the numbers are equal bit for bit.
 *
 *   uniform_rows:  out[i, d] = unit(h32(h32(key[i] ^ salt) ^ dim_salt[d]))
 *   pairs_rows:    out[i, p, 0..1] = the scrambled Sobol pair p of sample index[i] in the
 *                  pixel stream h32(h32(seed) ^ pixel[i] ^ 0x5BD1E995), salted by salt[p]
 *
 * unit(b) = (b >> 8) * 2^-24, exact in float32 and float64 (out_f64 picks which).
 * Integers arrive as int32 (keys, salts; the bounce's salt and the seed as one-element
 * arrays, so the caller reads nothing back) or int64 (sample indices, pixels: their low
 * 32 bits count, as torch's int32 cast keeps them).
 */
#include <stdint.h>

static inline uint32_t h32(uint32_t x) {  /* Wellons' lowbias32 */
    x ^= x >> 16;
    x *= 0x7FEB352Du;
    x ^= x >> 15;
    x *= 0x846CA68Bu;
    return x ^ (x >> 16);
}

static inline uint32_t rev32(uint32_t x) {
    x = ((x >> 1) & 0x55555555u) | ((x & 0x55555555u) << 1);
    x = ((x >> 2) & 0x33333333u) | ((x & 0x33333333u) << 2);
    x = ((x >> 4) & 0x0F0F0F0Fu) | ((x & 0x0F0F0F0Fu) << 4);
    x = ((x >> 8) & 0x00FF00FFu) | ((x & 0x00FF00FFu) << 8);
    return (x >> 16) | (x << 16);
}

static inline uint32_t lk_permute(uint32_t x, uint32_t seed) {  /* Laine-Karras, even multipliers */
    x += seed;
    x ^= x * 0x6C50B47Cu;
    x ^= x * 0xB82F1E52u;
    x ^= x * 0xC7AFE638u;
    x ^= x * 0x8D22F6E6u;
    return x;
}

static inline uint32_t sobol1(uint32_t i, const int32_t *tab) {  /* tab: 4 x 256 XOR tables */
    return (uint32_t)tab[i & 255] ^ (uint32_t)tab[256 + ((i >> 8) & 255)] ^
           (uint32_t)tab[512 + ((i >> 16) & 255)] ^ (uint32_t)tab[768 + (i >> 24)];
}

/* Rows in blocks: each step below is a loop over a block's rows, which the compiler
 * vectorises (the per-row chain of hashes and scrambles written as one loop body does
 * not vectorise across its short inner loops). */
#define BLOCK 256

static inline void store_block(void *out, int64_t first, int64_t stride, const uint32_t *bits, int n, int out_f64) {
    if (out_f64) {
        double *o = (double *)out + first;
        for (int j = 0; j < n; ++j) o[j * stride] = (double)(bits[j] >> 8) * (1.0 / 16777216.0);
    } else {
        float *o = (float *)out + first;
        for (int j = 0; j < n; ++j) o[j * stride] = (float)(bits[j] >> 8) * (1.0f / 16777216.0f);
    }
}

int uniform_rows(int64_t r0, int64_t r1, const int32_t *key, const int32_t *salt, const int32_t *dim_salt, int dims,
                 int out_f64, void *out) {
    uint32_t base[BLOCK], bits[BLOCK];
    for (int64_t i0 = r0; i0 < r1; i0 += BLOCK) {
        int n = (int)(r1 - i0 < BLOCK ? r1 - i0 : BLOCK);
        for (int j = 0; j < n; ++j) base[j] = h32((uint32_t)key[i0 + j] ^ (uint32_t)salt[0]);
        for (int d = 0; d < dims; ++d) {
            uint32_t ds = (uint32_t)dim_salt[d];
            for (int j = 0; j < n; ++j) bits[j] = h32(base[j] ^ ds);
            store_block(out, i0 * dims + d, dims, bits, n, out_f64);
        }
    }
    return 0;
}

int pairs_rows(int64_t r0, int64_t r1, const int64_t *index, const int64_t *pixel, const int32_t *seed_bits,
               const int32_t *salt, int npairs, const int32_t *sobol1_rev, int out_f64, void *out) {
    uint32_t seed = h32((uint32_t)seed_bits[0]);
    uint32_t key[BLOCK], idx[BLOCK], sh[BLOCK], x0[BLOCK], x1[BLOCK];
    for (int64_t i0 = r0; i0 < r1; i0 += BLOCK) {
        int n = (int)(r1 - i0 < BLOCK ? r1 - i0 : BLOCK);
        for (int j = 0; j < n; ++j) {
            key[j] = h32(seed ^ ((uint32_t)pixel[i0 + j] ^ 0x5BD1E995u));
            idx[j] = rev32((uint32_t)index[i0 + j]);
        }
        for (int p = 0; p < npairs; ++p) {
            uint32_t s = (uint32_t)salt[p];
            for (int j = 0; j < n; ++j) {
                uint32_t h = h32(key[j] ^ s);
                uint32_t shuffled = rev32(lk_permute(idx[j], h32(h ^ 0x1B873593u)));
                sh[j] = shuffled;
                x0[j] = rev32(lk_permute(shuffled, h32(h ^ 0xCC9E2D51u)));
            }
            for (int j = 0; j < n; ++j) sh[j] = sobol1(sh[j], sobol1_rev);
            for (int j = 0; j < n; ++j) {
                uint32_t h = h32(key[j] ^ s);
                x1[j] = rev32(lk_permute(sh[j], h32(h ^ 0xE6546B64u)));
            }
            store_block(out, (i0 * npairs + p) * 2, 2 * npairs, x0, n, out_f64);
            store_block(out, (i0 * npairs + p) * 2 + 1, 2 * npairs, x1, n, out_f64);
        }
    }
    return 0;
}
