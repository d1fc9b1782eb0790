/* One whole SAC update in fp32 on AVX2+FMA (or AVX-512F: the same code at twice the vector
 * width, built with -DHIGOC_AVX512): what higoc.algos.sac.SACTrainer.update computes through
 * autograd and ForeachAdam, with the backward written out and every elementwise op fused into
 * the passes around the products.
 *
 * Built and loaded by higoc/kernels/native.py (gcc, ctypes); the Python side is
 * higoc.kernels.sac_fp32.FusedSACUpdate, which draws the update's noise with the trainer's
 * generator (the reference's two draws, in its order) and hands everything else to
 * higoc_sac_update. Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and Applications":
 *
 *   critic (eq. 5, clipped double-Q of Sec. 6)
 *     a' = tanh(u'),  u' = mu(s') + sigma(s') eps',       eps' ~ N(0, I)
 *     y  = r + gamma (1 - done) (min_e Qbar_e(s', a') - alpha log pi(a' | s'))
 *     J_Q = 1/2 mean_{e, b} (Q_e(s, a) - y)^2,            Adam on the critics
 *   actor (eq. 7), against the critics just stepped
 *     a = tanh(u),  u = mu(s) + sigma(s) eps,             eps ~ N(0, I)
 *     J_pi = mean_b (alpha log pi(a | s) - min_e Q_e(s, a))
 *     log pi(a | s) = sum_j [-eps_j^2 / 2 - log sigma_j - log(2 pi) / 2 - 2 (log 2 - u_j - softplus(-2 u_j))]
 *   temperature (eq. 18)
 *     dJ(alpha)/d log alpha = -mean_b (log pi(a | s) + target entropy),  Adam with the actor's
 *   polyak: Qbar <- Qbar + tau (Q - Qbar)
 *
 * The actor is the reference's nn.Linear stack (weights (out, in)), log sigma its second half
 * of outputs clamped to [-5, 2]; each critic member is relu(x W_s + a W_a + b_0), L - 1 hidden
 * layers relu(h W_l + b_l) (weights (in, out)), and q = h w_out + b_out. Backward, with G the
 * gradient at a layer's pre-activation: dW = h_in^T G, db = 1^T G, G_in = (G W^T) * [h_in > 0].
 * The actor's gradient through a reaches the critics' min member of each row only (the
 * others get none, as min's backward gives them) and goes back to u through tanh'(u) = 1 - a^2;
 * log pi's through d log pi / du_j = 2 - 4 sigmoid(-2 u_j) (softplus' = sigmoid below its
 * threshold of 20, 1 above, as torch's) and d/d log sigma_j = eps_j sigma_j d/du_j - 1, the
 * clamp passing it where -5 <= log sigma <= 2 (torch's clamp backward).
 *
 * The whole batch goes through each layer at once (256 x 128 activations: 128 KB, in L2), every
 * product through one register tile (higoc/kernels/vec_fp32.h); the elementwise work is in the
 * tiles' epilogues (bias, relu, relu's mask) or in one pass over the few columns of the action
 * and the outputs. Adam and polyak are the reference's float ops in its order (lerp for the
 * first moment, mul and addcmul for the second, sqrt, div, add eps, addcdiv), so given the same
 * gradients they step the same. One thread; the sums run in another order than torch's (the
 * results agree to fp32 rounding: tests/kernels/test_sac_fp32.py).
 */
#include "vec_fp32.h"

#ifdef HIGOC_AVX512
#define vsub _mm512_sub_ps
#define vdiv _mm512_div_ps
#define vsqrt _mm512_sqrt_ps
#else
#define vsub _mm256_sub_ps
#define vdiv _mm256_div_ps
#define vsqrt _mm256_sqrt_ps
#endif

int higoc_sac_panel(void) { return NR; }

#define N_METRICS 8
#define MAX_LAYERS 16

typedef struct {
    int B;  /* batch rows */
    int ds; /* observation (state feature) dimensions */
    int da; /* action dimensions */
    int H;  /* hidden width, a multiple of NR */
    int L;  /* hidden layers of the actor and of each critic member */
    int E;  /* critic members */
    float discount, tau, target_entropy;
    /* Adam: 1 - beta1 (lerp weight), beta2, 1 - beta2, eps; per optimiser -lr / (1 - beta1^t)
     * and sqrt(1 - beta2^t) of its step t, as torch rounds them to float */
    float adam_w1, adam_beta2, adam_w2, adam_eps;
    float critic_step_size, critic_bc2_sqrt, actor_step_size, actor_bc2_sqrt;
    const float *obs, *act, *next_obs, *rew, *done; /* (B, ds) (B, da) (B, ds) (B) (B) */
    const float *norm_mean, *norm_std;              /* (ds): features x = (obs - mean) / std */
    const float *eps_next, *eps_pi;                 /* (B, da): the target's draw, the actor's */
    /* critic.parameters() order: w_state (E, ds, H), w_action (E, da, H), b0 (E, 1, H),
     * w_out (E, H, 1), b_out (E, 1, 1), L - 1 weights (E, H, H), L - 1 biases (E, 1, H) */
    float *const *critic;
    float *const *critic_m;
    float *const *critic_v;
    float *const *target;
    /* actor.parameters() order, then log_alpha: (weight (out, in), bias (out)) for L + 1 layers */
    float *const *actor;
    float *const *actor_m;
    float *const *actor_v;
    float *work;    /* higoc_sac_workspace floats */
    float *metrics; /* N_METRICS: td_loss, q_data, target, actor loss, entropy, actor q, alpha, alpha_loss */
} sac_call;

/* -- products ------------------------------------------------------------------------------ */

/* C (M x N, row stride ldc) = ep(A B): A element (i, k) at A[i ars + k aks], B element (k, c) at
 * B[k bks + c], N a multiple of NR. Panels of B outer (one panel, K x NR, stays in L1), rows inner. */
static void gemm(int ep, int M, int N, int K, const float *A, long ars, long aks, const float *Bm, long bks, float *C,
                 long ldc, const float *bias, const float *Msk) {
    for (int j = 0; j < N; j += NR) {
        for (int i0 = 0; i0 < M; i0 += MR) {
            const int mr = M - i0 < MR ? M - i0 : MR;
            const float *a = A + (long)i0 * ars;
            float *c = C + (long)i0 * ldc + j;
            switch (ep) {
            case EP_BIAS_RELU: TILE_CASES(EP_BIAS_RELU, K, a, ars, aks, Bm + j, bks, c, ldc, bias + j, NULL) break;
            case EP_MASK:
                TILE_CASES(EP_MASK, K, a, ars, aks, Bm + j, bks, c, ldc, NULL, Msk + (long)i0 * ldc + j) break;
            default: TILE_CASES(EP_ACCUMULATE, K, a, ars, aks, Bm + j, bks, c, ldc, NULL, NULL) break;
            }
        }
    }
}

/* dW (M x N) = X^T G over R rows: X (R x M, row stride ldx), G (R x N, row stride N). */
static void wgrad(int M, int N, int R, const float *X, long ldx, const float *G, float *dW) {
    memset(dW, 0, sizeof(float) * (long)M * N);
    gemm(EP_ACCUMULATE, M, N, R, X, 1, ldx, G, N, dW, N, NULL, NULL);
}

/* db (N) = the column sums of G (R x N) */
static void colsum(int N, int R, const float *G, float *db) {
    for (int v = 0; v < N; v += VL) {
        vf acc = vzero();
        for (int i = 0; i < R; i++) acc = vadd(acc, vload(G + (long)i * N + v));
        vstore(db + v, acc);
    }
}

/* dst (8 x 8, row stride ldd) = the transpose of src (8 x 8, row stride lds), in AVX registers
 * (the AVX-512F build has AVX2 too) */
static inline void transpose8(const float *src, long lds, float *dst, long ldd) {
    __m256 r[8], t[8], u[8];
    for (int i = 0; i < 8; i++) r[i] = _mm256_loadu_ps(src + i * lds);
    for (int i = 0; i < 8; i += 2) {
        t[i] = _mm256_unpacklo_ps(r[i], r[i + 1]);
        t[i + 1] = _mm256_unpackhi_ps(r[i], r[i + 1]);
    }
    for (int i = 0; i < 8; i += 4) {
        u[i] = _mm256_shuffle_ps(t[i], t[i + 2], _MM_SHUFFLE(1, 0, 1, 0));
        u[i + 1] = _mm256_shuffle_ps(t[i], t[i + 2], _MM_SHUFFLE(3, 2, 3, 2));
        u[i + 2] = _mm256_shuffle_ps(t[i + 1], t[i + 3], _MM_SHUFFLE(1, 0, 1, 0));
        u[i + 3] = _mm256_shuffle_ps(t[i + 1], t[i + 3], _MM_SHUFFLE(3, 2, 3, 2));
    }
    for (int i = 0; i < 4; i++) {
        _mm256_storeu_ps(dst + i * ldd, _mm256_permute2f128_ps(u[i], u[i + 4], 0x20));
        _mm256_storeu_ps(dst + (i + 4) * ldd, _mm256_permute2f128_ps(u[i], u[i + 4], 0x31));
    }
}

static void transpose(const float *src, int K, int N, float *dst) { /* src (K x N) -> dst (N x K) */
    const int K8 = K / 8 * 8, N8 = N / 8 * 8;
    for (int k = 0; k < K8; k += 8)
        for (int n = 0; n < N8; n += 8) transpose8(src + (long)k * N + n, N, dst + (long)n * K + k, K);
    for (int k = 0; k < K; k++)
        for (int n = k < K8 ? N8 : 0; n < N; n++) dst[(long)n * K + k] = src[(long)k * N + n];
}

static float dot(const float *a, const float *b, int H) {
    vf acc = vzero();
    for (int v = 0; v < H; v += VL) acc = vfma(vload(a + v), vload(b + v), acc);
    return vsum(acc);
}

/* -- the networks -------------------------------------------------------------------------- */

/* where the pieces of the workspace start */
typedef struct {
    float *x, *xn, *xa, *xna, *xpa; /* features of s, s'; [x, a_data], [x', a'], [x, a_pi] */
    float *ah[MAX_LAYERS];          /* the actor's hidden activations (B x H each) */
    float *aout;                    /* the actor's outputs (B x 2 da) */
    float *ch;                      /* critics' activations (E x L x B x H) */
    float *g1, *g2;                 /* gradients at a pre-activation (B x H) */
    float *q, *y, *logp, *qmin;     /* (E x B), (B) ... */
    int *argmin;                    /* (B) */
    float *stdv, *dA, *dout;        /* (B x da), (B x da), (B x 2 da) */
    float *w0c;                     /* a member's [W_s; W_a] ((ds + da) x H) */
    float *actor_wt;                /* the actor's weights transposed: (ds x H), L - 1 x (H x H) */
    float *critic_wt;               /* the critics' hidden weights transposed: E x (L - 1) x (H x H) */
    float *w0t;                     /* the actor's first layer's weight gradient, (ds x H) */
    float *cgrad;                   /* the critic's gradients, parameters' layout (critic_count) */
    float *agrad;                   /* the actor's and log alpha's (actor_count) */
} ws_t;

static long up16(long n) { return (n + 15) / 16 * 16; }

/* the critic's tensors, in critic.parameters() order */
#define C_WS 0
#define C_WA 1
#define C_B0 2
#define C_WO 3
#define C_BO 4
#define C_W(l) (5 + (l) - 1)             /* hidden layer l = 1 .. L - 1 */
#define C_B(l) (5 + (L - 1) + (l) - 1)

static long critic_size(const sac_call *c, int t) {
    const int E = c->E, H = c->H, L = c->L;
    if (t == C_WS) return (long)E * c->ds * H;
    if (t == C_WA) return (long)E * c->da * H;
    if (t == C_B0 || t == C_WO) return (long)E * H;
    if (t == C_BO) return E;
    if (t < C_W(L)) return (long)E * H * H;
    return (long)E * H; /* hidden biases */
}

static long actor_size(const sac_call *c, int t) {
    const int L = c->L, H = c->H;
    if (t == 2 * (L + 1)) return 1; /* log_alpha */
    const int l = t / 2, in = l == 0 ? c->ds : H, out = l == L ? 2 * c->da : H;
    return t % 2 == 0 ? (long)out * in : out;
}

static int critic_count(const sac_call *c) { return 2 * c->L + 3; }
static int actor_count(const sac_call *c) { return 2 * (c->L + 1) + 1; }

static long layout(const sac_call *c, ws_t *w, float *base) {
    const long B = c->B, ds = c->ds, da = c->da, H = c->H, L = c->L, E = c->E;
    float *p = base;
#define TAKE(field, count)                 \
    do {                                   \
        if (w) w->field = p;               \
        p += up16(count);                  \
    } while (0)
    TAKE(x, B * ds);
    TAKE(xn, B * ds);
    TAKE(xa, B * (ds + da));
    TAKE(xna, B * (ds + da));
    TAKE(xpa, B * (ds + da));
    for (int l = 0; l < L; l++) TAKE(ah[l], B * H);
    TAKE(aout, B * 2 * da);
    TAKE(ch, E * L * B * H);
    TAKE(g1, B * H);
    TAKE(g2, B * H);
    TAKE(q, E * B);
    TAKE(y, B);
    TAKE(logp, B);
    TAKE(qmin, B);
    if (w) w->argmin = (int *)p;
    p += up16(B);
    TAKE(stdv, B * da);
    TAKE(dA, B * da);
    TAKE(dout, B * 2 * da);
    TAKE(w0c, (ds + da) * H);
    TAKE(actor_wt, ds * H + (L - 1) * H * H);
    TAKE(critic_wt, E * (L > 1 ? L - 1 : 1) * H * H);
    TAKE(w0t, ds * H);
    long nc = 0, na = 0;
    for (int t = 0; t < critic_count(c); t++) nc += critic_size(c, t);
    for (int t = 0; t < actor_count(c); t++) na += actor_size(c, t);
    TAKE(cgrad, nc);
    TAKE(agrad, na);
#undef TAKE
    return (long)(p - base);
}

/* floats of workspace an update of these sizes needs */
long higoc_sac_workspace(const sac_call *c) { return layout(c, NULL, NULL); }

static float *ch_at(const sac_call *c, const ws_t *w, int m, int l) {
    return w->ch + ((long)m * c->L + l) * c->B * c->H;
}

/* the actor's outputs on features X (B x ds) into w->aout, its hidden activations into w->ah;
 * w->actor_wt holds its weights transposed */
static void actor_forward(const sac_call *c, ws_t *w, const float *X) {
    const int B = c->B, ds = c->ds, H = c->H, L = c->L, no = 2 * c->da;
    float *const *P = c->actor;
    gemm(EP_BIAS_RELU, B, H, ds, X, ds, 1, w->actor_wt, H, w->ah[0], H, P[1], NULL);
    for (int l = 1; l < L; l++)
        gemm(EP_BIAS_RELU, B, H, H, w->ah[l - 1], H, 1, w->actor_wt + (long)ds * H + (long)(l - 1) * H * H, H,
             w->ah[l], H, P[2 * l + 1], NULL);
    const float *Wo = P[2 * L], *bo = P[2 * L + 1];
    for (int b = 0; b < B; b++)
        for (int j = 0; j < no; j++) w->aout[(long)b * no + j] = dot(w->ah[L - 1] + (long)b * H, Wo + (long)j * H, H) + bo[j];
}

static void actor_transpose(const sac_call *c, ws_t *w) {
    const int ds = c->ds, H = c->H;
    transpose(c->actor[0], H, ds, w->actor_wt);
    for (int l = 1; l < c->L; l++) transpose(c->actor[2 * l], H, H, w->actor_wt + (long)ds * H + (long)(l - 1) * H * H);
}

static float softplus(float x) { return x > 20.0f ? x : log1pf(expf(x)); }

/* the tanh-Gaussian sample of every row from w->aout and noise e (B x da): its action into
 * A (row stride lda), sigma into w->stdv, log pi into w->logp */
static void sample(const sac_call *c, ws_t *w, const float *e, float *A, long lda) {
    const int B = c->B, da = c->da;
    /* 0.5 log(2 pi) and log 2 as the reference's Python floats, rounded to float */
    const float half_log_2pi = (float)0.91893853320467267, log2 = (float)0.69314718055994531;
    for (int b = 0; b < B; b++) {
        float lp = 0.0f;
        for (int j = 0; j < da; j++) {
            const float mean = w->aout[(long)b * 2 * da + j], raw = w->aout[(long)b * 2 * da + da + j];
            const float ls = raw < -5.0f ? -5.0f : (raw > 2.0f ? 2.0f : raw);
            const float sd = expf(ls), ej = e[(long)b * da + j];
            const float u = mean + sd * ej;
            const float normal = -0.5f * (ej * ej) - ls - half_log_2pi;
            const float log_det = 2.0f * (log2 - u - softplus(-2.0f * u));
            lp += normal - log_det;
            A[(long)b * lda + j] = tanhf(u);
            w->stdv[(long)b * da + j] = sd;
        }
        w->logp[b] = lp;
    }
}

/* q of member m (params P: critic or target) over the rows of XA (B x (ds + da)) into q (B);
 * its hidden activations into ch(m, .) */
static void critic_forward(const sac_call *c, ws_t *w, float *const *P, int m, const float *XA, float *q) {
    const int B = c->B, ds = c->ds, da = c->da, H = c->H, L = c->L, K = ds + da;
    memcpy(w->w0c, P[C_WS] + (long)m * ds * H, sizeof(float) * ds * H);
    memcpy(w->w0c + (long)ds * H, P[C_WA] + (long)m * da * H, sizeof(float) * da * H);
    gemm(EP_BIAS_RELU, B, H, K, XA, K, 1, w->w0c, H, ch_at(c, w, m, 0), H, P[C_B0] + (long)m * H, NULL);
    for (int l = 1; l < L; l++)
        gemm(EP_BIAS_RELU, B, H, H, ch_at(c, w, m, l - 1), H, 1, P[C_W(l)] + (long)m * H * H, H, ch_at(c, w, m, l), H,
             P[C_B(l)] + (long)m * H, NULL);
    const float *wo = P[C_WO] + (long)m * H, bo = P[C_BO][m];
    const float *top = ch_at(c, w, m, L - 1);
    for (int b = 0; b < B; b++) q[b] = dot(top + (long)b * H, wo, H) + bo;
}

static void critic_transpose(const sac_call *c, ws_t *w) {
    const int H = c->H, L = c->L;
    for (int m = 0; m < c->E; m++)
        for (int l = 1; l < L; l++)
            transpose(c->critic[C_W(l)] + (long)m * H * H, H, H, w->critic_wt + ((long)m * (L - 1) + l - 1) * H * H);
}

/* From the gradient gq (R) at member m's q of the first R rows of its activations ch(m, .): G
 * at its first layer's pre-activation (R x H, returned: w->g1 or w->g2), and, where dP is not
 * NULL, the gradients of its parameters into dP (critic layout; XA the rows' inputs).
 * w->critic_wt holds the member's hidden weights transposed. */
static float *critic_backward(const sac_call *c, ws_t *w, int m, int R, const float *gq, const float *XA,
                              float *const *dP) {
    const int B = R, ds = c->ds, da = c->da, H = c->H, L = c->L, K = ds + da;
    const float *wo = c->critic[C_WO] + (long)m * H;
    const float *top = ch_at(c, w, m, L - 1);
    float *G = w->g1, *G2 = w->g2;
    if (dP) {
        float *dwo = dP[C_WO] + (long)m * H;
        float dbo = 0.0f;
        memset(dwo, 0, sizeof(float) * H);
        for (int b = 0; b < B; b++) {
            const vf g = vset1(gq[b]);
            dbo += gq[b];
            for (int v = 0; v < H; v += VL) vstore(dwo + v, vfma(vload(top + (long)b * H + v), g, vload(dwo + v)));
        }
        dP[C_BO][m] = dbo;
    }
    for (int b = 0; b < B; b++) {
        const vf g = vset1(gq[b]);
        for (int v = 0; v < H; v += VL)
            vstore(G + (long)b * H + v, vkeep_pos(vmul(g, vload(wo + v)), vload(top + (long)b * H + v)));
    }
    for (int l = L - 1; l >= 1; l--) {
        const float *below = ch_at(c, w, m, l - 1);
        if (dP) {
            wgrad(H, H, B, below, H, G, dP[C_W(l)] + (long)m * H * H);
            colsum(H, B, G, dP[C_B(l)] + (long)m * H);
        }
        gemm(EP_MASK, B, H, H, G, H, 1, w->critic_wt + ((long)m * (L - 1) + l - 1) * H * H, H, G2, H, NULL, below);
        float *t = G;
        G = G2;
        G2 = t;
    }
    if (dP) {
        wgrad(ds, H, B, XA, K, G, dP[C_WS] + (long)m * ds * H);
        wgrad(da, H, B, XA + ds, K, G, dP[C_WA] + (long)m * da * H);
        colsum(H, B, G, dP[C_B0] + (long)m * H);
    }
    return G;
}

/* -- Adam and polyak, as torch's foreach ops compute them --------------------------------- */

static void adam(const sac_call *c, float *p, float *m, float *v, const float *g, long n, float step_size,
                 float bc2_sqrt) {
    const float w1 = c->adam_w1, b2 = c->adam_beta2, w2 = c->adam_w2, eps = c->adam_eps;
    long i = 0;
    const vf W1 = vset1(w1), B2 = vset1(b2), W2 = vset1(w2), EPS = vset1(eps), S = vset1(step_size),
             BC = vset1(bc2_sqrt);
    for (; i + VL <= n; i += VL) {
        const vf gv = vload(g + i);
        const vf mv = vadd(vload(m + i), vmul(W1, vsub(gv, vload(m + i))));   /* lerp, weight < 0.5 */
        const vf vv = vadd(vmul(vload(v + i), B2), vmul(vmul(W2, gv), gv));   /* mul_, addcmul_ */
        const vf den = vadd(vdiv(vsqrt(vv), BC), EPS);                        /* sqrt, div_, add_ */
        vstore(p + i, vadd(vload(p + i), vmul(S, vdiv(mv, den))));             /* addcdiv_ */
        vstore(m + i, mv);
        vstore(v + i, vv);
    }
    for (; i < n; i++) {
        const float mi = m[i] + w1 * (g[i] - m[i]);
        const float vi = v[i] * b2 + (w2 * g[i]) * g[i];
        const float den = sqrtf(vi) / bc2_sqrt + eps;
        p[i] = p[i] + step_size * (mi / den);
        m[i] = mi;
        v[i] = vi;
    }
}

static void lerp(float *t, const float *s, long n, float tau) {
    long i = 0;
    const vf T = vset1(tau);
    for (; i + VL <= n; i += VL) vstore(t + i, vadd(vload(t + i), vmul(T, vsub(vload(s + i), vload(t + i)))));
    for (; i < n; i++) t[i] = t[i] + tau * (s[i] - t[i]);
}

/* -- the update ----------------------------------------------------------------------------- */

static double mean_of(const float *a, int n) {
    double s = 0.0;
    for (int i = 0; i < n; i++) s += a[i];
    return s / n;
}

/* One SAC update in place: 0 done; 1 the critic loss is not finite (nothing changed); 2 the actor
 * loss is not finite (the critics stepped, nothing else: as the reference stops); 3 bad sizes. */
int higoc_sac_update(const sac_call *c) {
    const int B = c->B, ds = c->ds, da = c->da, H = c->H, L = c->L, E = c->E, K = ds + da;
    if (B < 1 || ds < 1 || da < 1 || E < 1 || H < NR || H % NR || L < 1 || L > MAX_LAYERS) return 3;
    ws_t w;
    layout(c, &w, c->work);
    float *dC[2 * MAX_LAYERS + 3], *dA_[2 * MAX_LAYERS + 3];
    {
        float *p = w.cgrad;
        for (int t = 0; t < critic_count(c); t++) {
            dC[t] = p;
            p += critic_size(c, t);
        }
        p = w.agrad;
        for (int t = 0; t < actor_count(c); t++) {
            dA_[t] = p;
            p += actor_size(c, t);
        }
    }
    float *const *CP = c->critic;
    const float log_alpha = c->actor[2 * (L + 1)][0], alpha = expf(log_alpha);

    /* features, and the data's rows [x, a] */
    for (int b = 0; b < B; b++) {
        for (int i = 0; i < ds; i++) {
            const float mu = c->norm_mean[i], sd = c->norm_std[i];
            const float x = (c->obs[(long)b * ds + i] - mu) / sd, xn = (c->next_obs[(long)b * ds + i] - mu) / sd;
            w.x[(long)b * ds + i] = x;
            w.xa[(long)b * K + i] = x;
            w.xpa[(long)b * K + i] = x;
            w.xn[(long)b * ds + i] = xn;
            w.xna[(long)b * K + i] = xn;
        }
        for (int j = 0; j < da; j++) w.xa[(long)b * K + ds + j] = c->act[(long)b * da + j];
    }

    /* the soft target (eq. 5, Sec. 6): a' ~ pi(. | s'), min over the target critics */
    actor_transpose(c, &w);
    actor_forward(c, &w, w.xn);
    sample(c, &w, c->eps_next, w.xna + ds, K);
    for (int m = 0; m < E; m++) critic_forward(c, &w, c->target, m, w.xna, w.q + (long)m * B);
    for (int b = 0; b < B; b++) {
        float qn = w.q[b];
        for (int m = 1; m < E; m++) qn = w.q[(long)m * B + b] < qn ? w.q[(long)m * B + b] : qn;
        const float bootstrap = c->discount * (1.0f - c->done[b]);
        w.y[b] = c->rew[b] + bootstrap * (qn - alpha * w.logp[b]);
    }

    /* the critic loss and its gradient, dJ_Q/dQ_e(s, a) = (Q_e - y) / (E B) */
    for (int m = 0; m < E; m++) critic_forward(c, &w, CP, m, w.xa, w.q + (long)m * B);
    double sq = 0.0;
    for (int m = 0; m < E; m++)
        for (int b = 0; b < B; b++) {
            const float d = w.q[(long)m * B + b] - w.y[b];
            sq += (double)d * d;
        }
    const float td = (float)(0.5 * sq / ((double)E * B));
    if (!isfinite(td)) return 1;
    c->metrics[0] = td;
    c->metrics[1] = (float)mean_of(w.q, E * B);
    c->metrics[2] = (float)mean_of(w.y, B);
    critic_transpose(c, &w);
    const float inv_n = 1.0f / ((float)E * (float)B);
    for (int m = 0; m < E; m++) {
        float *gq = w.qmin; /* scratch (B) */
        for (int b = 0; b < B; b++) gq[b] = (w.q[(long)m * B + b] - w.y[b]) * inv_n;
        critic_backward(c, &w, m, B, gq, w.xa, dC);
    }
    for (int t = 0; t < critic_count(c); t++)
        adam(c, CP[t], c->critic_m[t], c->critic_v[t], dC[t], critic_size(c, t), c->critic_step_size,
             c->critic_bc2_sqrt);

    /* the actor loss (eq. 7) against the stepped critics */
    actor_forward(c, &w, w.x);
    sample(c, &w, c->eps_pi, w.xpa + ds, K);
    for (int m = 0; m < E; m++) critic_forward(c, &w, CP, m, w.xpa, w.q + (long)m * B);
    double loss = 0.0, lp_sum = 0.0, q_sum = 0.0;
    for (int b = 0; b < B; b++) {
        int arg = 0;
        float qm = w.q[b];
        for (int m = 1; m < E; m++)
            if (w.q[(long)m * B + b] < qm) {
                qm = w.q[(long)m * B + b];
                arg = m;
            }
        w.qmin[b] = qm;
        w.argmin[b] = arg;
        loss += (double)(alpha * w.logp[b] - qm);
        lp_sum += w.logp[b];
        q_sum += qm;
    }
    const float a_loss = (float)(loss / B);
    if (!isfinite(a_loss)) return 2;
    c->metrics[3] = a_loss;
    c->metrics[4] = (float)(-lp_sum / B);
    c->metrics[5] = (float)(q_sum / B);

    /* dJ_pi/da through the min member of each row (-1 / B there, 0 at the others: min's
     * backward), back to the action: each member's rows gathered to the front of its
     * activations, so the backward runs over those rows only */
    critic_transpose(c, &w);
    memset(w.dA, 0, sizeof(float) * B * da);
    float *gq = w.y; /* scratch (B): y is used up */
    int *rows = (int *)w.qmin; /* scratch (B) */
    for (int b = 0; b < B; b++) gq[b] = -1.0f / (float)B;
    for (int m = 0; m < E; m++) {
        int R = 0;
        for (int b = 0; b < B; b++)
            if (w.argmin[b] == m) rows[R++] = b;
        if (R == 0) continue;
        for (int l = 0; l < L; l++) {
            float *h = ch_at(c, &w, m, l);
            for (int i = 0; i < R; i++)
                if (rows[i] != i) memcpy(h + (long)i * H, h + (long)rows[i] * H, sizeof(float) * H);
        }
        const float *G = critic_backward(c, &w, m, R, gq, NULL, NULL);
        const float *wa = CP[C_WA] + (long)m * da * H;
        for (int i = 0; i < R; i++)
            for (int j = 0; j < da; j++) w.dA[(long)rows[i] * da + j] = dot(G + (long)i * H, wa + (long)j * H, H);
    }
    /* back through tanh and the Gaussian to the actor's outputs [mu, log sigma] */
    const float a_over_b = alpha * (1.0f / (float)B);
    for (int b = 0; b < B; b++)
        for (int j = 0; j < da; j++) {
            const float a = w.xpa[(long)b * K + ds + j], e = c->eps_pi[(long)b * da + j];
            const float mean = w.aout[(long)b * 2 * da + j], sd = w.stdv[(long)b * da + j];
            const float raw = w.aout[(long)b * 2 * da + da + j];
            const float u = mean + sd * e, x = -2.0f * u;
            const float sig = x > 20.0f ? 1.0f : expf(x) / (expf(x) + 1.0f);
            const float du = a_over_b * (2.0f - 4.0f * sig) + w.dA[(long)b * da + j] * (1.0f - a * a);
            const float dls = du * e * sd - a_over_b;
            w.dout[(long)b * 2 * da + j] = du;
            w.dout[(long)b * 2 * da + da + j] = raw >= -5.0f && raw <= 2.0f ? dls : 0.0f;
        }
    /* the actor's backward */
    {
        const int no = 2 * da;
        const float *Wo = c->actor[2 * L], *top = w.ah[L - 1];
        float *dWo = dA_[2 * L], *dbo = dA_[2 * L + 1];
        memset(dWo, 0, sizeof(float) * no * H);
        for (int j = 0; j < no; j++) dbo[j] = 0.0f;
        float *G = w.g1, *G2 = w.g2;
        for (int b = 0; b < B; b++) {
            const float *h = top + (long)b * H, *d = w.dout + (long)b * no;
            for (int j = 0; j < no; j++) {
                const vf dj = vset1(d[j]);
                dbo[j] += d[j];
                for (int v = 0; v < H; v += VL) vstore(dWo + (long)j * H + v, vfma(dj, vload(h + v), vload(dWo + (long)j * H + v)));
            }
            for (int v = 0; v < H; v += VL) {
                vf acc = vzero();
                for (int j = 0; j < no; j++) acc = vfma(vset1(d[j]), vload(Wo + (long)j * H + v), acc);
                vstore(G + (long)b * H + v, vkeep_pos(acc, vload(h + v)));
            }
        }
        for (int l = L - 1; l >= 1; l--) {
            const float *below = w.ah[l - 1];
            /* dW_l (out, in) = G^T h_{l-1}; G_{l-1} = (G W_l) * [h_{l-1} > 0] */
            memset(dA_[2 * l], 0, sizeof(float) * H * H);
            gemm(EP_ACCUMULATE, H, H, B, G, 1, H, below, H, dA_[2 * l], H, NULL, NULL);
            colsum(H, B, G, dA_[2 * l + 1]);
            gemm(EP_MASK, B, H, H, G, H, 1, c->actor[2 * l], H, G2, H, NULL, below);
            float *t = G;
            G = G2;
            G2 = t;
        }
        wgrad(ds, H, B, w.x, ds, G, w.w0t); /* (ds, H): the first layer's gradient transposed */
        transpose(w.w0t, ds, H, dA_[0]);
        colsum(H, B, G, dA_[1]);
    }
    /* the temperature's gradient (eq. 18), and its metrics before the step */
    {
        float tg = 0.0f;
        double al = 0.0;
        const float neg = -1.0f / (float)B;
        for (int b = 0; b < B; b++) {
            tg += neg * (w.logp[b] + c->target_entropy);
            al += (double)(log_alpha * (w.logp[b] + c->target_entropy));
        }
        dA_[2 * (L + 1)][0] = tg;
        c->metrics[6] = alpha;
        c->metrics[7] = (float)(-al / B);
    }
    for (int t = 0; t < actor_count(c); t++)
        adam(c, c->actor[t], c->actor_m[t], c->actor_v[t], dA_[t], actor_size(c, t), c->actor_step_size,
             c->actor_bc2_sqrt);
    for (int t = 0; t < critic_count(c); t++) lerp(c->target[t], CP[t], critic_size(c, t), c->tau);
    return 0;
}
