/* The per-step loops of a GRU or LSTM cell scanned over a stored sequence with episode resets, forward and
 * backward, for dpfrl.networks.rnn_scan. Plain C, no dependencies: dpfrl.perf.native compiles it with the
 * system's C compiler and calls it through ctypes on the tensors' memory (C-contiguous, row-major).
 *
 * Shapes: T steps, B envs, H units. The state each step starts from is the previous step's output times
 * keep[t, b] (0 where an episode starts). Gate orders are torch's: GRU r, z, n; LSTM i, f, g, o. The input
 * projections of all steps (x W_ih^T + b_ih, and for the LSTM + b_hh) come in precomputed, and the weight
 * gradients are left to the caller (one matmul each over all steps); these loops hold only what is sequential.
 *
 * exp, the logistic, tanh and the tiled matmul are kernels_common.h's. Built with -fno-trapping-math (no
 * floating-point exceptions are relied on), without -ffast-math.
 */
#include "kernels_common.h"

#define DEFINE_KERNELS(T_, SUFFIX, EXP)                                                                            \
    DEFINE_COMMON(T_, SUFFIX, EXP)                                                                                 \
    /* the step's start states: prev[b] = last[b] * keep[b] */                                                     \
    static void start_##SUFFIX(int B, int H, const T_ *restrict last, const T_ *restrict keep, T_ *restrict prev) { \
        for (int b = 0; b < B; b++)                                                                                \
            for (int k = 0; k < H; k++) prev[(size_t)b * H + k] = last[(size_t)b * H + k] * keep[b];               \
    }                                                                                                              \
                                                                                                                   \
    /* carry[b] *= keep[b] where an episode starts */                                                              \
    static void reset_##SUFFIX(int B, int H, const T_ *restrict keep, T_ *restrict carry) {                        \
        for (int b = 0; b < B; b++)                                                                                \
            if (keep[b] != (T_)1)                                                                                  \
                for (int k = 0; k < H; k++) carry[(size_t)b * H + k] *= keep[b];                                   \
    }                                                                                                              \
                                                                                                                   \
    /* GRU forward. gi [T,B,3H] input projections; whh_t [H,3H]; bhh [3H]; h0 [B,H]; keep [T,B].                 \
     * Writes prev [T,B,H] (start states), rz [T,B,2H] (logistic of r, z), n [T,B,H], ghn [T,B,H] (the n part of  \
     * the recurrent projection), out [T,B,H]; gh [B,3H] is scratch. */                                            \
    void gru_forward_##SUFFIX(int T, int B, int H, const T_ *gi, const T_ *whh_t, const T_ *bhh, const T_ *h0,    \
                              const T_ *keep, T_ *prev, T_ *rz, T_ *n, T_ *ghn, T_ *out, T_ *gh) {                 \
        int G = 3 * H;                                                                                             \
        for (int t = 0; t < T; t++) {                                                                              \
            size_t s = (size_t)t * B;                                                                              \
            T_ *restrict pv = prev + s * H;                                                                        \
            start_##SUFFIX(B, H, t == 0 ? h0 : out + (s - B) * H, keep + s, pv);                                   \
            matmul_##SUFFIX(B, H, G, pv, whh_t, bhh, 1, gh);                                                          \
            for (int b = 0; b < B; b++) {                                                                          \
                const T_ *restrict g = gi + (s + b) * G, *restrict hg = gh + (size_t)b * G;                        \
                const T_ *restrict p = pv + (size_t)b * H;                                                         \
                T_ *restrict r = rz + (s + b) * 2 * H, *restrict nb = n + (s + b) * H;                             \
                T_ *restrict gn = ghn + (s + b) * H, *restrict o = out + (s + b) * H;                              \
                for (int j = 0; j < 2 * H; j++) r[j] = sigmoid_##SUFFIX(g[j] + hg[j]);                             \
                for (int k = 0; k < H; k++) gn[k] = hg[2 * H + k];                                                 \
                for (int k = 0; k < H; k++) nb[k] = tanh_##SUFFIX(g[2 * H + k] + r[k] * gn[k]);                    \
                for (int k = 0; k < H; k++) o[k] = nb[k] + r[H + k] * (p[k] - nb[k]);                              \
            }                                                                                                      \
        }                                                                                                          \
    }                                                                                                              \
                                                                                                                   \
    /* GRU backward from the forward's saved arrays. grad [T,B,H] the outputs' gradient; whh [3H,H].              \
     * Writes dgi [T,B,3H] (gradient of the input projections), dgh [T,B,3H] (of the recurrent projections),      \
     * carry [B,H] (in: zeros; out: the gradient of h0). */                                                        \
    void gru_backward_##SUFFIX(int T, int B, int H, const T_ *grad, const T_ *prev, const T_ *rz, const T_ *n,    \
                               const T_ *ghn, const T_ *whh, const T_ *keep, T_ *dgi, T_ *dgh, T_ *carry) {        \
        int G = 3 * H;                                                                                             \
        for (int t = T - 1; t >= 0; t--) {                                                                         \
            size_t s = (size_t)t * B;                                                                              \
            for (int b = 0; b < B; b++) {                                                                          \
                T_ *restrict c = carry + (size_t)b * H;                                                            \
                const T_ *restrict gr = grad + (s + b) * H, *restrict p = prev + (s + b) * H;                      \
                const T_ *restrict r = rz + (s + b) * 2 * H, *restrict z = r + H;                                  \
                const T_ *restrict nb = n + (s + b) * H, *restrict gn = ghn + (s + b) * H;                         \
                T_ *restrict di = dgi + (s + b) * G, *restrict dg = dgh + (s + b) * G;                             \
                for (int k = 0; k < H; k++) {                                                                      \
                    T_ dh = gr[k] + c[k];                                                                          \
                    T_ dan = dh * ((T_)1 - z[k]) * ((T_)1 - nb[k] * nb[k]);                                        \
                    T_ dr = dan * gn[k] * r[k] * ((T_)1 - r[k]);                                                   \
                    T_ dz = dh * (p[k] - nb[k]) * z[k] * ((T_)1 - z[k]);                                           \
                    di[k] = dr;                                                                                    \
                    di[H + k] = dz;                                                                                \
                    di[2 * H + k] = dan;                                                                           \
                    dg[k] = dr;                                                                                    \
                    dg[H + k] = dz;                                                                                \
                    dg[2 * H + k] = dan * r[k];                                                                    \
                    c[k] = dh * z[k];                                                                              \
                }                                                                                                  \
            }                                                                                                      \
            matmul_##SUFFIX(B, G, H, dgh + s * G, whh, NULL, 0, carry);                                            \
            reset_##SUFFIX(B, H, keep + s, carry);                                                                 \
        }                                                                                                          \
    }                                                                                                              \
                                                                                                                   \
    /* LSTM forward. gx [T,B,4H] input projections with both biases; whh_t [H,4H]; h0, c0 [B,H]; keep [T,B].     \
     * Writes prev_h, prev_c [T,B,H] (start states), gates [T,B,4H] (activated i, f, g, o), c_all [T,B,H],        \
     * tanh_c [T,B,H], out [T,B,H]; pre [B,4H] is scratch. */                                                      \
    void lstm_forward_##SUFFIX(int T, int B, int H, const T_ *gx, const T_ *whh_t, const T_ *h0, const T_ *c0,    \
                               const T_ *keep, T_ *prev_h, T_ *prev_c, T_ *gates, T_ *c_all, T_ *tanh_c,           \
                               T_ *out, T_ *pre) {                                                                 \
        int G = 4 * H;                                                                                             \
        for (int t = 0; t < T; t++) {                                                                              \
            size_t s = (size_t)t * B;                                                                              \
            T_ *restrict ph = prev_h + s * H, *restrict pc = prev_c + s * H;                                       \
            start_##SUFFIX(B, H, t == 0 ? h0 : out + (s - B) * H, keep + s, ph);                                   \
            start_##SUFFIX(B, H, t == 0 ? c0 : c_all + (s - B) * H, keep + s, pc);                                 \
            matmul_##SUFFIX(B, H, G, ph, whh_t, NULL, 1, pre);                                                        \
            for (int b = 0; b < B; b++) {                                                                          \
                const T_ *restrict x = gx + (s + b) * G, *restrict hg = pre + (size_t)b * G;                       \
                const T_ *restrict cp = pc + (size_t)b * H;                                                        \
                T_ *restrict g = gates + (s + b) * G, *restrict cb = c_all + (s + b) * H;                          \
                T_ *restrict tc = tanh_c + (s + b) * H, *restrict o = out + (s + b) * H;                           \
                for (int j = 0; j < 2 * H; j++) g[j] = sigmoid_##SUFFIX(x[j] + hg[j]);                             \
                for (int j = 2 * H; j < 3 * H; j++) g[j] = tanh_##SUFFIX(x[j] + hg[j]);                            \
                for (int j = 3 * H; j < G; j++) g[j] = sigmoid_##SUFFIX(x[j] + hg[j]);                             \
                for (int k = 0; k < H; k++) cb[k] = g[H + k] * cp[k] + g[k] * g[2 * H + k];                        \
                for (int k = 0; k < H; k++) tc[k] = tanh_##SUFFIX(cb[k]);                                          \
                for (int k = 0; k < H; k++) o[k] = g[3 * H + k] * tc[k];                                           \
            }                                                                                                      \
        }                                                                                                          \
    }                                                                                                              \
                                                                                                                   \
    /* LSTM backward. grad [T,B,H]; whh [4H,H]. Writes d_pre [T,B,4H] (gradient of the gates' pre-activations);   \
     * carry_h [B,H] (in: zeros; out: the gradient of h0), carry_c [B,H] (in: the last cell state's gradient;     \
     * out: the gradient of c0). */                                                                                \
    void lstm_backward_##SUFFIX(int T, int B, int H, const T_ *grad, const T_ *prev_c, const T_ *gates,           \
                                const T_ *tanh_c, const T_ *whh, const T_ *keep, T_ *d_pre, T_ *carry_h,          \
                                T_ *carry_c) {                                                                     \
        int G = 4 * H;                                                                                             \
        for (int t = T - 1; t >= 0; t--) {                                                                         \
            size_t s = (size_t)t * B;                                                                              \
            for (int b = 0; b < B; b++) {                                                                          \
                T_ *restrict ch = carry_h + (size_t)b * H, *restrict cc = carry_c + (size_t)b * H;                 \
                const T_ *restrict gr = grad + (s + b) * H, *restrict cp = prev_c + (s + b) * H;                   \
                const T_ *restrict g = gates + (s + b) * G, *restrict tc = tanh_c + (s + b) * H;                   \
                T_ *restrict d = d_pre + (s + b) * G;                                                              \
                for (int k = 0; k < H; k++) {                                                                      \
                    T_ i = g[k], f = g[H + k], gg = g[2 * H + k], o = g[3 * H + k];                                \
                    T_ dh = gr[k] + ch[k];                                                                         \
                    T_ dc = dh * o * ((T_)1 - tc[k] * tc[k]) + cc[k];                                              \
                    d[k] = dc * gg * i * ((T_)1 - i);                                                              \
                    d[H + k] = dc * cp[k] * f * ((T_)1 - f);                                                       \
                    d[2 * H + k] = dc * i * ((T_)1 - gg * gg);                                                     \
                    d[3 * H + k] = dh * tc[k] * o * ((T_)1 - o);                                                   \
                    cc[k] = dc * f;                                                                                \
                }                                                                                                  \
            }                                                                                                      \
            matmul_##SUFFIX(B, G, H, d_pre + s * G, whh, NULL, 1, carry_h);                                        \
            reset_##SUFFIX(B, H, keep + s, carry_h);                                                               \
            reset_##SUFFIX(B, H, keep + s, carry_c);                                                               \
        }                                                                                                          \
    }

DEFINE_KERNELS(float, f32, exp_f32)
DEFINE_KERNELS(double, f64, exp_f64)
