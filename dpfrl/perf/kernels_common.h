/* The arithmetic the project's C loops share: a vectorisable float32 exp and log, the logistic function, tanh, and a
 * register-tiled matmul, defined per float type by DEFINE_COMMON(T_, SUFFIX, EXP). Included by rnn_kernels.c and
 * pf_kernels.c (dpfrl.perf.native builds each with its own copy; every function here is static).
 *
 * float32 evaluates exp and log with polynomials the compiler can vectorise (Cephes' expf and logf coefficients, a
 * few ulp); float64 calls libm. The logistic is 1 / (1 + exp(-x)) and tanh(x) = 2 / (1 + exp(-2x)) - 1; a NaN input
 * gives a NaN.
 */
#ifndef DPFRL_KERNELS_COMMON_H
#define DPFRL_KERNELS_COMMON_H
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

static inline float exp_f32(float x) {
    float c = x < -87.0f ? -87.0f : x;
    c = c > 88.0f ? 88.0f : c;
    float k = floorf(c * 1.44269504088896341f + 0.5f);
    float r = c - k * 0.693359375f + k * 2.12194440e-4f;
    float p = 1.9875691500E-4f;
    p = p * r + 1.3981999507E-3f;
    p = p * r + 8.3334519073E-3f;
    p = p * r + 4.1665795894E-2f;
    p = p * r + 1.6666665459E-1f;
    p = p * r + 5.0000001201E-1f;
    p = p * r * r + r + 1.0f;
    int32_t bits = ((int32_t)k + 127) << 23;
    float scale;
    memcpy(&scale, &bits, sizeof scale);
    return x != x ? x : p * scale;
}

static inline double exp_f64(double x) { return exp(x); }

/* log(x) for finite x > 0 (the callers' arguments are in [1, 2] or a sum of positive weights) */
static inline float log_f32(float x) {
    int32_t bits;
    memcpy(&bits, &x, sizeof bits);
    int e = ((bits >> 23) & 0xff) - 126;
    bits = (bits & 0x807fffff) | 0x3f000000; /* the mantissa, in [0.5, 1) */
    float m;
    memcpy(&m, &bits, sizeof m);
    int low = m < 0.707106781186547524f; /* then m in [sqrt(2)/2, sqrt(2)) by one halving of the exponent */
    e -= low;
    m = low ? m + m - 1.0f : m - 1.0f;
    float z = m * m;
    float y = 7.0376836292E-2f;
    y = y * m - 1.1514610310E-1f;
    y = y * m + 1.1676998740E-1f;
    y = y * m - 1.2420140846E-1f;
    y = y * m + 1.4249322787E-1f;
    y = y * m - 1.6668057665E-1f;
    y = y * m + 2.0000714765E-1f;
    y = y * m - 2.4999993993E-1f;
    y = y * m + 3.3333331174E-1f;
    y = y * m * z;
    float fe = (float)e;
    y += -2.12194440e-4f * fe;
    y += -0.5f * z;
    return m + y + 0.693359375f * fe;
}

static inline double log_f64(double x) { return log(x); }

#define DEFINE_COMMON(T_, SUFFIX, EXP)                                                                             \
    static inline T_ sigmoid_##SUFFIX(T_ x) { return (T_)1 / ((T_)1 + EXP(-x)); }                                   \
    static inline T_ tanh_##SUFFIX(T_ x) { return (T_)2 / ((T_)1 + EXP((T_)-2 * x)) - (T_)1; }                     \
                                                                                                                   \
    /* columns j0.. of one row of matmul's product (those past the last whole tile) */                           \
    static void tail_##SUFFIX(int k_len, int g_len, int j0, const T_ *restrict a, const T_ *restrict w,           \
                              const T_ *restrict bias, int fresh, T_ *restrict out) {                              \
        for (int j = j0; j < g_len; j++) {                                                                         \
            T_ acc = fresh ? (bias ? bias[j] : (T_)0) : out[j];                                                    \
            for (int k = 0; k < k_len; k++) acc += a[k] * w[(size_t)k * g_len + j];                                \
            out[j] = acc;                                                                                          \
        }                                                                                                          \
    }                                                                                                              \
                                                                                                                   \
    /* out[rows, G] = init + a[rows, K] @ w[K, G], init = bias (zeros if NULL) when `fresh`, else out itself.  \
     * Tiles of 4 rows x 16 columns keep their sums in registers over the whole K loop, so each w element     \
     * loaded serves 4 rows; the sums run over k in order, as a plain loop's would. */                           \
    static void matmul_##SUFFIX(int rows, int k_len, int g_len, const T_ *restrict a, const T_ *restrict w,        \
                                const T_ *restrict bias, int fresh, T_ *restrict out) {                            \
        int b = 0;                                                                                                 \
        for (; b + 4 <= rows; b += 4) {                                                                            \
            const T_ *restrict a0 = a + (size_t)b * k_len;                                                         \
            int j = 0;                                                                                             \
            for (; j + 16 <= g_len; j += 16) {                                                                     \
                T_ acc[4][16];                                                                                     \
                for (int r = 0; r < 4; r++)                                                                        \
                    for (int q = 0; q < 16; q++)                                                                   \
                        acc[r][q] = fresh ? (bias ? bias[j + q] : (T_)0) : out[(size_t)(b + r) * g_len + j + q];   \
                for (int k = 0; k < k_len; k++) {                                                                  \
                    const T_ *restrict wk = w + (size_t)k * g_len + j;                                             \
                    T_ x0 = a0[k], x1 = a0[k_len + k], x2 = a0[2 * (size_t)k_len + k], x3 = a0[3 * (size_t)k_len + k]; \
                    for (int q = 0; q < 16; q++) {                                                                 \
                        acc[0][q] += x0 * wk[q];                                                                   \
                        acc[1][q] += x1 * wk[q];                                                                   \
                        acc[2][q] += x2 * wk[q];                                                                   \
                        acc[3][q] += x3 * wk[q];                                                                   \
                    }                                                                                              \
                }                                                                                                  \
                for (int r = 0; r < 4; r++)                                                                        \
                    for (int q = 0; q < 16; q++) out[(size_t)(b + r) * g_len + j + q] = acc[r][q];                 \
            }                                                                                                      \
            for (int r = 0; r < 4; r++) tail_##SUFFIX(k_len, g_len, j, a0 + (size_t)r * k_len, w, bias, fresh,   \
                                                     out + (size_t)(b + r) * g_len);                               \
        }                                                                                                          \
        for (; b < rows; b++) {                                                                                    \
            const T_ *restrict ab = a + (size_t)b * k_len;                                                         \
            T_ *restrict ob = out + (size_t)b * g_len;                                                             \
            int j = 0;                                                                                             \
            for (; j + 16 <= g_len; j += 16) {                                                                     \
                T_ acc[16];                                                                                        \
                for (int q = 0; q < 16; q++) acc[q] = fresh ? (bias ? bias[j + q] : (T_)0) : ob[j + q];            \
                for (int k = 0; k < k_len; k++)                                                                    \
                    for (int q = 0; q < 16; q++) acc[q] += ab[k] * w[(size_t)k * g_len + j + q];                   \
                for (int q = 0; q < 16; q++) ob[j + q] = acc[q];                                                   \
            }                                                                                                      \
            tail_##SUFFIX(k_len, g_len, j, ab, w, bias, fresh, ob);                                                \
        }                                                                                                          \
    }

#endif
