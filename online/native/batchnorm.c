/* Training-mode batch norm (+ ReLU) of an (M, C) matrix of voxels over its rows, for the
 * channels_last_3d volumes of the 3D part (see online/batchnorm.py), in bf16 or float32.
 *
 * The matrix is walked as a flat array of n = M·C values in lanes of LANES (a multiple of C):
 * value i belongs to channel i % C, so lane j always holds channel j % C and the per-lane sums
 * vectorize; the lanes are folded into channels by the caller. Every function works on the
 * flat range [i0, i1), i0 and i1 multiples of LANES or i1 = n, so that threads can split it.
 *
 * bf16 is stored as uint16 (the top half of a float32); float32 → bf16 rounds to nearest
 * even, as PyTorch does.
 */
#include <stdint.h>
#include <string.h>

#define LANES 128

static inline float bf2f(uint16_t b) {
    uint32_t u = (uint32_t)b << 16;
    float f;
    memcpy(&f, &u, 4);
    return f;
}

static inline uint16_t f2bf(float f) {
    uint32_t u;
    memcpy(&u, &f, 4);
    if ((u & 0x7fffffffu) > 0x7f800000u) return (uint16_t)((u >> 16) | 0x40u); /* NaN stays */
    u += 0x7fffu + ((u >> 16) & 1u);
    return (uint16_t)(u >> 16);
}

static inline float load(const void *p, int bf16, long i) {
    return bf16 ? bf2f(((const uint16_t *)p)[i]) : ((const float *)p)[i];
}

static inline void store(void *p, int bf16, long i, float v) {
    if (bf16)
        ((uint16_t *)p)[i] = f2bf(v);
    else
        ((float *)p)[i] = v;
}

/* per-lane Σx and Σx² over [i0, i1) into sum[LANES], sumsq[LANES] (double) */
void rigd_bn_stats(const void *x, int bf16, long i0, long i1, double *sum, double *sumsq) {
    float s[LANES], q[LANES];
    for (int j = 0; j < LANES; j++) s[j] = q[j] = 0.0f;
    double ds[LANES] = {0}, dq[LANES] = {0};
    long i = i0;
    /* float partial sums over blocks of 64 rows of lanes, then added in double */
    while (i + LANES <= i1) {
        long end = i + 64L * LANES;
        if (end > i1) end = i1 - (i1 - i) % LANES;
        for (; i < end; i += LANES) {
            if (bf16) {
                const uint16_t *b = (const uint16_t *)x + i;
                for (int j = 0; j < LANES; j++) {
                    const float v = bf2f(b[j]);
                    s[j] += v;
                    q[j] += v * v;
                }
            } else {
                const float *f = (const float *)x + i;
                for (int j = 0; j < LANES; j++) {
                    s[j] += f[j];
                    q[j] += f[j] * f[j];
                }
            }
        }
        for (int j = 0; j < LANES; j++) {
            ds[j] += s[j];
            dq[j] += q[j];
            s[j] = q[j] = 0.0f;
        }
    }
    for (int j = 0; i < i1; i++, j++) {
        const float v = load(x, bf16, i);
        ds[j] += v;
        dq[j] += (double)v * v;
    }
    memcpy(sum, ds, sizeof ds);
    memcpy(sumsq, dq, sizeof dq);
}

/* y = max(x·scale + shift, 0 if relu) per lane (scale, shift: LANES floats) */
void rigd_bn_forward(const void *x, void *y, int bf16, long i0, long i1, const float *scale,
                     const float *shift, int relu) {
    const float lo = relu ? 0.0f : -__builtin_inff();
    long i = i0;
    for (; i + LANES <= i1; i += LANES) {
        if (bf16) {
            const uint16_t *b = (const uint16_t *)x + i;
            uint16_t *o = (uint16_t *)y + i;
            for (int j = 0; j < LANES; j++) {
                const float v = bf2f(b[j]) * scale[j] + shift[j];
                o[j] = f2bf(v > lo ? v : lo);
            }
        } else {
            const float *f = (const float *)x + i;
            float *o = (float *)y + i;
            for (int j = 0; j < LANES; j++) {
                const float v = f[j] * scale[j] + shift[j];
                o[j] = v > lo ? v : lo;
            }
        }
    }
    for (int j = 0; i < i1; i++, j++) {
        const float v = load(x, bf16, i) * scale[j] + shift[j];
        store(y, bf16, i, v > lo ? v : lo);
    }
}

/* The backward's loops, inlined with constant (bf16, has_y) so that each of the four
 * variants compiles to branch-free vector code. */
static inline float grad_at(const void *gy, const void *y, int bf16, int has_y, long i) {
    const float g = load(gy, bf16, i);
    return has_y ? (load(y, bf16, i) > 0.0f ? g : 0.0f) : g;
}

static inline void sums_impl(const void *x, const void *gy, const void *y, const int bf16,
                             const int has_y, long i0, long i1, const float *mean,
                             double *sum_g, double *sum_gx) {
    double dg[LANES] = {0}, dgx[LANES] = {0};
    float sg[LANES], sgx[LANES];
    for (int j = 0; j < LANES; j++) sg[j] = sgx[j] = 0.0f;
    long i = i0;
    while (i + LANES <= i1) {
        long end = i + 64L * LANES;
        if (end > i1) end = i1 - (i1 - i) % LANES;
        for (; i < end; i += LANES) {
            for (int j = 0; j < LANES; j++) {
                const float g = grad_at(gy, y, bf16, has_y, i + j);
                sg[j] += g;
                sgx[j] += g * (load(x, bf16, i + j) - mean[j]);
            }
        }
        for (int j = 0; j < LANES; j++) {
            dg[j] += sg[j];
            dgx[j] += sgx[j];
            sg[j] = sgx[j] = 0.0f;
        }
    }
    for (int j = 0; i < i1; i++, j++) {
        const float g = grad_at(gy, y, bf16, has_y, i);
        dg[j] += g;
        dgx[j] += (double)g * (load(x, bf16, i) - mean[j]);
    }
    memcpy(sum_g, dg, sizeof dg);
    memcpy(sum_gx, dgx, sizeof dgx);
}

/* per-lane Σg and Σg·(x − mean) with g = gy masked by y > 0 when y is given (the ReLU) */
void rigd_bn_backward_sums(const void *x, const void *gy, const void *y, int bf16, long i0,
                           long i1, const float *mean, double *sum_g, double *sum_gx) {
    if (bf16 && y) sums_impl(x, gy, y, 1, 1, i0, i1, mean, sum_g, sum_gx);
    else if (bf16) sums_impl(x, gy, y, 1, 0, i0, i1, mean, sum_g, sum_gx);
    else if (y) sums_impl(x, gy, y, 0, 1, i0, i1, mean, sum_g, sum_gx);
    else sums_impl(x, gy, y, 0, 0, i0, i1, mean, sum_g, sum_gx);
}

static inline void dx_impl(const void *x, const void *gy, const void *y, void *gx,
                           const int bf16, const int has_y, long i0, long i1,
                           const float *mean, const float *a, const float *shift,
                           const float *slope) {
    long i = i0;
    for (; i + LANES <= i1; i += LANES)
        for (int j = 0; j < LANES; j++)
            store(gx, bf16, i + j,
                  a[j] * grad_at(gy, y, bf16, has_y, i + j) - shift[j]
                      - (load(x, bf16, i + j) - mean[j]) * slope[j]);
    for (int j = 0; i < i1; i++, j++)
        store(gx, bf16, i,
              a[j] * grad_at(gy, y, bf16, has_y, i) - shift[j]
                  - (load(x, bf16, i) - mean[j]) * slope[j]);
}

/* gx = a·g − shift − (x − mean)·slope per lane, g masked as in rigd_bn_backward_sums */
void rigd_bn_backward_dx(const void *x, const void *gy, const void *y, void *gx, int bf16,
                         long i0, long i1, const float *mean, const float *a,
                         const float *shift, const float *slope) {
    if (bf16 && y) dx_impl(x, gy, y, gx, 1, 1, i0, i1, mean, a, shift, slope);
    else if (bf16) dx_impl(x, gy, y, gx, 1, 0, i0, i1, mean, a, shift, slope);
    else if (y) dx_impl(x, gy, y, gx, 0, 1, i0, i1, mean, a, shift, slope);
    else dx_impl(x, gy, y, gx, 0, 0, i0, i1, mean, a, shift, slope);
}
