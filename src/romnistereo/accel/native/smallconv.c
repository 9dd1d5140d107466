/* 3x3 convolutions of 4 channels to 4 channels, channels-last, "same" padding (= the dilation), stride 1: the
 * extractor's 17 layers at C = 4 (romnistereo.accel.smallconv). oneDNN runs them far from the memory or FMA bound
 * (BENCHMARKS.md, "Kernel measurements"), because its kernels vectorise over channels and 4 channels fill half a
 * vector.
 *
 * Here a 256-bit register holds two adjacent pixels' 4 channels. A product's input channel i is an in-lane
 * broadcast (vpermilps) of the loaded pixel pair, multiplied by the tap's weight row (4 outputs, in both lanes):
 * two pixels take 4 shuffles and 4 FMAs per tap, with the accumulators in registers for all 9 taps.
 *
 * Layouts: x, out, g [rows = n * h, w, 4] (NHWC); the forward weights wt [9 taps (ky, kx)][4 in][4 out]; the input
 * gradient is this forward conv of the output gradient with the flipped, transposed weights (the caller builds
 * them). Each call takes output rows r_lo .. r_hi - 1 of the n * h, so that callers split them over threads.
 * Without AVX2 + FMA the scalar loops run (romni_smallconv_vectorised() says which). Called through the operators
 * romni::smallconv3x3 and romni::smallconv3x3_weight_grad (ops.py), which check the shapes and layouts. */
#include <string.h>

#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#define SMALLCONV_AVX2 1
#else
#define SMALLCONV_AVX2 0
#endif

#define CH 4

int romni_smallconv_vectorised(void) { return SMALLCONV_AVX2; }

/* One output pixel, every tap checked against the borders (the border columns, and the scalar build). */
static void conv_pixel(const float *x, const float *wt, const float *bias, long img, long h, long w, long d,
                       long y, long xw, float *o) {
    float acc[CH];
    for (long c = 0; c < CH; ++c) acc[c] = bias ? bias[c] : 0.0f;
    for (long ky = 0; ky < 3; ++ky) {
        const long yy = y + (ky - 1) * d;
        if (yy < 0 || yy >= h) continue;
        for (long kx = 0; kx < 3; ++kx) {
            const long xx = xw + (kx - 1) * d;
            if (xx < 0 || xx >= w) continue;
            const float *ip = x + ((img * h + yy) * w + xx) * CH;
            const float *wk = wt + (ky * 3 + kx) * CH * CH;
            for (long i = 0; i < CH; ++i)
                for (long c = 0; c < CH; ++c) acc[c] += ip[i] * wk[i * CH + c];
        }
    }
    memcpy(o, acc, sizeof acc);
}

void romni_smallconv_forward(const float *x, const float *wt, const float *bias, long n, long h, long w, long d,
                             long r_lo, long r_hi, float *out) {
    (void)n;
#if SMALLCONV_AVX2
    __m256 wv[9 * CH];
    for (long k = 0; k < 9 * CH; ++k) wv[k] = _mm256_broadcast_ps((const __m128 *)(wt + k * CH));
    const __m256 b2 = bias ? _mm256_broadcast_ps((const __m128 *)bias) : _mm256_setzero_ps();
#endif
    for (long r = r_lo; r < r_hi; ++r) {
        const long img = r / h, y = r % h;
        float *orow = out + r * w * CH;
        long xw = 0;
#if SMALLCONV_AVX2
        const float *rows[3];
        int valid[3];
        for (long ky = 0; ky < 3; ++ky) {
            const long yy = y + (ky - 1) * d;
            valid[ky] = yy >= 0 && yy < h;
            rows[ky] = x + (img * h + (valid[ky] ? yy : 0)) * w * CH;
        }
        for (; xw < d && xw < w; ++xw) conv_pixel(x, wt, bias, img, h, w, d, y, xw, orow + xw * CH);
        /* Blocks of 4 pixel pairs, then single pairs, while every tap of the pair is inside the row. */
        for (; xw + 8 + d <= w; xw += 8) {
            __m256 a0 = b2, a1 = b2, a2 = b2, a3 = b2;
            for (long ky = 0; ky < 3; ++ky) {
                if (!valid[ky]) continue;
                for (long kx = 0; kx < 3; ++kx) {
                    const float *ip = rows[ky] + (xw + (kx - 1) * d) * CH;
                    const __m256 *wk = wv + (ky * 3 + kx) * CH;
                    const __m256 v0 = _mm256_loadu_ps(ip), v1 = _mm256_loadu_ps(ip + 8);
                    const __m256 v2 = _mm256_loadu_ps(ip + 16), v3 = _mm256_loadu_ps(ip + 24);
#define SMALLCONV_TAP(imm, k)                                                  \
    a0 = _mm256_fmadd_ps(_mm256_permute_ps(v0, imm), wk[k], a0);                \
    a1 = _mm256_fmadd_ps(_mm256_permute_ps(v1, imm), wk[k], a1);                \
    a2 = _mm256_fmadd_ps(_mm256_permute_ps(v2, imm), wk[k], a2);                \
    a3 = _mm256_fmadd_ps(_mm256_permute_ps(v3, imm), wk[k], a3);
                    SMALLCONV_TAP(0x00, 0)
                    SMALLCONV_TAP(0x55, 1)
                    SMALLCONV_TAP(0xAA, 2)
                    SMALLCONV_TAP(0xFF, 3)
#undef SMALLCONV_TAP
                }
            }
            _mm256_storeu_ps(orow + xw * CH, a0);
            _mm256_storeu_ps(orow + xw * CH + 8, a1);
            _mm256_storeu_ps(orow + xw * CH + 16, a2);
            _mm256_storeu_ps(orow + xw * CH + 24, a3);
        }
        for (; xw + 2 + d <= w; xw += 2) {
            __m256 a = b2;
            for (long ky = 0; ky < 3; ++ky) {
                if (!valid[ky]) continue;
                for (long kx = 0; kx < 3; ++kx) {
                    const __m256 v = _mm256_loadu_ps(rows[ky] + (xw + (kx - 1) * d) * CH);
                    const __m256 *wk = wv + (ky * 3 + kx) * CH;
                    a = _mm256_fmadd_ps(_mm256_permute_ps(v, 0x00), wk[0], a);
                    a = _mm256_fmadd_ps(_mm256_permute_ps(v, 0x55), wk[1], a);
                    a = _mm256_fmadd_ps(_mm256_permute_ps(v, 0xAA), wk[2], a);
                    a = _mm256_fmadd_ps(_mm256_permute_ps(v, 0xFF), wk[3], a);
                }
            }
            _mm256_storeu_ps(orow + xw * CH, a);
        }
#endif
        for (; xw < w; ++xw) conv_pixel(x, wt, bias, img, h, w, d, y, xw, orow + xw * CH);
    }
}

/* The weight and bias gradients over output rows r_lo .. r_hi - 1, added to sums (float64, the caller's partial
 * sums): sums[(t * 4 + i) * 4 + o] += sum_p x[p + offset_t][i] g[p][o] for the 9 taps t = (ky, kx), and
 * sums[144 + o] += sum_p g[p][o]. Each row is summed in float32 (at most w products per tap), then in float64. */
void romni_smallconv_weight_grad(const float *x, const float *g, long n, long h, long w, long d, long r_lo,
                                 long r_hi, double *sums) {
    (void)n;
    for (long r = r_lo; r < r_hi; ++r) {
        const long img = r / h, y = r % h;
        const float *grow = g + r * w * CH;
        float row[9 * CH * CH + CH];
        memset(row, 0, sizeof row);
        for (long ky = 0; ky < 3; ++ky) {
            const long yy = y + (ky - 1) * d;
            if (yy < 0 || yy >= h) continue;
            const float *xrow = x + (img * h + yy) * w * CH;
            for (long kx = 0; kx < 3; ++kx) {
                const long off = (kx - 1) * d;
                /* Output pixels whose tap lies inside the row. */
                const long lo = off < 0 ? -off : 0, hi = off > 0 ? w - off : w;
                float *acc = row + (ky * 3 + kx) * CH * CH;
                long p = lo;
#if SMALLCONV_AVX2
                __m256 s0 = _mm256_setzero_ps(), s1 = s0, s2 = s0, s3 = s0;
                for (; p + 2 <= hi; p += 2) {
                    const __m256 gv = _mm256_loadu_ps(grow + p * CH);
                    const __m256 xv = _mm256_loadu_ps(xrow + (p + off) * CH);
                    s0 = _mm256_fmadd_ps(_mm256_permute_ps(xv, 0x00), gv, s0);
                    s1 = _mm256_fmadd_ps(_mm256_permute_ps(xv, 0x55), gv, s1);
                    s2 = _mm256_fmadd_ps(_mm256_permute_ps(xv, 0xAA), gv, s2);
                    s3 = _mm256_fmadd_ps(_mm256_permute_ps(xv, 0xFF), gv, s3);
                }
                const __m256 s[4] = {s0, s1, s2, s3};
                for (long i = 0; i < CH; ++i) {
                    float lanes[8];
                    _mm256_storeu_ps(lanes, s[i]);
                    for (long o = 0; o < CH; ++o) acc[i * CH + o] += lanes[o] + lanes[CH + o];
                }
#endif
                for (; p < hi; ++p) {
                    const float *xp = xrow + (p + off) * CH, *gp = grow + p * CH;
                    for (long i = 0; i < CH; ++i)
                        for (long o = 0; o < CH; ++o) acc[i * CH + o] += xp[i] * gp[o];
                }
            }
        }
        float *bacc = row + 9 * CH * CH;
        for (long p = 0; p < w; ++p)
            for (long o = 0; o < CH; ++o) bacc[o] += grow[p * CH + o];
        for (long k = 0; k < 9 * CH * CH + CH; ++k) sums[k] += row[k];
    }
}
