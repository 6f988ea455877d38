/* x <- ELU(x + b) in place, b broadcast along each row: the bias and activation of a hidden layer of the
 * SkiMo planner in one pass over its output (see native.py for why, and for how it is compiled and checked).
 *
 * ELU(v) = v for v > 0, exp(v) - 1 otherwise, with exp's input clamped at -20 as world_model.elu_ does
 * (exp(v) - 1 rounds to -1 there in float32). exp is computed on [-20, 0] as 2^k exp(f), k = rint(v / ln 2)
 * and f = v - k ln 2 in [-ln 2 / 2, ln 2 / 2] (ln 2 split in two constants so that k ln 2 is exact), with
 * exp(f) by its Taylor polynomial of degree 6: the truncation error is below 1.2e-7 relative, so the result
 * is within 2e-7 of ELU, as close as the torch path (clamp, exp, subtract, maximum) is. Written so that the
 * compiler vectorises the inner loop (no calls, no branches).
 */
#include <stdint.h>
#include <math.h>

/* exp(v) for v in [-20, 0] */
static inline float exp_nonpositive(float v) {
    const float k = rintf(v * 1.44269504088896341f);
    const float f = (v - k * 0.693145751953125f) - k * 1.428606765330187e-06f;
    const float p = 1.f + f * (1.f + f * (0.5f + f * (1.6666667e-01f + f * (4.1666668e-02f + f * (8.3333333e-03f + f * 1.3888889e-03f)))));
    const int32_t bits = ((int32_t)k + 127) << 23;
    float scale;
    __builtin_memcpy(&scale, &bits, sizeof scale);
    return p * scale;
}

void bias_elu(float *restrict x, const float *restrict bias, int64_t rows, int64_t cols) {
    for (int64_t r = 0; r < rows; ++r) {
        float *restrict row = x + r * cols;
        const float b = bias[r];
#pragma omp simd
        for (int64_t c = 0; c < cols; ++c) {
            const float v = row[c] + b;
            float u = v < 0.f ? v : 0.f;
            u = u > -20.f ? u : -20.f;
            const float e = exp_nonpositive(u) - 1.f;
            row[c] = v <= 0.f ? e : v; /* NaN stays NaN, as in torch */
        }
    }
}
