/* The CQL critic over many actions per state in fp32, forward and backward, on AVX2+FMA (or
 * AVX-512F: the same code at twice the vector width, built with -DHIGOC_AVX512).
 *
 * Built and loaded by higoc/kernels/native.py (gcc, ctypes); the Python side is
 * higoc.kernels.critic_fp32.Fp32ManyActions, which stands in for
 * higoc.kernels.onednn.EnsembleManyActionsSplit where the CPU has AVX2 and FMA.
 *
 * One member of the ensemble over rows r (state s = r / n, action a_r):
 *
 *   H_0 = relu(S_s + a_r W_a)           S = x W_state + b0, one row per state (given)
 *   H_l = relu(H_{l-1} W_l + b_l)       l = 1 .. L-1, W_l (in, out) row-major
 *   q   = H_{L-1} w_out + b_out
 *
 * and its chain rule, with G_l the gradient at layer l's pre-activation:
 *
 *   G_{L-1} = (g_q w_out^T) * [H_{L-1} > 0]          dw_out = H_{L-1}^T g_q
 *   dW_l = H_{l-1}^T G_l,  db_l = 1^T G_l            G_{l-1} = (G_l W_l^T) * [H_{l-1} > 0]
 *   dW_a = A^T G_0,  dS_s = sum of G_0 over the state's rows
 *
 * Rows go in blocks of rb: a block's activations and gradients (rb x H) stay in L1/L2 and the
 * weights (64 KB at H = 128) in L2 from one layer to the next; bias, relu and the relu's mask
 * are applied as each register tile is stored, and the weight gradients accumulate block by
 * block. The forward writes H_1 .. H_{L-1} for the backward (one pass to memory and back);
 * H_0 is recomputed there from S and the actions (da + 1 multiply-adds per element).
 *
 * Every product goes through one register tile (higoc/kernels/vec_fp32.h): MR rows x NR = 2
 * vectors, the K loop broadcasting one element of A per row and loading two vectors of B
 * (BLIS's 6 x 16 for Haswell-class cores). H must be a multiple of NR (higoc_fp32_panel()).
 */
#include "vec_fp32.h"

int higoc_fp32_panel(void) { return NR; }
int higoc_fp32_vector_bits(void) { return 32 * VL; }

/* C (M x N, row stride ldc) = ep(A (M x K, row stride lda) Bp), Bp packed in panels of NR
 * columns (pack_panels); bias (N) for EP_BIAS_RELU, M (mask, row stride ldc) for EP_MASK. */
static void gemm_rows(int ep, int M, int N, int K, const float *A, long lda, const float *Bp, float *C, long ldc,
                      const float *bias, const float *Msk) {
    for (int p = 0; p < N / NR; p++) {
        const float *bp = Bp + (long)p * K * NR;
        for (int i0 = 0; i0 < M; i0 += MR) {
            const int mr = M - i0 < MR ? M - i0 : MR;
            const float *a = A + (long)i0 * lda;
            float *c = C + (long)i0 * ldc + p * NR;
            if (ep == EP_BIAS_RELU) {
                TILE_CASES(EP_BIAS_RELU, K, a, lda, 1, bp, NR, c, ldc, bias + p * NR, NULL)
            } else {
                TILE_CASES(EP_MASK, K, a, lda, 1, bp, NR, c, ldc, NULL, Msk + (long)i0 * ldc + p * NR)
            }
        }
    }
}

/* dW (K x N, row-major) += X^T G over rows < rows: X (rows x K), G (rows x N), row stride ld. */
static void gemm_wgrad(int K, int N, int rows, const float *X, const float *G, long ld, float *dW) {
    for (int i0 = 0; i0 < K; i0 += MR) {
        const int mr = K - i0 < MR ? K - i0 : MR;
        for (int p = 0; p < N / NR; p++) {
            TILE_CASES(EP_ACCUMULATE, rows, X + i0, 1, ld, G + p * NR, ld, dW + (long)i0 * N + p * NR, N, NULL, NULL)
        }
    }
}

/* W (K x N row-major) into panels P[p][k][c] = W[k][p NR + c]; transposed: the panels of W^T
 * (N x K), P[p][j][c] = W[p NR + c][j]. */
static void pack_panels(const float *W, int K, int N, int transposed, float *P) {
    if (!transposed) {
        for (int p = 0; p < N / NR; p++)
            for (int k = 0; k < K; k++) memcpy(P + ((long)p * K + k) * NR, W + (long)k * N + p * NR, NR * sizeof(float));
    } else {
        for (int p = 0; p < K / NR; p++)
            for (int j = 0; j < N; j++)
                for (int c = 0; c < NR; c++) P[((long)p * N + j) * NR + c] = W[(long)(p * NR + c) * N + j];
    }
}

typedef struct {
    int R;       /* rows (B * n) */
    int B;       /* states */
    int n;       /* actions per state */
    int da;      /* action dimensions */
    int H;       /* hidden width, a multiple of NR */
    int L;       /* hidden layers (layer 0 and L - 1 more) */
    int members; /* G * E */
    int E;       /* members per group: member j reads group j / E's actions */
    int rb;      /* rows per block */
    int threads;
    const float *S;         /* (members, B, H): x W_state + b0 */
    const float *acts;      /* (G, R, da) */
    const float *w_action;  /* (members, da, H) */
    const float *const *w;  /* L - 1 of (members, H, H) */
    const float *const *b;  /* L - 1 of (members, 1, H) */
    const float *w_out;     /* (members, H, 1) */
    const float *b_out;     /* (members, 1, 1) */
    float *saved;           /* (L - 1, members, R, H): H_1 .. H_{L-1}, written by the forward */
    float *q;               /* (members, R) */
    const float *gq;        /* (members, R) */
    float *dS;              /* (members, B, H) */
    float *dw_action;       /* (members, da, H) */
    float *const *dw;       /* L - 1 of (members, H, H) */
    float *const *db;       /* L - 1 of (members, 1, H) */
    float *dw_out;          /* (members, H, 1) */
} fp32_call;

/* H_0 of rows r0 .. r0 + rows - 1 of member j into out (rows x H). */
static void layer0(const fp32_call *c, int j, int r0, int rows, float *out) {
    const int H = c->H, da = c->da;
    const float *S = c->S + (long)j * c->B * H;
    const float *acts = c->acts + (long)(j / c->E) * c->R * da;
    const float *wa = c->w_action + (long)j * da * H;
    for (int i = 0; i < rows; i++) {
        const int r = r0 + i;
        const float *s = S + (long)(r / c->n) * H;
        const float *a = acts + (long)r * da;
        float *o = out + (long)i * H;
        for (int v = 0; v < H; v += VL) {
            vf z = vload(s + v);
            for (int t = 0; t < da; t++) z = vfma(vset1(a[t]), vload(wa + (long)t * H + v), z);
            vstore(o + v, vrelu(z));
        }
    }
}

static float *saved_at(const fp32_call *c, int l, int j, int r0) {
    /* H_l (l >= 1) of member j from row r0 */
    return c->saved + (((long)(l - 1) * c->members + j) * c->R + r0) * c->H;
}

static int forward_member(const fp32_call *c, int j) {
    const int H = c->H, L = c->L;
    float *buf0 = alloc_floats((long)c->rb * H);
    float *packed = alloc_floats((long)(L > 1 ? L - 1 : 1) * H * H);
    if (!buf0 || !packed) {
        free(buf0);
        free(packed);
        return 1;
    }
    for (int l = 1; l < L; l++) pack_panels(c->w[l - 1] + (long)j * H * H, H, H, 0, packed + (long)(l - 1) * H * H);
    const float *wo = c->w_out + (long)j * H;
    const float bo = c->b_out[j];
    for (int r0 = 0; r0 < c->R; r0 += c->rb) {
        const int rows = c->R - r0 < c->rb ? c->R - r0 : c->rb;
        layer0(c, j, r0, rows, buf0);
        const float *in = buf0;
        for (int l = 1; l < L; l++) {
            float *out = saved_at(c, l, j, r0);
            gemm_rows(EP_BIAS_RELU, rows, H, H, in, H, packed + (long)(l - 1) * H * H, out, H,
                      c->b[l - 1] + (long)j * H, NULL);
            in = out;
        }
        float *q = c->q + (long)j * c->R + r0;
        for (int i = 0; i < rows; i++) {
            vf acc = vzero();
            for (int v = 0; v < H; v += VL) acc = vfma(vload(in + (long)i * H + v), vload(wo + v), acc);
            q[i] = vsum(acc) + bo;
        }
    }
    free(buf0);
    free(packed);
    return 0;
}

static int backward_member(const fp32_call *c, int j) {
    const int H = c->H, L = c->L, da = c->da;
    float *buf0 = alloc_floats((long)c->rb * H);
    float *g1 = alloc_floats((long)c->rb * H);
    float *g2 = alloc_floats((long)c->rb * H);
    float *packed = alloc_floats((long)(L > 1 ? L - 1 : 1) * H * H);
    if (!buf0 || !g1 || !g2 || !packed) {
        free(buf0);
        free(g1);
        free(g2);
        free(packed);
        return 1;
    }
    for (int l = 1; l < L; l++) pack_panels(c->w[l - 1] + (long)j * H * H, H, H, 1, packed + (long)(l - 1) * H * H);
    const float *wo = c->w_out + (long)j * H;
    const float *acts = c->acts + (long)(j / c->E) * c->R * da;
    const float *gq = c->gq + (long)j * c->R;
    float *dS = c->dS + (long)j * c->B * H;
    float *dwa = c->dw_action + (long)j * da * H;
    float *dwo = c->dw_out + (long)j * H;
    memset(dS, 0, sizeof(float) * c->B * H);
    memset(dwa, 0, sizeof(float) * da * H);
    memset(dwo, 0, sizeof(float) * H);
    for (int l = 1; l < L; l++) {
        memset(c->dw[l - 1] + (long)j * H * H, 0, sizeof(float) * H * H);
        memset(c->db[l - 1] + (long)j * H, 0, sizeof(float) * H);
    }
    for (int r0 = 0; r0 < c->R; r0 += c->rb) {
        const int rows = c->R - r0 < c->rb ? c->R - r0 : c->rb;
        layer0(c, j, r0, rows, buf0);
        const float *top = L > 1 ? saved_at(c, L - 1, j, r0) : buf0;
        for (int i = 0; i < rows; i++) {
            const vf g = vset1(gq[r0 + i]);
            const float *h = top + (long)i * H;
            for (int v = 0; v < H; v += VL) {
                const vf hv = vload(h + v);
                vstore(dwo + v, vfma(hv, g, vload(dwo + v)));
                vstore(g1 + (long)i * H + v, vkeep_pos(vmul(g, vload(wo + v)), hv));
            }
        }
        for (int l = L - 1; l >= 1; l--) {
            const float *below = l > 1 ? saved_at(c, l - 1, j, r0) : buf0;
            gemm_wgrad(H, H, rows, below, g1, H, c->dw[l - 1] + (long)j * H * H);
            float *db = c->db[l - 1] + (long)j * H;
            for (int v = 0; v < H; v += VL) {
                vf acc = vload(db + v);
                for (int i = 0; i < rows; i++) acc = vadd(acc, vload(g1 + (long)i * H + v));
                vstore(db + v, acc);
            }
            gemm_rows(EP_MASK, rows, H, H, g1, H, packed + (long)(l - 1) * H * H, g2, H, NULL, below);
            float *t = g1;
            g1 = g2;
            g2 = t;
        }
        for (int i = 0; i < rows; i++) {
            const int r = r0 + i;
            float *ds = dS + (long)(r / c->n) * H;
            const float *g = g1 + (long)i * H;
            const float *a = acts + (long)r * da;
            for (int v = 0; v < H; v += VL) {
                const vf gv = vload(g + v);
                vstore(ds + v, vadd(vload(ds + v), gv));
                for (int t = 0; t < da; t++)
                    vstore(dwa + (long)t * H + v, vfma(vset1(a[t]), gv, vload(dwa + (long)t * H + v)));
            }
        }
    }
    free(buf0);
    free(g1);
    free(g2);
    free(packed);
    return 0;
}

static int check(const fp32_call *c) {
    if (c->H <= 0 || c->H % NR || c->L < 1 || c->rb < 1 || c->n < 1 || c->E < 1 || c->R != c->B * c->n)
        return 2;
    return 0;
}

/* q of every member; H_1 .. H_{L-1} into saved. 0 on success. */
int higoc_fp32_critic_forward(const fp32_call *c) {
    int rc = check(c);
    if (rc) return rc;
#pragma omp parallel for num_threads(c->threads > 0 ? c->threads : 1) schedule(dynamic) reduction(| : rc)
    for (int j = 0; j < c->members; j++) rc |= forward_member(c, j);
    return rc;
}

/* every gradient from gq and what the forward saved. 0 on success. */
int higoc_fp32_critic_backward(const fp32_call *c) {
    int rc = check(c);
    if (rc) return rc;
#pragma omp parallel for num_threads(c->threads > 0 ? c->threads : 1) schedule(dynamic) reduction(| : rc)
    for (int j = 0; j < c->members; j++) rc |= backward_member(c, j);
    return rc;
}
