/* Winograd F(6x6, 3x3) tile transforms for the weight gradient of a 3x3, stride-1 conv (romnistereo).
 *
 * dW = G^T [sum over 6x6 output tiles of (A dY A^T) * (B^T X B)] G: these functions write the two transformed tile
 * sets, point-major, for one band of tile rows; the sum over tiles is then 64 GEMMs (torch / MKL). Written in C
 * because in torch ops the transforms are a strided copy plus two small batched products per side, memory-bound
 * passes that took ~2/3 of the weight gradient's time; here each tile row is gathered once into a small buffer that
 * stays in L1/L2 and transformed with the sparse rows of A and B^T (the loops over tiles vectorise).
 *
 * Layouts (float32, contiguous): x [B, C, H, W], g [B, O, Ho, Wo]; outputs v [64, C, T] and u [64, O, T] with
 * T = B * rows * tx tiles, tile t = (b * rows + r) * tx + k (tile row y0 + r, tile column k), transform point
 * p = i * 8 + j. Channels c_lo .. c_hi only, so that callers split the channels over threads.
 * Returns 0, or 1 when the scratch buffer cannot be allocated. Called through the operator romni::winograd_tiles
 * (ops.py), which checks the shapes, layouts and that u and v hold the band's tiles. */
#include <stdlib.h>
#include <string.h>

#define R restrict

/* The 8 rows of B^T d, for 8 input rows of n values. */
static void bt8(const float *R i0, const float *R i1, const float *R i2, const float *R i3, const float *R i4,
                const float *R i5, const float *R i6, const float *R i7, float *R o0, float *R o1, float *R o2,
                float *R o3, float *R o4, float *R o5, float *R o6, float *R o7, long n) {
    for (long k = 0; k < n; ++k) {
        float d0 = i0[k], d1 = i1[k], d2 = i2[k], d3 = i3[k], d4 = i4[k], d5 = i5[k], d6 = i6[k], d7 = i7[k];
        o0[k] = d0 - d6 + 5.25f * (d4 - d2);
        o7[k] = d7 - d1 + 5.25f * (d3 - d5);
        float a = d2 + d6 - 4.25f * d4, b = d1 + d5 - 4.25f * d3;
        o1[k] = a + b;
        o2[k] = a - b;
        a = 0.25f * d2 - 1.25f * d4 + d6;
        b = 0.5f * d1 - 2.5f * d3 + 2.0f * d5;
        o3[k] = a + b;
        o4[k] = a - b;
        a = 4.0f * d2 - 5.0f * d4 + d6;
        b = 2.0f * d1 - 2.5f * d3 + 0.5f * d5;
        o5[k] = a + b;
        o6[k] = a - b;
    }
}

/* The 8 rows of A d, for 6 input rows of n values. */
static void a6(const float *R i0, const float *R i1, const float *R i2, const float *R i3, const float *R i4,
               const float *R i5, float *R o0, float *R o1, float *R o2, float *R o3, float *R o4, float *R o5,
               float *R o6, float *R o7, long n) {
    for (long k = 0; k < n; ++k) {
        float d0 = i0[k], d1 = i1[k], d2 = i2[k], d3 = i3[k], d4 = i4[k], d5 = i5[k];
        o0[k] = d0;
        o7[k] = d5;
        float e = d0 + d2 + d4, f = d1 + d3 + d5;
        o1[k] = e + f;
        o2[k] = e - f;
        e = d0 + 4.0f * d2 + 16.0f * d4;
        f = 2.0f * d1 + 8.0f * d3 + 32.0f * d5;
        o3[k] = e + f;
        o4[k] = e - f;
        e = d0 + 0.25f * d2 + 0.0625f * d4;
        f = 0.5f * d1 + 0.125f * d3 + 0.03125f * d5;
        o5[k] = e + f;
        o6[k] = e - f;
    }
}

/* Rows [first, first + count) of one channel plane [h, w], gathered as tiles: P[rr][j][k] = plane[first + rr]
 * [step * k + j - left], zero outside the plane; count x width x tx values. */
static void gather(const float *plane, long h, long w, long first, long count, long width, long left, long step,
                   long tx, float *P) {
    for (long rr = 0; rr < count; ++rr) {
        float *prow = P + rr * width * tx;
        long y = first + rr;
        if (y < 0 || y >= h) {
            memset(prow, 0, sizeof(float) * width * tx);
            continue;
        }
        const float *src = plane + y * w;
        for (long j = 0; j < width; ++j) {
            float *pj = prow + j * tx;
            for (long k = 0; k < tx; ++k) {
                long x = step * k + j - left;
                pj[k] = (x >= 0 && x < w) ? src[x] : 0.0f;
            }
        }
    }
}

/* A 1-D transform applied to `width` rows of n values (in: rows `is` floats apart) giving 8 rows (`os` apart). */
typedef void (*rows_fn)(const float *in, long is, float *out, long os, long n);

static void bt8_rows(const float *i, long is, float *o, long os, long n) {
    bt8(i, i + is, i + 2 * is, i + 3 * is, i + 4 * is, i + 5 * is, i + 6 * is, i + 7 * is,
        o, o + os, o + 2 * os, o + 3 * os, o + 4 * os, o + 5 * os, o + 6 * os, o + 7 * os, n);
}

static void a6_rows(const float *i, long is, float *o, long os, long n) {
    a6(i, i + is, i + 2 * is, i + 3 * is, i + 4 * is, i + 5 * is,
       o, o + os, o + 2 * os, o + 3 * os, o + 4 * os, o + 5 * os, o + 6 * os, o + 7 * os, n);
}

/* M X M^T of the width x width tiles at stride 6 of maps src [B, C, H, W] (tile row r starts at map row
 * 6 * (y0 + r) - top, tile column k at map column 6k - left; zeros outside) -> out [64, C, T]. */
static int transform_tiles(const float *src, long B, long C, long H, long W, long top, long left, long y0, long rows,
                           long tx, long c_lo, long c_hi, long width, rows_fn transform, float *out) {
    long T = B * rows * tx, L = width * tx;
    float *P = malloc(sizeof(float) * (width + 8) * L);
    if (!P) return 1;
    float *Q = P + width * L;
    long ps = C * T; /* from one transform point to the next in out */
    for (long b = 0; b < B; ++b)
        for (long c = c_lo; c < c_hi; ++c)
            for (long r = 0; r < rows; ++r) {
                gather(src + (b * C + c) * H * W, H, W, 6 * (y0 + r) - top, width, width, left, 6, tx, P);
                /* Down the tiles' rows (all columns of every tile at once), then along each row. */
                transform(P, L, Q, L, L);
                float *o = out + c * T + (b * rows + r) * tx;
                for (long i = 0; i < 8; ++i)
                    transform(Q + i * L, tx, o + 8 * i * ps, ps, tx);
            }
    free(P);
    return 0;
}

/* B^T X B of the 8x8 input tiles (stride 6, the conv's padding ph, pw) of tile rows y0 .. y0 + rows -> v. */
int romni_winograd_input_tiles(const float *x, long B, long C, long H, long W, long ph, long pw, long y0, long rows,
                               long tx, long c_lo, long c_hi, float *v) {
    return transform_tiles(x, B, C, H, W, ph, pw, y0, rows, tx, c_lo, c_hi, 8, bt8_rows, v);
}

/* A dY A^T of the 6x6 output-gradient tiles (zero past the map's edges) of tile rows y0 .. y0 + rows -> u. */
int romni_winograd_grad_tiles(const float *g, long B, long O, long Ho, long Wo, long y0, long rows, long tx,
                              long c_lo, long c_hi, float *u) {
    return transform_tiles(g, B, O, Ho, Wo, 0, 0, y0, rows, tx, c_lo, c_hi, 6, a6_rows, u);
}
