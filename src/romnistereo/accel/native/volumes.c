/* The backward pass of one opposite adaptive blend (romnistereo.accel.volumes._OppositeVolumes), fused. Called
 * through the operator romni::blend_backward (ops.py), which checks the shapes, layouts and dtypes and C.
 *
 * A blend at point p: out = w * (S_1 - S_2) + S_2, w = sigmoid(w2 . h + b2), h = relu(P_1 + P_2 + b1), with the
 * forward pass's diff = S_1 - S_2, hidden = h [points, C] and weight = w [points] saved. The gradient of out is
 * G = g_ref (the reference blend only, where given) + g_corr / sqrt(C) * other (the other blend's output). In torch
 * ops this is a dozen passes over [points, C] volumes (39 MB each at paper size, C = 4) per blend; here it is one.
 *
 * second = 0: g_vol = G w (the first camera's gradient), g_hid = the hidden layer's gradient (relu-masked
 * g_logit * w2, g_logit = (G . diff) w (1 - w)), and sums[0 .. C-1] += g_hid, sums[C .. 2C-1] += h g_logit,
 * sums[2C] += g_logit (the gradients of b1, w2 and b2; float64 partial sums per caller).
 * second = 1: g_vol = G - G w (the second camera's gradient) only.
 * Points p_lo .. p_hi only, so that callers split them over threads. All arrays contiguous float32 except sums;
 * g_ref and g_corr may be NULL (no gradient). At most MAX_CHANNELS channels. */
#define MAX_CHANNELS 256

void romni_blend_backward(const float *g_ref, const float *g_corr, const float *other, const float *diff,
                          const float *hidden, const float *weight, const float *w2, long c, float inv, long p_lo,
                          long p_hi, int second, float *g_vol, float *g_hid, double *sums) {
    float grad[MAX_CHANNELS];
    for (long p = p_lo; p < p_hi; ++p) {
        const long o = p * c;
        float gc = g_corr ? g_corr[p] * inv : 0.0f;
        for (long k = 0; k < c; ++k) {
            float g = g_ref ? g_ref[o + k] : 0.0f;
            grad[k] = g_corr ? g + gc * other[o + k] : g;
        }
        const float wt = weight[p];
        if (second) {
            for (long k = 0; k < c; ++k) g_vol[o + k] = grad[k] - grad[k] * wt;
            continue;
        }
        float dot = 0.0f;
        for (long k = 0; k < c; ++k) {
            dot += grad[k] * diff[o + k];
            g_vol[o + k] = grad[k] * wt;
        }
        const float logit = dot * (wt * (1.0f - wt));
        for (long k = 0; k < c; ++k) {
            const float h = hidden[o + k];
            const float gh = h > 0.0f ? logit * w2[k] : 0.0f;
            g_hid[o + k] = gh;
            sums[k] += gh;
            sums[c + k] += (double)h * logit;
        }
        sums[2 * c] += logit;
    }
}
