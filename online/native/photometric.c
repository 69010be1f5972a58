/* The photometric loss L_P = mean over pixels of clamp((1 - SSIM(x, y)) / 2, 0, 1) and its
 * gradient with respect to x, in one pass per image plane (see online/native/__init__.py).
 *
 * x: P planes of H×W (the warped images, float32, contiguous); y: Q planes (the targets),
 * plane p of x is compared with plane p % Q of y. SSIM uses w×w box means (w odd, r = w / 2)
 * over reflection padding (PyTorch's "reflect": index -1 is index 1), as online/losses.py.
 *
 * For each plane: the five box moments μx, μxx, μxy, μy, μyy; the per-pixel loss; where the
 * clamp passes the gradient, the partial derivatives of S with respect to μx, μxx, μxy,
 * scaled by dL/dS = -scale/2; their adjoint box filter Bᵀ; and
 *     dL/dx = Bᵀ(∂L/∂μx) + 2x·Bᵀ(∂L/∂μxx) + y·Bᵀ(∂L/∂μxy).
 * Everything stays in per-plane scratch buffers (a few MiB), not in whole-batch maps: the
 * PyTorch version of the same arithmetic is two dozen passes over (k·B, 3, H, W) tensors.
 *
 * Sums per plane are returned in double; the caller divides by the pixel count.
 */
#include <stdlib.h>
#include <string.h>

static inline int refl(int t, int n) {
    if (t < 0) return -t;
    if (t >= n) return 2 * (n - 1) - t;
    return t;
}

/* out[j] = sum_{d=-r..r} v[refl(j + d)], j < n; vp: scratch of n + 2r */
static void box_row(const float *v, float *out, float *vp, int n, int r) {
    for (int t = 0; t < n + 2 * r; t++) vp[t] = v[refl(t - r, n)];
    for (int j = 0; j < n; j++) out[j] = vp[j];
    for (int d = 1; d <= 2 * r; d++) {
        const float *s = vp + d;
        for (int j = 0; j < n; j++) out[j] += s[j];
    }
}

/* the adjoint of box_row: out[m] = sum_j sum_d [refl(j + d) = m] u[j]; acc: scratch n + 2r */
static void box_row_adj(const float *u, float *out, float *acc, int n, int r) {
    memset(acc, 0, sizeof(float) * (size_t)(n + 2 * r));
    for (int d = 0; d <= 2 * r; d++) {
        float *a = acc + d;
        for (int j = 0; j < n; j++) a[j] += u[j];
    }
    for (int m = 0; m < n; m++) out[m] = acc[m + r];
    for (int t = 0; t < r; t++) out[r - t] += acc[t];                       /* t - r < 0 */
    for (int t = n + r; t < n + 2 * r; t++) out[2 * (n - 1) - (t - r)] += acc[t];  /* ≥ n */
}

/* vertical box over rows of an H×W map: out row i = sum_d in row refl(i + d) */
static void box_cols(const float *in, float *out, int h, int w, int r) {
    for (int i = 0; i < h; i++) {
        float *o = out + (size_t)i * w;
        memcpy(o, in + (size_t)refl(i - r, h) * w, sizeof(float) * (size_t)w);
        for (int d = -r + 1; d <= r; d++) {
            const float *s = in + (size_t)refl(i + d, h) * w;
            for (int j = 0; j < w; j++) o[j] += s[j];
        }
    }
}

/* the adjoint of box_cols: out row m = sum over (i, d) with refl(i + d) = m of in row i */
static void box_cols_adj(const float *in, float *out, int h, int w, int r) {
    memset(out, 0, sizeof(float) * (size_t)h * w);
    for (int i = 0; i < h; i++) {
        const float *s = in + (size_t)i * w;
        for (int d = -r; d <= r; d++) {
            float *o = out + (size_t)refl(i + d, h) * w;
            for (int j = 0; j < w; j++) o[j] += s[j];
        }
    }
}

/* 2D box sums (not means) of n maps of h×w: rows then columns; tmp: n·h·w, row: w + 2r */
static void box2d(float *const *in, float *const *out, int n, float *tmp, float *row,
                  int h, int w, int r) {
    for (int k = 0; k < n; k++) {
        for (int i = 0; i < h; i++)
            box_row(in[k] + (size_t)i * w, tmp + (size_t)i * w, row, w, r);
        box_cols(tmp, out[k], h, w, r);
    }
}

/* Returns 0, or -1 when scratch memory could not be allocated. */
int rigd_photometric(const float *x, const float *y, float *gx, double *plane_sums,
                     int p0, int p1, int q, int h, int w, int window, float c1, float c2,
                     float grad_scale) {
    const int r = window / 2;
    const size_t hw = (size_t)h * w;
    /* scratch: x², x·y, y² products (3), moments (5), box tmp (1), partials / adjoints (3) */
    float *buf = malloc(sizeof(float) * (hw * 12 + (size_t)(w + 2 * r) + (size_t)(h + 2 * r)));
    if (!buf) return -1;
    float *xx = buf, *xy = buf + hw, *yy = buf + 2 * hw;
    float *mx = buf + 3 * hw, *mxx = buf + 4 * hw, *mxy = buf + 5 * hw;
    float *my = buf + 6 * hw, *myy = buf + 7 * hw, *tmp = buf + 8 * hw;
    float *ga = buf + 9 * hw, *gb = buf + 10 * hw, *gc = buf + 11 * hw;
    float *row = buf + 12 * hw;
    const float inv_n = 1.0f / (float)(window * window);

    for (int p = p0; p < p1; p++) {
        const float *xp = x + (size_t)p * hw;
        const float *yp = y + (size_t)(p % q) * hw;
        for (size_t i = 0; i < hw; i++) {
            xx[i] = xp[i] * xp[i];
            xy[i] = xp[i] * yp[i];
            yy[i] = yp[i] * yp[i];
        }
        float *ins[5] = {(float *)xp, xx, xy, (float *)yp, yy};
        float *outs[5] = {mx, mxx, mxy, my, myy};
        box2d(ins, outs, 5, tmp, row, h, w, r);

        /* dL/dS = -grad_scale / 2 where the clamp passes it, times the 1/w² of the means */
        const float g = -0.5f * grad_scale * inv_n;
        for (size_t i = 0; i < hw; i++) {
            const float ux = mx[i] * inv_n, uxx = mxx[i] * inv_n, uxy = mxy[i] * inv_n;
            const float uy = my[i] * inv_n, uyy = myy[i] * inv_n;
            const float n1 = 2.0f * ux * uy + c1;
            const float n2 = 2.0f * (uxy - ux * uy) + c2;
            const float d1 = ux * ux + uy * uy + c1;
            const float d2 = (uxx - ux * ux) + (uyy - uy * uy) + c2;
            const float inv = 1.0f / (d1 * d2);
            const float s = n1 * n2 * inv;
            const float l = (1.0f - s) * 0.5f;
            tmp[i] = l < 0.0f ? 0.0f : (l > 1.0f ? 1.0f : l);
            /* clamp(l, 0, 1) passes the gradient on [0, 1], ends included (as PyTorch's) */
            const float m = (l >= 0.0f && l <= 1.0f) ? g : 0.0f;
            gc[i] = m * 2.0f * n1 * inv;                       /* ∂S/∂μxy = 2·n1 / (d1·d2) */
            gb[i] = -m * s * d1 * inv;                         /* ∂S/∂μxx = -S / d2 */
            ga[i] = m * (2.0f * uy * (n2 - n1) * inv           /* ∂S/∂μx */
                         - 2.0f * ux * s * (d2 - d1) * inv);
        }
        double sum = 0.0;
        for (size_t i = 0; i < hw; i++) sum += tmp[i];
        plane_sums[p] = sum;
        if (!gx) continue;

        /* the adjoint box filter of the three partial maps: columns, then rows */
        float *gs[3] = {ga, gb, gc};
        for (int k = 0; k < 3; k++) {
            box_cols_adj(gs[k], tmp, h, w, r);
            for (int i = 0; i < h; i++)
                box_row_adj(tmp + (size_t)i * w, gs[k] + (size_t)i * w, row, w, r);
        }
        float *out = gx + (size_t)p * hw;
        for (size_t i = 0; i < hw; i++)
            out[i] = ga[i] + 2.0f * xp[i] * gb[i] + yp[i] * gc[i];
    }
    free(buf);
    return 0;
}
