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
 * Sums per plane are returned in double; the caller divides by the pixel count. Windows up to
 * 31 px (MAX_WINDOW in __init__.py).
 */
#include <stdlib.h>
#include <string.h>

static inline int refl(int t, int n) {
    if (t < 0) return -t;
    if (t >= n) return 2 * (n - 1) - t;
    return t;
}

/* out[j] = Σ_k rows[k][j] for j < w: one pass with the sums in registers (a loop of
 * `out[j] += row[j]` passes is bound by its stores), unrolled for the 5-px window's 5 rows */
static void sum_rows(const float *const *rows, int n, float *restrict out, int w) {
    int k = 0;
    if (n >= 5) {
        const float *a = rows[0], *b = rows[1], *c = rows[2], *d = rows[3], *e = rows[4];
        for (int j = 0; j < w; j++) out[j] = a[j] + b[j] + c[j] + d[j] + e[j];
        k = 5;
    } else if (n >= 3) {
        const float *a = rows[0], *b = rows[1], *c = rows[2];
        for (int j = 0; j < w; j++) out[j] = a[j] + b[j] + c[j];
        k = 3;
    } else {
        memcpy(out, rows[0], sizeof(float) * (size_t)w);
        k = 1;
    }
    for (; k + 2 <= n; k += 2) {
        const float *a = rows[k], *b = rows[k + 1];
        for (int j = 0; j < w; j++) out[j] += a[j] + b[j];
    }
    for (; k < n; k++) {
        const float *a = rows[k];
        for (int j = 0; j < w; j++) out[j] += a[j];
    }
}

/* out[j] = sum_{d=-r..r} v[refl(j + d)], j < n; vp: scratch of n + 2r */
static void box_row(const float *v, float *out, float *vp, int n, int r) {
    memcpy(vp + r, v, sizeof(float) * (size_t)n);
    for (int t = 0; t < r; t++) {
        vp[t] = v[r - t];                        /* refl(t - r) */
        vp[n + r + t] = v[n - 2 - t];            /* refl(n + t) */
    }
    const float *shifted[32];
    for (int d = 0; d <= 2 * r; d++) shifted[d] = vp + d;
    sum_rows(shifted, 2 * r + 1, out, n);
}

/* the adjoint of box_row: out[m] = sum_j sum_d [refl(j + d) = m] u[j]; acc: scratch n + 2r */
static void box_row_adj(const float *u, float *out, float *acc, int n, int r) {
    /* acc[t] = Σ_d u[t - d] (t < n + 2r): the valid box over u zero-padded by 2r, built in
     * out's scratch tail; then the reflection folds the padding back */
    float *up = acc + n + 2 * r;  /* n + 4r floats of scratch after acc */
    memset(up, 0, sizeof(float) * (size_t)(2 * r));
    memcpy(up + 2 * r, u, sizeof(float) * (size_t)n);
    memset(up + 2 * r + n, 0, sizeof(float) * (size_t)(2 * r));
    const float *shifted[32];
    for (int d = 0; d <= 2 * r; d++) shifted[d] = up + 2 * r - d;
    sum_rows(shifted, 2 * r + 1, acc, n + 2 * r);
    memcpy(out, acc + r, sizeof(float) * (size_t)n);
    for (int t = 0; t < r; t++) out[r - t] += acc[t];                       /* t - r < 0 */
    for (int t = n + r; t < n + 2 * r; t++) out[2 * (n - 1) - (t - r)] += acc[t];  /* ≥ n */
}

/* One row of the loss from its five box sums mom (5 rows of w: x, xx, xy, y, yy): the
 * clamped per-pixel loss into lrow and ∂L/∂μ (x, xx, xy) into part (3 rows of w). The sum of
 * lrow is taken by the caller: an in-order float reduction here would keep the compiler from
 * vectorising the loop. */
static void ssim_row(const float *restrict mom, float *restrict part, float *restrict lrow,
                     int w, float inv_n, float c1, float c2, float gscale) {
    for (int j = 0; j < w; j++) {
        const float ux = mom[j] * inv_n, uxx = mom[w + j] * inv_n;
        const float uxy = mom[2 * w + j] * inv_n, uy = mom[3 * w + j] * inv_n;
        const float uyy = mom[4 * w + j] * inv_n;
        const float n1 = 2.0f * ux * uy + c1;
        const float n2 = 2.0f * (uxy - ux * uy) + c2;
        const float d1 = ux * ux + uy * uy + c1;
        const float d2 = (uxx - ux * ux) + (uyy - uy * uy) + c2;
        const float inv = 1.0f / (d1 * d2);
        const float s = n1 * n2 * inv;
        const float l = (1.0f - s) * 0.5f;
        /* a ternary, not fminf/fmaxf: their NaN rules keep gcc from vectorising the loop */
        lrow[j] = l < 0.0f ? 0.0f : (l > 1.0f ? 1.0f : l);
        /* clamp(l, 0, 1) passes the gradient on [0, 1], ends included (as PyTorch's) */
        const float g = (l >= 0.0f) & (l <= 1.0f) ? gscale : 0.0f;
        part[2 * w + j] = g * 2.0f * n1 * inv;         /* ∂S/∂μxy = 2·n1 / (d1·d2) */
        part[w + j] = -g * s * d1 * inv;               /* ∂S/∂μxx = -S / d2 */
        part[j] = g * (2.0f * uy * (n2 - n1) * inv     /* ∂S/∂μx */
                       - 2.0f * ux * s * (d2 - d1) * inv);
    }
}

/* Rows of the vertical adjoint: the source rows i and offsets d with refl(i + d) = m, i.e.
 * i + d = m, i + d = -m (reflected at the top) or i + d = 2(h - 1) - m (at the bottom). The
 * three row maps (already through the horizontal adjoint) are gathered into acc0..acc2. */
static void gather_rows(float *const *src, float *const *acc, int m, int h, int w, int r) {
    int rows[96], n = 0;
    for (int d = -r; d <= r; d++) {
        const int cand[3] = {m - d, -m - d, 2 * (h - 1) - m - d};
        for (int c = 0; c < 3; c++) {
            const int i = cand[c];
            if (i < 0 || i >= h) continue;
            const int t = i + d;
            /* the candidate must land on m through the matching case of refl */
            if ((c == 0 && (t < 0 || t >= h)) || (c == 1 && !(t < 0 && m > 0))
                || (c == 2 && !(t >= h && m < h - 1)))
                continue;
            rows[n++] = i;
        }
    }
    for (int k = 0; k < 3; k++) {
        const float *ptr[96];
        for (int e = 0; e < n; e++) ptr[e] = src[k] + (size_t)rows[e] * w;
        sum_rows(ptr, n, acc[k], w);
    }
}

/* Returns 0, or -1 when scratch memory could not be allocated.
 *
 * Rows stream through small buffers: the horizontal box sums of the 5 quantities for the last
 * 2r + 1 input rows (a ring), one row of moments at a time, its partial derivatives through
 * the horizontal adjoint into three plane buffers, and the vertical adjoint gathered for each
 * output row as soon as its source rows exist (2r rows behind). The data a row needs is then
 * still in cache; the earlier whole-plane passes moved ~40 planes of memory per image plane. */
int rigd_photometric(const float *x, const float *y, float *gx, double *plane_sums,
                     int p0, int p1, int q, int h, int w, int window, float c1, float c2,
                     float grad_scale) {
    const int r = window / 2, ring = 2 * r + 1;
    /* wp: the scratch row of box_row (w + 2r) and box_row_adj (2w + 6r) */
    const size_t hw = (size_t)h * w, wp = 2 * (size_t)w + 6 * (size_t)r;
    /* ring 5·ring rows, 3 product rows, 3 partial rows, 3 gather rows, 5 moment rows, a
     * padded scratch row,
     * and the three horizontally-adjointed partial planes */
    const size_t rows = (size_t)5 * ring + 14;
    float *buf = malloc(sizeof(float) * (rows * (size_t)w + wp + 3 * hw));
    double *colsum = malloc(sizeof(double) * (size_t)w);
    if (!buf || !colsum) {
        free(buf);
        free(colsum);
        return -1;
    }
    float *ringb = buf;
    float *prod = ringb + (size_t)5 * ring * w;          /* xx, xy, yy of one row */
    float *part = prod + (size_t)3 * w;                  /* ∂L/∂μx, ∂L/∂μxx, ∂L/∂μxy of one row */
    float *accb = part + (size_t)3 * w;                  /* the gathered vertical adjoint */
    float *mom = accb + (size_t)3 * w;                   /* the 5 moments of one row */
    float *pad = mom + (size_t)5 * w;
    float *hp[3] = {pad + wp, pad + wp + hw, pad + wp + 2 * hw};
    float *acc[3] = {accb, accb + w, accb + 2 * (size_t)w};
    const float inv_n = 1.0f / (float)(window * window);
    /* dL/dS = -grad_scale / 2 where the clamp passes it, times the 1/w² of the means */
    const float gscale = -0.5f * grad_scale * inv_n;

    for (int p = p0; p < p1; p++) {
        const float *xp = x + (size_t)p * hw;
        const float *yp = y + (size_t)(p % q) * hw;
        float *out = gx ? gx + (size_t)p * hw : NULL;
        memset(colsum, 0, sizeof(double) * (size_t)w);
        int next_t = 0, next_m = 0;
        for (int i = 0; i < h; i++) {
            /* the horizontal sums of every input row the window of row i reaches */
            const int need = i + r < h ? i + r : h - 1;
            for (; next_t <= need; next_t++) {
                const float *xr = xp + (size_t)next_t * w, *yr = yp + (size_t)next_t * w;
                for (int j = 0; j < w; j++) {
                    prod[j] = xr[j] * xr[j];
                    prod[w + j] = xr[j] * yr[j];
                    prod[2 * w + j] = yr[j] * yr[j];
                }
                const float *src[5] = {xr, prod, prod + w, yr, prod + 2 * w};
                const int slot = next_t % ring;
                for (int k = 0; k < 5; k++)
                    box_row(src[k], ringb + ((size_t)k * ring + slot) * w, pad, w, r);
            }
            /* the row's moments: the vertical sums of the ring rows its window covers */
            for (int k = 0; k < 5; k++) {
                const float *src[32];
                for (int d = -r; d <= r; d++)
                    src[d + r] = ringb + ((size_t)k * ring + refl(i + d, h) % ring) * w;
                sum_rows(src, ring, mom + (size_t)k * w, w);
            }
            float *lrow = acc[0];
            ssim_row(mom, part, lrow, w, inv_n, c1, c2, gscale);
            for (int j = 0; j < w; j++) colsum[j] += lrow[j];  /* vectorised, in double */
            if (!out) continue;
            for (int k = 0; k < 3; k++)
                box_row_adj(part + (size_t)k * w, hp[k] + (size_t)i * w, pad, w, r);
            /* output rows whose sources (rows ≤ m + r) are all done */
            for (; next_m < h && (next_m + r <= i || i == h - 1); next_m++) {
                const int m = next_m;
                gather_rows(hp, acc, m, h, w, r);
                const float *xr = xp + (size_t)m * w, *yr = yp + (size_t)m * w;
                float *o = out + (size_t)m * w;
                for (int j = 0; j < w; j++)
                    o[j] = acc[0][j] + 2.0f * xr[j] * acc[1][j] + yr[j] * acc[2][j];
            }
        }
        double sum = 0.0;
        for (int j = 0; j < w; j++) sum += colsum[j];
        plane_sums[p] = sum;
    }
    free(colsum);
    free(buf);
    return 0;
}
