/* The correlation pyramid's lookup and its gradient (romnistereo.accel.corr), one pass over the pixels. Called
 * through the operators romni::corr_lookup and romni::corr_lookup_backward (ops.py), which check the shapes,
 * layouts and dtypes, that every level with its zero planes lies inside P and that the samples fit MAX_CHANNELS.
 *
 * flat [N, P]: every pixel's pyramid row (N = B * h * w pixels; level l's planes at first[l] .. first[l] + n_l - 1,
 * framed by a zero plane on either side); pos [N]: the estimate in level-0 planes. Level l is sampled at
 * pos / 2^l + k - r (k = 0 .. 2r), linearly between the integer taps beside it; taps beyond the frame read its
 * zero plane. The samples are written channel-major, out [B, levels * (2r + 1), h * w] (what the motion encoder's
 * 1x1 conv reads), instead of the [B, h, w, levels, 2r + 1] of a torch gather that then needs a transposing copy.
 * Pixels p_lo .. p_hi only, so that callers split them over threads. At most MAX_CHANNELS samples per pixel. */
#include <math.h>
#include <stdint.h>
#include <string.h>

/* The level's first tap (clamped into its frame) and the fraction; taps t .. t + 2r + 1 then clamp at the top. */
static long first_tap(float pos, float scale, long radius, float *frac) {
    float x = pos * scale;
    float x0 = floorf(x);
    *frac = x - x0;
    /* Far outside the frame every tap is clamped alike; clamping first keeps the conversion defined. */
    x0 = fminf(fmaxf(x0, -1048576.0f), 1048576.0f);
    return (long)x0 - radius;
}

static long clamp_tap(long t, long size) {
    return t < -1 ? -1 : (t > size ? size : t);
}

/* Pixels per block: a block's samples are gathered pixel by pixel into a [channels][BLOCK] buffer (9 KB at 36
 * channels, in L1) and stored as runs of BLOCK values per channel. Storing each pixel's 36 samples straight into
 * the 36 planes, h * w floats apart, puts every store in the same L1 set (a multiple of 4 KB apart) and is much
 * slower (BENCHMARKS.md, "Kernel measurements"). */
#define BLOCK 64
#define MAX_CHANNELS 256

/* Pixels in the block from p0 (pixel q0 of its batch element): at most BLOCK, within p_hi and the element. */
static long block_length(long p0, long p_hi, long q0, long hw) {
    long n = p_hi - p0;
    if (n > BLOCK) n = BLOCK;
    return n > hw - q0 ? hw - q0 : n;
}

void romni_corr_lookup(const float *flat, const float *pos, long B, long hw, long P, long levels, const int64_t *first,
                       const int64_t *size, long radius, long p_lo, long p_hi, float *out) {
    (void)B; /* implied by the pixel range */
    long taps = 2 * radius + 1, channels = levels * taps;
    float buf[MAX_CHANNELS * BLOCK];
    for (long p0 = p_lo; p0 < p_hi;) {
        long b = p0 / hw, q0 = p0 - b * hw, n = block_length(p0, p_hi, q0, hw);
        for (long j = 0; j < n; ++j) {
            const float *row = flat + (p0 + j) * P;
            float scale = 1.0f;
            for (long l = 0; l < levels; ++l, scale *= 0.5f) {
                float w;
                long t = first_tap(pos[p0 + j], scale, radius, &w);
                const float *lv = row + first[l];
                float prev = lv[clamp_tap(t, size[l])];
                for (long k = 0; k < taps; ++k) {
                    float next = lv[clamp_tap(t + k + 1, size[l])];
                    /* torch.lerp's two-sided form */
                    buf[(l * taps + k) * BLOCK + j] = w < 0.5f ? prev + w * (next - prev)
                                                               : next - (next - prev) * (1.0f - w);
                    prev = next;
                }
            }
        }
        float *o = out + b * channels * hw + q0;
        for (long c = 0; c < channels; ++c)
            memcpy(o + c * hw, buf + c * BLOCK, sizeof(float) * n);
        p0 += n;
    }
}

void romni_corr_lookup_backward(const float *grad, const float *pos, long B, long hw, long P, long levels,
                                const int64_t *first, const int64_t *size, long radius, long p_lo, long p_hi,
                                float *buffer) {
    (void)B; /* implied by the pixel range */
    long taps = 2 * radius + 1, channels = levels * taps;
    float buf[MAX_CHANNELS * BLOCK];
    for (long p0 = p_lo; p0 < p_hi;) {
        long b = p0 / hw, q0 = p0 - b * hw, n = block_length(p0, p_hi, q0, hw);
        const float *g = grad + b * channels * hw + q0;
        for (long c = 0; c < channels; ++c)
            memcpy(buf + c * BLOCK, g + c * hw, sizeof(float) * n);
        for (long j = 0; j < n; ++j) {
            float *row = buffer + (p0 + j) * P;
            float scale = 1.0f;
            for (long l = 0; l < levels; ++l, scale *= 0.5f) {
                float w;
                long t = first_tap(pos[p0 + j], scale, radius, &w);
                float *lv = row + first[l];
                for (long k = 0; k < taps; ++k) {
                    float gk = buf[(l * taps + k) * BLOCK + j];
                    lv[clamp_tap(t + k, size[l])] += gk * (1.0f - w);
                    lv[clamp_tap(t + k + 1, size[l])] += w * gk;
                }
            }
        }
        p0 += n;
    }
}
