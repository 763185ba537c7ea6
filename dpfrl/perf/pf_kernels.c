/* The particle filter's steps over a stored sequence, forward and backward, for dpfrl.belief.filter_scan: the PF-GRU
 * transition, the paper's linear f_obs, the log-weight normalisation and soft-resampling of
 * dpfrl.belief.particle_filter, one call per pass with no Python per step. Plain C, no dependencies, built by
 * dpfrl.perf.native like rnn_kernels.c and called through ctypes on the tensors' memory (C-contiguous, row-major).
 *
 * Shapes: T steps, B envs, K particles, H units; the R = B K particle rows of a step are contiguous. Before each
 * step the particles are multiplied by keep[t, b] (0 where an episode starts) and the log-weights of a started
 * episode set to -log K, as reset_belief does. The transition's input projections of all steps (z, r, s, n parts
 * with their biases, xp [T,B,4H]) and f_obs's input part with its bias (fp [T,B]) come in precomputed; the weight
 * gradients are left to the caller (one matmul each over all steps).
 *
 * One step, as PFGRUCell, CompatibilityFunction (no hidden layer) and soft_resample compute it:
 *   z = logistic(xz + Wz h), r = logistic(xr + Wr h), std = softplus(xs + Ws h) + min_std
 *   n = Wn (r h) + xn + std eps, h' = (1 - z) act(n) + z h          (act: tanh, or ReLU when act = 1)
 *   lw1 = normalise(lw + wf . h' + fp)
 *   q = alpha w1 + (1 - alpha) / K; draw j takes the first index whose normalised cumulative q exceeds u[j];
 *   the new log-weight of draw j is normalise(lw1[i] - log q[i]) at its index i.
 * softplus(x) is x above 20, as torch's. exp, log, the logistic, tanh and the tiled matmul are kernels_common.h's.
 */
#include "kernels_common.h"

static inline float softplus_f32(float x) { /* above 20, log(1 + exp(-x)) rounds to 0: x, as torch's threshold */
    float pos = x > 0.0f ? x : 0.0f;
    return pos + log_f32(1.0f + exp_f32(-fabsf(x)));
}

static inline double softplus_f64(double x) { return x > 20.0 ? x : log1p(exp(x)); }

#define DEFINE_PF_KERNELS(T_, SUFFIX)                                                                              \
    DEFINE_COMMON(T_, SUFFIX, exp_##SUFFIX)                                                                        \
                                                                                                                   \
    /* v - logsumexp(v) over n values, in place */                                                                 \
    static void normalise_##SUFFIX(int n, T_ *restrict v) {                                                        \
        T_ m = v[0];                                                                                               \
        for (int k = 1; k < n; k++) m = v[k] > m ? v[k] : m;                                                       \
        T_ sum = 0;                                                                                                \
        for (int k = 0; k < n; k++) sum += exp_##SUFFIX(v[k] - m);                                                 \
        T_ lse = m + log_##SUFFIX(sum);                                                                            \
        for (int k = 0; k < n; k++) v[k] -= lse;                                                                   \
    }                                                                                                              \
                                                                                                                   \
    /* soft-resampling of one env: from its particles hn [K,H] and normalised lw1 [K], the draws' indices idx,    \
     * particles out [K,H] and log-weights out_lw, and coef = d log q / d lw1 = alpha w1 / q. */                 \
    static void resample_##SUFFIX(int K, int H, T_ alpha, const T_ *restrict hn, const T_ *restrict lw1,          \
                                  const T_ *restrict u, int32_t *restrict idx, T_ *restrict out,                  \
                                  T_ *restrict out_lw, T_ *restrict coef) {                                        \
        T_ lq[K], cdf[K];                                                                                          \
        T_ uniform = (T_)log((1.0 - (double)alpha) / K), log_alpha = alpha > 0 ? (T_)log((double)alpha) : 0;     \
        for (int k = 0; k < K; k++) {                                                                              \
            if (alpha == 1) {                                                                                      \
                lq[k] = lw1[k];                                                                                    \
                coef[k] = 1;                                                                                       \
            } else if (alpha == 0) {                                                                               \
                lq[k] = uniform;                                                                                   \
                coef[k] = 0;                                                                                       \
            } else {                                                                                               \
                T_ a = lw1[k] + log_alpha, m = a > uniform ? a : uniform, d = a > uniform ? uniform - a : a - uniform; \
                lq[k] = m + log_##SUFFIX((T_)1 + exp_##SUFFIX(d));                                                 \
                coef[k] = exp_##SUFFIX(a - lq[k]);                                                                 \
            }                                                                                                      \
        }                                                                                                          \
        T_ acc = 0;                                                                                                \
        for (int k = 0; k < K; k++) {                                                                              \
            acc += exp_##SUFFIX(lq[k]);                                                                            \
            cdf[k] = acc;                                                                                          \
        }                                                                                                          \
        for (int k = 0; k < K; k++) cdf[k] /= acc;                                                                 \
        for (int j = 0; j < K; j++) {                                                                              \
            int i = 0;                                                                                             \
            while (i < K && cdf[i] <= u[j]) i++;                                                                   \
            i = i < K ? i : K - 1;                                                                                 \
            idx[j] = i;                                                                                            \
            out_lw[j] = lw1[i] - lq[i];                                                                            \
            memcpy(out + (size_t)j * H, hn + (size_t)i * H, sizeof(T_) * (size_t)H);                               \
        }                                                                                                          \
        normalise_##SUFFIX(K, out_lw);                                                                             \
    }                                                                                                              \
                                                                                                                   \
    /* Forward. Inputs: xp [T,B,4H], fp [T,B], eps [T,B,K,H], u [T,B,K], keep [T,B], h0 [B,K,H], lw0 [B,K], the  \
     * transposed recurrent weights whT [H,3H] (z, r, s) and wnT [H,H], f_obs's h weights wf [H]. Writes prev      \
     * [T,B,K,H] (the particles each step starts from), gates [T,B,K,3H] (z, r, logistic of the std's            \
     * pre-activation), act_n [T,B,K,H], hn [T,B,K,H] (h'), lw1 [T,B,K], coef [T,B,K], idx [T,B,K], out          \
     * [T,B,K,H] and out_lw [T,B,K] (the belief after each step); scratch holds B K 5H values. */                  \
    void pf_forward_##SUFFIX(int T, int B, int K, int H, int act, int resample, T_ alpha, T_ min_std,            \
                             const T_ *xp, const T_ *fp, const T_ *eps, const T_ *u, const T_ *keep,              \
                             const T_ *h0, const T_ *lw0, const T_ *whT, const T_ *wnT, const T_ *wf,             \
                             T_ *prev, T_ *gates, T_ *act_n, T_ *hn, T_ *lw1, T_ *coef, int32_t *idx,              \
                             T_ *out, T_ *out_lw, T_ *scratch) {                                                   \
        int R = B * K, G = 3 * H;                                                                                  \
        T_ *gh = scratch, *rh = scratch + (size_t)R * G, *m = rh + (size_t)R * H;                                  \
        T_ uniform = (T_)-log((double)K);                                                                          \
        for (int t = 0; t < T; t++) {                                                                              \
            size_t s = (size_t)t * B, rows = (size_t)t * R;                                                        \
            const T_ *last = t == 0 ? h0 : out + (rows - R) * H, *last_lw = t == 0 ? lw0 : out_lw + rows - R;      \
            T_ *restrict pv = prev + rows * H, *restrict l1 = lw1 + rows;                                          \
            for (int b = 0; b < B; b++) {                                                                          \
                T_ kp = keep[s + b];                                                                               \
                for (size_t q = (size_t)b * K * H; q < (size_t)(b + 1) * K * H; q++) pv[q] = last[q] * kp;         \
                for (int k = 0; k < K; k++) l1[b * K + k] = kp != 0 ? last_lw[b * K + k] : uniform;               \
            }                                                                                                      \
            matmul_##SUFFIX(R, H, G, pv, whT, NULL, 1, gh);                                                        \
            for (int row = 0; row < R; row++) {                                                                    \
                const T_ *restrict x = xp + (s + row / K) * 4 * H, *restrict h = pv + (size_t)row * H;             \
                T_ *restrict g = gh + (size_t)row * G, *restrict gt = gates + (rows + row) * G;                    \
                T_ *restrict rr = rh + (size_t)row * H;                                                            \
                for (int j = 0; j < 2 * H; j++) gt[j] = sigmoid_##SUFFIX(x[j] + g[j]); /* z, r */                 \
                for (int j = 2 * H; j < G; j++) {                                                                  \
                    T_ sp = x[j] + g[j];                                                                           \
                    gt[j] = sigmoid_##SUFFIX(sp);                                                                  \
                    g[j] = softplus_##SUFFIX(sp) + min_std; /* the std, kept in the scratch */                     \
                }                                                                                                  \
                for (int j = 0; j < H; j++) rr[j] = gt[H + j] * h[j];                                              \
            }                                                                                                      \
            matmul_##SUFFIX(R, H, H, rh, wnT, NULL, 1, m);                                                         \
            for (int row = 0; row < R; row++) {                                                                   \
                size_t env = s + row / K, at = (rows + row) * H;                                                   \
                const T_ *restrict x = xp + env * 4 * H, *restrict h = pv + (size_t)row * H;                       \
                const T_ *restrict std = gh + (size_t)row * G + 2 * H, *restrict e = eps + at;                     \
                const T_ *restrict mm = m + (size_t)row * H, *restrict z = gates + (rows + row) * G;               \
                T_ *restrict a = act_n + at, *restrict hv = hn + at;                                               \
                T_ logf = fp[env];                                                                                 \
                for (int j = 0; j < H; j++) a[j] = mm[j] + x[3 * H + j] + std[j] * e[j]; /* n */                  \
                if (act)                                                                                           \
                    for (int j = 0; j < H; j++) a[j] = a[j] > 0 ? a[j] : (T_)0;                                    \
                else                                                                                               \
                    for (int j = 0; j < H; j++) a[j] = tanh_##SUFFIX(a[j]);                                        \
                for (int j = 0; j < H; j++) hv[j] = ((T_)1 - z[j]) * a[j] + z[j] * h[j];                           \
                for (int j = 0; j < H; j++) logf += hv[j] * wf[j];                                                 \
                l1[row] += logf;                                                                                   \
            }                                                                                                      \
            for (int b = 0; b < B; b++) {                                                                          \
                size_t r0 = rows + (size_t)b * K;                                                                  \
                normalise_##SUFFIX(K, lw1 + r0);                                                                   \
                if (resample) {                                                                                    \
                    resample_##SUFFIX(K, H, alpha, hn + r0 * H, lw1 + r0, u + r0, idx + r0, out + r0 * H,          \
                                      out_lw + r0, coef + r0);                                                     \
                } else {                                                                                           \
                    memcpy(out + r0 * H, hn + r0 * H, sizeof(T_) * (size_t)K * H);                                 \
                    memcpy(out_lw + r0, lw1 + r0, sizeof(T_) * (size_t)K);                                         \
                }                                                                                                  \
            }                                                                                                      \
        }                                                                                                          \
    }                                                                                                              \
                                                                                                                   \
    /* Backward from the forward's saved arrays. g_out [T,B,K,H] and g_lw [T,B,K]: the gradients of out and       \
     * out_lw from outside the recursion; wh [3H,H] and wn [H,H] the recurrent weights. Writes d_gates [T,B,K,3H] \
     * (the gradients of the z, r and std pre-activations), d_n [T,B,K,H], d_logf [T,B,K] (of wf . h' + fp);      \
     * carry_h [B,K,H] and carry_lw [B,K] (in: zeros; out: the gradients of h0 and lw0). scratch holds B K 2H.  */ \
    void pf_backward_##SUFFIX(int T, int B, int K, int H, int act, int resample, const T_ *g_out,               \
                              const T_ *g_lw, const T_ *eps, const T_ *keep, const T_ *wh, const T_ *wn,          \
                              const T_ *wf, const T_ *prev, const T_ *gates, const T_ *act_n, const T_ *lw1,      \
                              const T_ *coef, const int32_t *idx, const T_ *out_lw, T_ *d_gates, T_ *d_n,          \
                              T_ *d_logf, T_ *carry_h, T_ *carry_lw, T_ *scratch) {                                \
        int R = B * K, G = 3 * H;                                                                                  \
        T_ *dhn = scratch, *drh = scratch + (size_t)R * H;                                                         \
        for (int t = T - 1; t >= 0; t--) {                                                                         \
            size_t s = (size_t)t * B, rows = (size_t)t * R;                                                        \
            for (int b = 0; b < B; b++) {                                                                          \
                size_t r0 = rows + (size_t)b * K;                                                                  \
                T_ *restrict ch = carry_h + (size_t)b * K * H, *restrict cl = carry_lw + (size_t)b * K;             \
                T_ *restrict dh = dhn + (size_t)b * K * H;                                                         \
                const T_ *restrict go = g_out + r0 * H;                                                            \
                T_ dl1[K], dol[K];                                                                                 \
                for (int k = 0; k < K; k++) dol[k] = g_lw[r0 + k] + cl[k];                                         \
                if (resample) {                                                                                    \
                    T_ S = 0;                                                                                      \
                    for (int k = 0; k < K; k++) S += dol[k];                                                       \
                    memset(dh, 0, sizeof(T_) * (size_t)K * H);                                                     \
                    for (int k = 0; k < K; k++) dl1[k] = 0;                                                        \
                    for (int j = 0; j < K; j++) {                                                                  \
                        int i = idx[r0 + j];                                                                       \
                        dl1[i] += dol[j] - exp_##SUFFIX(out_lw[r0 + j]) * S;                                       \
                        for (int q = 0; q < H; q++) dh[(size_t)i * H + q] += go[(size_t)j * H + q] + ch[(size_t)j * H + q]; \
                    }                                                                                              \
                    for (int k = 0; k < K; k++) dl1[k] *= (T_)1 - coef[r0 + k];                                    \
                } else {                                                                                           \
                    for (int k = 0; k < K; k++) dl1[k] = dol[k];                                                   \
                    for (size_t q = 0; q < (size_t)K * H; q++) dh[q] = go[q] + ch[q];                              \
                }                                                                                                  \
                T_ S1 = 0;                                                                                         \
                for (int k = 0; k < K; k++) S1 += dl1[k];                                                          \
                for (int k = 0; k < K; k++) {                                                                      \
                    T_ dy = dl1[k] - exp_##SUFFIX(lw1[r0 + k]) * S1;                                               \
                    d_logf[r0 + k] = dy;                                                                           \
                    cl[k] = dy;                                                                                    \
                    for (int q = 0; q < H; q++) dh[(size_t)k * H + q] += dy * wf[q];                               \
                }                                                                                                  \
            }                                                                                                      \
            for (int row = 0; row < R; row++) {                                                                    \
                size_t at = (rows + row) * H;                                                                      \
                const T_ *restrict gt = gates + (rows + row) * G, *restrict a = act_n + at, *restrict h = prev + at; \
                const T_ *restrict e = eps + at, *restrict dv = dhn + (size_t)row * H;                             \
                T_ *restrict dg = d_gates + (rows + row) * G, *restrict dn = d_n + at;                             \
                T_ *restrict ch = carry_h + (size_t)row * H;                                                       \
                if (act)                                                                                           \
                    for (int j = 0; j < H; j++) dn[j] = a[j] > 0 ? dv[j] * ((T_)1 - gt[j]) : (T_)0;                \
                else                                                                                               \
                    for (int j = 0; j < H; j++) dn[j] = dv[j] * ((T_)1 - gt[j]) * ((T_)1 - a[j] * a[j]);           \
                for (int j = 0; j < H; j++) {                                                                      \
                    T_ z = gt[j];                                                                                  \
                    dg[j] = dv[j] * (h[j] - a[j]) * z * ((T_)1 - z);                                               \
                    dg[2 * H + j] = dn[j] * e[j] * gt[2 * H + j];                                                  \
                    ch[j] = dv[j] * z;                                                                             \
                }                                                                                                  \
            }                                                                                                      \
            matmul_##SUFFIX(R, H, H, d_n + rows * H, wn, NULL, 1, drh);                                            \
            for (int row = 0; row < R; row++) {                                                                    \
                size_t at = (rows + row) * H;                                                                      \
                const T_ *restrict r = gates + (rows + row) * G + H, *restrict h = prev + at;                      \
                const T_ *restrict d = drh + (size_t)row * H;                                                      \
                T_ *restrict dr = d_gates + (rows + row) * G + H, *restrict ch = carry_h + (size_t)row * H;        \
                for (int j = 0; j < H; j++) {                                                                      \
                    dr[j] = d[j] * h[j] * r[j] * ((T_)1 - r[j]);                                                   \
                    ch[j] += d[j] * r[j];                                                                          \
                }                                                                                                  \
            }                                                                                                      \
            matmul_##SUFFIX(R, G, H, d_gates + rows * G, wh, NULL, 0, carry_h);                                    \
            for (int b = 0; b < B; b++) {                                                                          \
                T_ kp = keep[s + b];                                                                               \
                if (kp == (T_)1) continue;                                                                         \
                for (size_t q = (size_t)b * K * H; q < (size_t)(b + 1) * K * H; q++) carry_h[q] *= kp;             \
                for (int k = 0; k < K; k++) carry_lw[b * K + k] *= kp;                                             \
            }                                                                                                      \
        }                                                                                                          \
    }

DEFINE_PF_KERNELS(float, f32)
DEFINE_PF_KERNELS(double, f64)
