/* The CEM planner's objective in fp32 on AVX2+FMA (or AVX-512F, -DHIGOC_AVX512): the segment
 * values V(g_{i-1}, g_i) of paper eq. (4) for every candidate latent sequence, in one call per
 * CEM iteration.
 *
 * Built and loaded by higoc/kernels/native.py (gcc, ctypes); the Python side is
 * higoc.kernels.planner_fp32, which FusedObjective (higoc.kernels.fused_planner) calls in fp32
 * where this kernel runs. The weights are FusedObjective's folded fp32 layers, their first
 * layers' columns laid out anew (higoc.kernels.planner_fp32.PlanValues) so that each reads one
 * column range of a row buffer [g_{i-1} | a_i | g_i | z_{i+1}]:
 *
 *   decoder step i + 1 reads [g_i, z_{i+1}] (the VAE: z_{i+1} alone) and gives
 *                g_{i+1} = g_i + f(g_i, z_{i+1})  (the VAE: g_{i+1} = f(z_{i+1})),
 *   the actor    reads [g_{i-1}, a_i, g_i] (zero weights on a_i) and gives a_i = tanh(mean),
 *   each critic  reads [g_{i-1}, a_i, g_i] and gives Q_e;  V = min_e Q_e.
 *
 * At the first step the leading columns (the decoder's g_0, the values' g_{i-1}) are s_0 for
 * every candidate: their share b + s_0 W is computed once a call and those columns skipped
 * (11 % of an H = 1 batch on the driving shapes, 2.5 % at H = 7).
 *
 * Rows (candidates) go in blocks of rb: a block runs the whole chain i = 1..H and all three
 * networks at every step with its activations (rb x hidden) in L1/L2, so the only traffic to
 * memory is the latents in and the values and goals out. The weights (about 400 KB at the
 * standard 2x128 sizes) stay in L2 across blocks.
 *
 * Every product goes through one register tile: MR rows x NR = 2 vectors, the K loop
 * broadcasting one element of A per row and loading two vectors of a packed weight panel
 * (higoc/kernels/vec_fp32.h, the critic kernel's too; a bias-only epilogue for output layers).
 * Layers of at most 4 outputs (the actor's mean, the critic's Q) are dot products instead.
 */
#include "vec_fp32.h"

#define MAX_LAYERS 8
#define MAX_MEMBERS 8
#define MAX_DOT 4

int higoc_plan_panel(void) { return NR; }
int higoc_plan_max_layers(void) { return MAX_LAYERS; }
int higoc_plan_max_members(void) { return MAX_MEMBERS; }
int higoc_plan_max_dot(void) { return MAX_DOT; }

/* C (M x N, row stride ldc) = A (M x K, row stride lda) Bp + bias, relu'd if relu; Bp in panels
 * of NR columns (P[p][k][c] = W[k][p NR + c]) pstride floats apart, N a multiple of NR. */
static void gemm_rows_strided(int relu, int M, int N, int K, const float *A, long lda, const float *Bp, long pstride,
                              const float *bias, float *C, long ldc) {
    for (int p = 0; p < N / NR; p++) {
        const float *bp = Bp + (long)p * pstride;
        for (int i0 = 0; i0 < M; i0 += MR) {
            const int mr = M - i0 < MR ? M - i0 : MR;
            const float *a = A + (long)i0 * lda;
            float *c = C + (long)i0 * ldc + p * NR;
            if (relu) {
                TILE_CASES(EP_BIAS_RELU, K, a, lda, 1, bp, NR, c, ldc, bias + p * NR, NULL)
            } else {
                TILE_CASES(EP_BIAS, K, a, lda, 1, bp, NR, c, ldc, bias + p * NR, NULL)
            }
        }
    }
}

static void gemm_rows(int relu, int M, int N, int K, const float *A, long lda, const float *Bp, const float *bias,
                      float *C, long ldc) {
    gemm_rows_strided(relu, M, N, K, A, lda, Bp, (long)K * NR, bias, C, ldc);
}

/* out[i * ldo + o] = A_i . W_o + b_o for o < N <= MAX_DOT: W row-major (N x K), K a multiple of
 * 2 VL. Two accumulators per output break the FMA latency chain. */
static void dot_rows(int M, int N, int K, const float *A, long lda, const float *W, const float *b, float *out,
                     long ldo) {
    for (int i = 0; i < M; i++) {
        const float *a = A + (long)i * lda;
        vf s0[MAX_DOT], s1[MAX_DOT];
        for (int o = 0; o < N; o++) {
            s0[o] = vzero();
            s1[o] = vzero();
        }
        for (int k = 0; k < K; k += 2 * VL) {
            const vf x0 = vload(a + k), x1 = vload(a + k + VL);
            for (int o = 0; o < N; o++) {
                s0[o] = vfma(x0, vload(W + (long)o * K + k), s0[o]);
                s1[o] = vfma(x1, vload(W + (long)o * K + k + VL), s1[o]);
            }
        }
        for (int o = 0; o < N; o++) out[(long)i * ldo + o] = vsum(vadd(s0[o], s1[o])) + b[o];
    }
}

/* For an 8-bit mask: the positions of its set bits, packed first (a left-pack table, 2 KB). */
static unsigned char PACK8[256][8];
static int pack8_ready;

static void pack8_init(void) {
    for (int m = 0; m < 256; m++) {
        int n = 0;
        for (int j = 0; j < 8; j++)
            if (m >> j & 1) PACK8[m][n++] = (unsigned char)j;
        for (; n < 8; n++) PACK8[m][n] = 0;
    }
    pack8_ready = 1;
}

/* The nonzero columns of each row of A (M x K, row stride lda; K a multiple of 8) into idx (row
 * i from idx[i * K], as offsets k * NR into a packed panel), their values into vals (likewise)
 * and their counts into nnz; returns the nonzeros in all. Eight columns at a time: a compare, an 8-bit mask, a left-pack table. */
static long compact_rows(int M, int K, const float *A, long lda, int *idx, float *vals, int *nnz) {
    long total = 0;
    const __m256 zero = _mm256_setzero_ps();
    for (int i = 0; i < M; i++) {
        const float *a = A + (long)i * lda;
        int *out = idx + (long)i * K, n = 0;
        float *val = vals + (long)i * K;
        for (int k = 0; k < K; k += 8) {
            const __m256 x = _mm256_loadu_ps(a + k);
            const int m = _mm256_movemask_ps(_mm256_cmp_ps(x, zero, _CMP_NEQ_UQ));
            const __m256i perm = _mm256_cvtepu8_epi32(_mm_loadl_epi64((const __m128i *)PACK8[m]));
            const __m256i pos = _mm256_add_epi32(perm, _mm256_set1_epi32(k));
            _mm256_storeu_si256((__m256i *)(out + n), _mm256_mullo_epi32(pos, _mm256_set1_epi32(NR)));
            _mm256_storeu_ps(val + n, _mm256_permutevar8x32_ps(x, perm));
            n += __builtin_popcount((unsigned)m);
        }
        nnz[i] = n;
        total += n;
    }
    return total;
}

/* Row i of C over np panels (np * NR columns from panel Bp) = A_i Bp + bias (relu'd if relu),
 * from the row's nonzeros only: an exact zero of a relu'd input adds nothing to a finite
 * product. ch independent chains of accumulators (the nonzeros taken round-robin) keep
 * np * 2 * ch FMAs in flight; they are added at the end (another order of sums). Four panels
 * and one chain where there are four: two scalar loads (the offset, the input) for eight
 * vectors of B, where two panels in two chains took two for four (measured 7-12 % faster). */
static inline __attribute__((always_inline)) void sparse_row(const int np, const int ch, const int relu, int K,
                                                             const float *val, const int *idx, int n, const float *Bp,
                                                             const float *bias, float *c) {
    vf acc[4][4][2];
    const float *bp[4];
    for (int p = 0; p < np; p++) bp[p] = Bp + (long)p * K * NR;
    for (int q = 0; q < ch; q++)
        for (int p = 0; p < np; p++) acc[q][p][0] = acc[q][p][1] = vzero();
    int t = 0;
    for (; t + ch <= n; t += ch) {
        for (int q = 0; q < ch; q++) {
            const long off = idx[t + q];
            const vf x = vset1(val[t + q]);
            for (int p = 0; p < np; p++) {
                const float *b = bp[p] + off;
                acc[q][p][0] = vfma(x, vload(b), acc[q][p][0]);
                acc[q][p][1] = vfma(x, vload(b + VL), acc[q][p][1]);
            }
        }
    }
    for (; t < n; t++) {
        const long off = idx[t];
        const vf x = vset1(val[t]);
        for (int p = 0; p < np; p++) {
            const float *b = bp[p] + off;
            acc[0][p][0] = vfma(x, vload(b), acc[0][p][0]);
            acc[0][p][1] = vfma(x, vload(b + VL), acc[0][p][1]);
        }
    }
    for (int p = 0; p < np; p++) {
        vf u = acc[0][p][0], v = acc[0][p][1];
        for (int q = 1; q < ch; q++) {
            u = vadd(u, acc[q][p][0]);
            v = vadd(v, acc[q][p][1]);
        }
        u = vadd(u, vload(bias + p * NR));
        v = vadd(v, vload(bias + p * NR + VL));
        if (relu) {
            u = vrelu(u);
            v = vrelu(v);
        }
        vstore(c + p * NR, u);
        vstore(c + p * NR + VL, v);
    }
}

/* gemm_rows for an A of relu outputs, from each row's nonzeros (compact_rows) where they are
 * few enough to pay for the row-wise product: its B loads are not shared between rows, so it
 * is bound by loads (two vectors a cycle) where the tile is bound by FMAs. By four panels, then
 * two, then one. */
static void gemm_relu_input(int relu, int M, int N, int K, const float *A, long lda, const float *Bp,
                            const float *bias, float *C, long ldc, int *idx, float *vals, int *nnz) {
    /* the density from the first rows: above 0.6 nonzero the shared-B tile (measured on the Zen 3
     * kind, one thread, the driving shapes: at 0.5 the two are level, at a third the row-wise
     * product is 20-30 % faster) */
    const int sample = M < 8 ? M : 8;
    if (compact_rows(sample, K, A, lda, idx, vals, nnz) * 5 > (long)sample * K * 3) {
        gemm_rows(relu, M, N, K, A, lda, Bp, bias, C, ldc);
        return;
    }
    compact_rows(M - sample, K, A + (long)sample * lda, lda, idx + (long)sample * K, vals + (long)sample * K,
                 nnz + sample);
    int p = 0;
    for (; p + 4 <= N / NR; p += 4) {
        const float *bp = Bp + (long)p * K * NR;
        for (int i = 0; i < M; i++) {
            float *c = C + (long)i * ldc + p * NR;
            if (relu)
                sparse_row(4, 1, 1, K, vals + (long)i * K, idx + (long)i * K, nnz[i], bp, bias + p * NR, c);
            else
                sparse_row(4, 1, 0, K, vals + (long)i * K, idx + (long)i * K, nnz[i], bp, bias + p * NR, c);
        }
    }
    for (; p + 3 <= N / NR; p += 3) { /* the driving decoder's 48 outputs (35 padded) */
        const float *bp = Bp + (long)p * K * NR;
        for (int i = 0; i < M; i++) {
            float *c = C + (long)i * ldc + p * NR;
            if (relu)
                sparse_row(3, 1, 1, K, vals + (long)i * K, idx + (long)i * K, nnz[i], bp, bias + p * NR, c);
            else
                sparse_row(3, 1, 0, K, vals + (long)i * K, idx + (long)i * K, nnz[i], bp, bias + p * NR, c);
        }
    }
    for (; p + 2 <= N / NR; p += 2) {
        const float *bp = Bp + (long)p * K * NR;
        for (int i = 0; i < M; i++) {
            float *c = C + (long)i * ldc + p * NR;
            if (relu)
                sparse_row(2, 2, 1, K, vals + (long)i * K, idx + (long)i * K, nnz[i], bp, bias + p * NR, c);
            else
                sparse_row(2, 2, 0, K, vals + (long)i * K, idx + (long)i * K, nnz[i], bp, bias + p * NR, c);
        }
    }
    for (; p < N / NR; p++) {
        const float *bp = Bp + (long)p * K * NR;
        for (int i = 0; i < M; i++) {
            float *c = C + (long)i * ldc + p * NR;
            if (relu)
                sparse_row(1, 4, 1, K, vals + (long)i * K, idx + (long)i * K, nnz[i], bp, bias + p * NR, c);
            else
                sparse_row(1, 4, 0, K, vals + (long)i * K, idx + (long)i * K, nnz[i], bp, bias + p * NR, c);
        }
    }
}

typedef struct {
    int layers;             /* linear layers; relu after each but the last */
    int col;                /* the first column of the row buffer the first layer reads */
    int k[MAX_LAYERS];      /* inputs per layer */
    int n[MAX_LAYERS];      /* outputs per layer: a multiple of NR, or <= MAX_DOT for a dot last layer */
    int dot_last;           /* the last layer as dot products (W row-major (n, k)) */
    int head;               /* the first layer's leading columns that hold s_0 at the first step (or 0) */
    const float *w[MAX_LAYERS]; /* packed panels, (n / NR, k, NR); the dot layer (n, k) */
    const float *b[MAX_LAYERS]; /* (n) */
} mlp_t;

typedef struct {
    int P;       /* candidates */
    int H;       /* segments */
    int d;       /* observation (goal) dimensions */
    int zd;      /* latent dimensions */
    int da;      /* action dimensions */
    int hidden;  /* the widest layer (scratch width), a multiple of NR */
    int rb;      /* rows per block */
    int threads;
    int conditional; /* 1: CVAE, g_{i+1} = g_i + f(g_i, z); 0: VAE, g_{i+1} = f(z) */
    int members;
    const float *s0;  /* (d) */
    const float *z;   /* (P, H, zd) */
    mlp_t decoder;    /* its last layer's n: d rounded up to NR */
    mlp_t actor;      /* the mean rows of its last layer: n = da, a dot layer */
    mlp_t critic[MAX_MEMBERS]; /* n = 1, a dot layer */
    float *v;         /* (H, P): V(g_{i-1}, g_i), segment i in row i - 1 */
    float *goals;     /* (H + 1, P, d): g_0 = s_0, g_1 .. g_H */
    float prior_weight; /* lambda */
    float prior_const;  /* -lambda / 2 * H zd log(2 pi) */
    float *terms;     /* (4, P): J's named terms and J itself, see finish_block */
} plan_call;

/* The MLP m on rows < M of the row buffer X (stride ldx) from its column m->col; hidden layers
 * through h0 / h1 (M x hidden); the last layer's outputs into out (stride ldo). */
static void mlp_forward(const mlp_t *m, int M, const float *X, long ldx, float *h0, float *h1, long ldh, float *out,
                        long ldo, int *idx, float *vals, int *nnz, const float *head_bias) {
    const float *in = X + m->col;
    long ld = ldx;
    for (int l = 0; l < m->layers - 1; l++) {
        float *h = (l % 2) ? h1 : h0;
        if (l == 0 && head_bias) /* the first step: s_0's part is in head_bias, once per call */
            gemm_rows_strided(1, M, m->n[0], m->k[0] - m->head, in + m->head, ld, m->w[0] + (long)m->head * NR,
                              (long)m->k[0] * NR, head_bias, h, ldh);
        else if (l == 0) /* the first layer's inputs are goals, latents, actions: dense */
            gemm_rows(1, M, m->n[l], m->k[l], in, ld, m->w[l], m->b[l], h, ldh);
        else
            gemm_relu_input(1, M, m->n[l], m->k[l], in, ld, m->w[l], m->b[l], h, ldh, idx, vals, nnz);
        in = h;
        ld = ldh;
    }
    const int l = m->layers - 1;
    if (m->dot_last)
        dot_rows(M, m->n[l], m->k[l], in, ld, m->w[l], m->b[l], out, ldo);
    else
        gemm_relu_input(0, M, m->n[l], m->k[l], in, ld, m->w[l], m->b[l], out, ldo, idx, vals, nnz);
}

/* b + s_0 W[:head] for m's first layer (n[0] floats into out): what its first `head` inputs
 * add at the first step, where they are s_0 for every candidate. */
static void head_bias(const mlp_t *m, const float *s0, float *out) {
    const int K = m->k[0];
    for (int p = 0; p < m->n[0] / NR; p++)
        for (int c = 0; c < NR; c++) {
            float acc = 0.0f;
            for (int k = 0; k < m->head; k++) acc += s0[k] * m->w[0][((long)p * K + k) * NR + c];
            out[p * NR + c] = m->b[0][p * NR + c] + acc;
        }
}

static int run_block(const plan_call *c, const float *const *heads, int p0, int rows) {
    const int d = c->d, zd = c->zd, da = c->da, H = c->H, P = c->P;
    const long width = da + 2 * d + zd; /* [g_prev | a | g | z_next] */
    const long gp = 0, ac = d, gc = da + d, zc = da + 2 * d;
    const int dec_out = c->decoder.n[c->decoder.layers - 1];
    float *X = alloc_floats((long)rows * width);
    float *h0 = alloc_floats((long)rows * c->hidden);
    float *h1 = alloc_floats((long)rows * c->hidden);
    float *f = alloc_floats((long)rows * dec_out);
    float *act = alloc_floats((long)rows * MAX_DOT);
    float *q = alloc_floats((long)rows);
    float *qm = alloc_floats((long)rows);
    int *idx = (int *)alloc_floats((long)rows * c->hidden);
    int *nnz = (int *)alloc_floats((long)rows);
    float *vals = alloc_floats((long)rows * c->hidden);
    if (!X || !h0 || !h1 || !f || !act || !q || !qm || !idx || !nnz || !vals) {
        free(X), free(h0), free(h1), free(f), free(act), free(q), free(qm), free(idx), free(nnz), free(vals);
        return 1;
    }
    /* row i = 0: g = s_0, z_next = z_1 */
    for (int r = 0; r < rows; r++) {
        float *x = X + r * width;
        memset(x, 0, sizeof(float) * (size_t)(d + da));
        memcpy(x + gc, c->s0, sizeof(float) * (size_t)d);
        memcpy(x + zc, c->z + ((long)(p0 + r) * H) * zd, sizeof(float) * (size_t)zd);
        memcpy(c->goals + (long)(p0 + r) * d, c->s0, sizeof(float) * (size_t)d);
    }
    for (int i = 1; i <= H; i++) {
        /* g_i from [g_{i-1}, z_i] */
        mlp_forward(&c->decoder, rows, X, width, h0, h1, c->hidden, f, dec_out, idx, vals, nnz, i == 1 ? heads[0] : NULL);
        for (int r = 0; r < rows; r++) {
            float *x = X + r * width;
            const float *fr = f + (long)r * dec_out;
            float *goal = c->goals + ((long)i * P + p0 + r) * d;
            for (int j = 0; j < d; j++) {
                const float g = c->conditional ? x[gc + j] + fr[j] : fr[j];
                x[gp + j] = x[gc + j];
                x[gc + j] = g;
                goal[j] = g;
            }
            if (i < H) memcpy(x + zc, c->z + ((long)(p0 + r) * H + i) * zd, sizeof(float) * (size_t)zd);
        }
        /* a_i = tanh(pi's mean) from [g_{i-1}, g_i] */
        mlp_forward(&c->actor, rows, X, width, h0, h1, c->hidden, act, MAX_DOT, idx, vals, nnz, i == 1 ? heads[1] : NULL);
        for (int r = 0; r < rows; r++)
            for (int j = 0; j < da; j++) X[r * width + ac + j] = tanhf(act[r * MAX_DOT + j]);
        /* V = min_e Q_e(g_{i-1}, a_i, g_i), NaN kept as torch.minimum keeps it */
        for (int e = 0; e < c->members; e++) {
            mlp_forward(&c->critic[e], rows, X, width, h0, h1, c->hidden, e ? qm : q, 1, idx, vals, nnz, i == 1 ? heads[2 + e] : NULL);
            if (e)
                for (int r = 0; r < rows; r++) q[r] = (qm[r] < q[r] || qm[r] != qm[r]) ? qm[r] : q[r];
        }
        memcpy(c->v + (long)(i - 1) * P + p0, q, sizeof(float) * (size_t)rows);
    }
    free(X), free(h0), free(h1), free(f), free(act), free(q), free(qm), free(idx), free(nnz), free(vals);
    return 0;
}

/* The objective's terms for the block's rows, as plan_objective names and adds them:
 * first_segment_value V(s_0, g_1), later_segment_values sum_{i >= 2} V(g_{i-1}, g_i),
 * latent_prior lambda sum_i log N(z_i; 0, I) = -lambda / 2 |z|^2 - lambda / 2 H zd log 2 pi,
 * and J = first + later + prior. */
static void finish_block(const plan_call *c, int p0, int rows) {
    const int H = c->H, P = c->P, n = H * c->zd;
    for (int r = 0; r < rows; r++) {
        const int p = p0 + r;
        float later = 0.0f, sq = 0.0f;
        for (int i = 1; i < H; i++) later += c->v[(long)i * P + p];
        const float *z = c->z + (long)p * n;
        for (int j = 0; j < n; j++) sq += z[j] * z[j];
        const float first = c->v[p], prior = c->prior_const - 0.5f * c->prior_weight * sq;
        c->terms[p] = first;
        c->terms[P + p] = later;
        c->terms[2L * P + p] = prior;
        c->terms[3L * P + p] = first + later + prior;
    }
}

static int check_mlp(const mlp_t *m, int hidden) {
    if (m->layers < 1 || m->layers > MAX_LAYERS || m->head < 0 || m->head > m->k[0]) return 1;
    for (int l = 0; l < m->layers; l++) {
        const int last = l == m->layers - 1;
        if (m->k[l] <= 0 || m->n[l] <= 0) return 1;
        if (l > 0 && m->k[l] != m->n[l - 1]) return 1;
        if (last && m->dot_last) {
            if (m->n[l] > MAX_DOT || m->k[l] % (2 * VL)) return 1;
        } else if (m->n[l] % NR || (!last && m->n[l] > hidden)) {
            return 1;
        }
    }
    return 0;
}

/* Every segment value and goal of the batch. 0 on success. */
int higoc_plan_values(const plan_call *c) {
    if (!pack8_ready) pack8_init(); /* idempotent: a race writes the same bytes */
    if (c->P < 1 || c->H < 1 || c->rb < 1 || c->members < 1 || c->members > MAX_MEMBERS || c->da > MAX_DOT ||
        c->hidden % NR)
        return 2;
    if (check_mlp(&c->decoder, c->hidden) || c->decoder.dot_last || c->decoder.n[c->decoder.layers - 1] < c->d)
        return 3;
    if (check_mlp(&c->actor, c->hidden) || !c->actor.dot_last || c->actor.n[c->actor.layers - 1] != c->da) return 4;
    for (int e = 0; e < c->members; e++)
        if (check_mlp(&c->critic[e], c->hidden) || !c->critic[e].dot_last || c->critic[e].n[c->critic[e].layers - 1] != 1)
            return 5;
    /* s_0's share of each first layer at the first step: once per call, not per candidate */
    float *head_store = alloc_floats((long)(2 + c->members) * c->hidden);
    if (!head_store) return 1;
    const float *heads[2 + MAX_MEMBERS];
    const mlp_t *firsts[2 + MAX_MEMBERS] = {&c->decoder, &c->actor};
    for (int e = 0; e < c->members; e++) firsts[2 + e] = &c->critic[e];
    for (int j = 0; j < 2 + c->members; j++) {
        float *hb = head_store + (long)j * c->hidden;
        heads[j] = NULL;
        if (firsts[j]->head > 0 && firsts[j]->layers > 1) {
            head_bias(firsts[j], c->s0, hb);
            heads[j] = hb;
        }
    }
    const int blocks = (c->P + c->rb - 1) / c->rb;
    int rc = 0;
#pragma omp parallel for num_threads(c->threads > 0 ? c->threads : 1) schedule(static) reduction(| : rc)
    for (int blk = 0; blk < blocks; blk++) {
        const int p0 = blk * c->rb;
        const int rows = c->P - p0 < c->rb ? c->P - p0 : c->rb;
        const int failed = run_block(c, heads, p0, rows);
        if (!failed) finish_block(c, p0, rows);
        rc |= failed;
    }
    free(head_store);
    return rc;
}
