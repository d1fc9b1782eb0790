/* The CQL critic over many actions per state, forward and backward, on AMX-bf16 tiles.
 *
 * Built and loaded by higoc/kernels/native.py (gcc, ctypes); the Python side is
 * higoc.kernels.amx.AmxManyActions, which stands in for higoc.algos.nets.EnsembleManyActions (oneDNN)
 * in bf16 where the CPU has AMX.
 *
 * One member of the ensemble is an MLP over rows X (R, K0): layer 0 is X W0 (the bias of layer
 * 0 rides in a column of ones in X), layers i = 1..L-1 are H_{i-1} W_i + b_i, each followed by
 * relu, and q = H_{L-1} w_out + b_out. The backward pass is the chain rule for that MLP:
 *
 *   G_{L-1} = (g_q w_out^T) * [P_{L-1} > 0]          dw_out = H_{L-1}^T g_q
 *   dW_i = H_{i-1}^T G_i,  db_i = 1^T G_i            G_{i-1} = (G_i W_i^T) * [H_{i-1} > 0]
 *   dW_0 = X^T G_0
 *
 * Why by hand: at CQL's sizes (B (3n + 1) = 7,936 rows, 256 hidden) every activation is 4 MB
 * a member in bf16, and the library path spends most of its time moving them between DRAM and
 * the cores (BENCHMARKS.md). Here the rows go in blocks of RB: a block's activations and
 * gradients stay in L2 from the forward recompute to the weight gradients, and nothing of size
 * (R, hidden) is ever written to memory. The backward pass recomputes the forward of its block
 * instead of reading it back (one more forward, about a third more FLOPs, against no traffic).
 *
 * Layouts (bf16 as uint16_t, fp32 accumulation in the tiles):
 *   row-major      M[r][j]
 *   "vnni" (AMX's B operand) of a (K, N) matrix: V[k / 2][2 n + k % 2] = M[k][n], pairs of rows
 *                  interleaved, stored tile by tile (vnni_at)
 * The weight gradients reduce over rows, so they need one operand with rows contiguous: the
 * transposed activations H^T. They come from a second, transposed forward of the block
 * (H_i^T = relu(W_i^T H_{i-1}^T)), which AMX does at the cost of a matmul instead of a
 * transpose. Its input (X^T in vnni pairs) and the A operand of dW_0 (X^T) are gathered from
 * the block's rows.
 *
 * The hidden width H is a multiple of 32; rows and the first layer's inputs are padded here.
 */
#define _GNU_SOURCE /* syscall */
#include <immintrin.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/syscall.h>
#include <unistd.h>

#ifndef RB
#define RB 128 /* rows per block: a block's buffers are about 0.5 MB at H = 256 */
#endif

typedef uint16_t bf16;

typedef struct {
    uint8_t palette;
    uint8_t start_row;
    uint8_t reserved[14];
    uint16_t colsb[16];
    uint8_t rows[16];
} tile_config;

/* Tiles 0-3: a 32 x 32 fp32 block of C; 4-5: two 16 x 32 bf16 row strips of A; 6-7: two
 * 32 x 16 bf16 column strips of B (vnni). */
static void tiles_on(void) {
    tile_config cfg;
    memset(&cfg, 0, sizeof cfg);
    cfg.palette = 1;
    for (int t = 0; t < 8; t++) {
        cfg.rows[t] = 16;
        cfg.colsb[t] = 64;
    }
    _tile_loadconfig(&cfg);
}

/* Ask Linux for the AMX tile state (ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA). 0 on success. */
int higoc_amx_init(void) {
    return (int)syscall(SYS_arch_prctl, 0x1023, 18);
}

/* C (M, N) fp32 (+)= A (M, K) row-major bf16 . B (K, N) in blocked vnni (see vnni_at); all
 * multiples of 32. Strides in elements: lda of A, ldc of C. Blocked B: each tile's 1 KB is
 * contiguous, which the tile loads stream from L2 about a third faster than strided rows. */
static void gemm(int M, int N, int K, const bf16 *A, int lda, const bf16 *B, float *C, int ldc, int accumulate) {
    const int KB = K / 32;
    for (int i = 0; i < M; i += 32) {
        for (int j = 0; j < N; j += 32) {
            float *c = C + (size_t)i * ldc + j;
            if (accumulate) {
                _tile_loadd(0, c, ldc * 4);
                _tile_loadd(1, c + 16, ldc * 4);
                _tile_loadd(2, c + (size_t)16 * ldc, ldc * 4);
                _tile_loadd(3, c + (size_t)16 * ldc + 16, ldc * 4);
            } else {
                _tile_zero(0);
                _tile_zero(1);
                _tile_zero(2);
                _tile_zero(3);
            }
            const bf16 *b0 = B + (size_t)(j / 16) * KB * 512, *b1 = b0 + (size_t)KB * 512;
            for (int kb = 0; kb < KB; kb++) {
                const bf16 *a = A + (size_t)i * lda + 32 * kb;
                _tile_loadd(4, a, lda * 2);
                _tile_loadd(5, a + (size_t)16 * lda, lda * 2);
                _tile_loadd(6, b0 + (size_t)kb * 512, 64);
                _tile_loadd(7, b1 + (size_t)kb * 512, 64);
                _tile_dpbf16ps(0, 4, 6);
                _tile_dpbf16ps(1, 4, 7);
                _tile_dpbf16ps(2, 5, 6);
                _tile_dpbf16ps(3, 5, 7);
            }
            _tile_stored(0, c, ldc * 4);
            _tile_stored(1, c + 16, ldc * 4);
            _tile_stored(2, c + (size_t)16 * ldc, ldc * 4);
            _tile_stored(3, c + (size_t)16 * ldc + 16, ldc * 4);
        }
    }
}

/* Blocked vnni of a (K, N) matrix M: tile (kb, jb) = rows 32 kb.., columns 16 jb.. is 16 lines
 * of 32 values, line p holding M[32 kb + 2p][16 jb + t], M[32 kb + 2p + 1][16 jb + t] for
 * t < 16, at this offset; the pair (2p, 2p + 1) of rows k = 32 kb + 2p is vnni row k / 2. */
static inline size_t vnni_at(int K, int k2, int jb) {
    return ((size_t)jb * (K / 32) + k2 / 16) * 512 + (size_t)(k2 % 16) * 32;
}

static inline __m256i to_bf16(__m512 v) { return (__m256i)_mm512_cvtneps_pbh(v); }

static inline __m512i to_bf16x2(__m512 lo, __m512 hi) {
    return _mm512_inserti64x4(_mm512_castsi256_si512(to_bf16(lo)), to_bf16(hi), 1);
}

/* Blocked vnni V of row-major bf16 M (K, N), both multiples of 32. */
static void rows_to_vnni(const bf16 *M, int K, int N, bf16 *V) {
    const __m512i lo = _mm512_set_epi16(47, 15, 46, 14, 45, 13, 44, 12, 43, 11, 42, 10, 41, 9, 40, 8, 39, 7, 38, 6,
                                        37, 5, 36, 4, 35, 3, 34, 2, 33, 1, 32, 0);
    const __m512i hi = _mm512_set_epi16(63, 31, 62, 30, 61, 29, 60, 28, 59, 27, 58, 26, 57, 25, 56, 24, 55, 23,
                                        54, 22, 53, 21, 52, 20, 51, 19, 50, 18, 49, 17, 48, 16);
    for (int r = 0; r < K; r += 2) {
        const bf16 *a = M + (size_t)r * N, *b = a + N;
        for (int t = 0; t < N; t += 32) {
            __m512i va = _mm512_loadu_si512(a + t), vb = _mm512_loadu_si512(b + t);
            _mm512_storeu_si512(V + vnni_at(K, r / 2, t / 16), _mm512_permutex2var_epi16(va, lo, vb));
            _mm512_storeu_si512(V + vnni_at(K, r / 2, t / 16 + 1), _mm512_permutex2var_epi16(va, hi, vb));
        }
    }
}

/* The block's rows X (rb, K0) as the two operands that reduce over rows: XT = X^T (K0, rb)
 * row-major and XV = blocked vnni of X^T, whose vnni rows are X read as 32-bit pairs,
 * transposed. rb a multiple of 16, K0 of 32. */
static void transpose_rows(const bf16 *X, int rb, int K0, bf16 *XT, bf16 *XV) {
    const int k2 = K0 / 2;
    const __m512i idx = _mm512_mullo_epi32(_mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0),
                                           _mm512_set1_epi32(k2));
    for (int r = 0; r < rb; r += 16) {
        const int *base = (const int *)(X + (size_t)r * K0);
        for (int c = 0; c < k2; c++) {
            __m512i v = _mm512_i32gather_epi32(idx, base + c, 4); /* X32[r .. r + 15][c] */
            _mm512_storeu_si512(XV + vnni_at(K0, c, r / 16), v);
            _mm256_storeu_si256((__m256i *)(XT + (size_t)(2 * c) * rb + r), _mm512_cvtepi32_epi16(v));
            _mm256_storeu_si256((__m256i *)(XT + (size_t)(2 * c + 1) * rb + r),
                                _mm512_cvtepi32_epi16(_mm512_srli_epi32(v, 16)));
        }
    }
}

/* H = relu(P + bias) as bf16, P (rows, n) fp32 row-major; bias may be NULL. */
static void relu_rows(const float *P, const float *bias, int rows, int n, bf16 *H) {
    const __m512 zero = _mm512_setzero_ps();
    for (int r = 0; r < rows; r++) {
        const float *p = P + (size_t)r * n;
        bf16 *h = H + (size_t)r * n;
        for (int j = 0; j < n; j += 32) {
            __m512 a = _mm512_loadu_ps(p + j), b = _mm512_loadu_ps(p + j + 16);
            if (bias) {
                a = _mm512_add_ps(a, _mm512_loadu_ps(bias + j));
                b = _mm512_add_ps(b, _mm512_loadu_ps(bias + j + 16));
            }
            _mm512_storeu_si512(h + j, to_bf16x2(_mm512_max_ps(a, zero), _mm512_max_ps(b, zero)));
        }
    }
}

/* Transposed layer output: HT = relu(PT + bias[row]) as bf16, PT (n, cols) fp32. */
static void relu_cols(const float *PT, const float *bias, int n, int cols, bf16 *HT) {
    const __m512 zero = _mm512_setzero_ps();
    for (int j = 0; j < n; j++) {
        const __m512 bj = _mm512_set1_ps(bias ? bias[j] : 0.0f);
        const float *p = PT + (size_t)j * cols;
        bf16 *h = HT + (size_t)j * cols;
        for (int r = 0; r < cols; r += 32) {
            __m512 a = _mm512_max_ps(_mm512_add_ps(_mm512_loadu_ps(p + r), bj), zero);
            __m512 b = _mm512_max_ps(_mm512_add_ps(_mm512_loadu_ps(p + r + 16), bj), zero);
            _mm512_storeu_si512(h + r, to_bf16x2(a, b));
        }
    }
}

/* q[r] = b_out + relu(P[r] + bias) . w_out, in fp32. */
static void output_rows(const float *P, const float *bias, const float *w_out, float b_out, int rows, int n,
                        float *q) {
    const __m512 zero = _mm512_setzero_ps();
    for (int r = 0; r < rows; r++) {
        const float *p = P + (size_t)r * n;
        __m512 acc = zero;
        for (int j = 0; j < n; j += 16) {
            __m512 a = _mm512_loadu_ps(p + j);
            if (bias) a = _mm512_add_ps(a, _mm512_loadu_ps(bias + j));
            acc = _mm512_fmadd_ps(_mm512_max_ps(a, zero), _mm512_loadu_ps(w_out + j), acc);
        }
        q[r] = b_out + _mm512_reduce_add_ps(acc);
    }
}

/* Output layer, backward: G[r] = g_q[r] w_out * [P[r] + bias > 0], into G (bf16) and/or Gf
 * (fp32; may be P itself), with dw_out += g_q[r] relu(P[r] + bias) and db += G[r] in fp32.
 * bias, db, G and Gf may be NULL. Columns outer, so the sums stay in registers. */
static void output_rows_backward(float *P, const float *bias, const float *w_out, const float *gq, int rows,
                                 int n, bf16 *G, float *Gf, float *dw_out, float *db) {
    const __m512 zero = _mm512_setzero_ps();
    for (int j = 0; j < n; j += 16) {
        const __m512 w = _mm512_loadu_ps(w_out + j), b = bias ? _mm512_loadu_ps(bias + j) : zero;
        __m512 dw = zero, dbs = zero;
        for (int r = 0; r < rows; r++) {
            const __m512 g = _mm512_set1_ps(gq[r]);
            __m512 a = _mm512_add_ps(_mm512_loadu_ps(P + (size_t)r * n + j), b);
            __m512 v = _mm512_maskz_mul_ps(_mm512_cmp_ps_mask(a, zero, _CMP_GT_OQ), g, w);
            dw = _mm512_fmadd_ps(g, _mm512_max_ps(a, zero), dw);
            dbs = _mm512_add_ps(dbs, v);
            if (G) _mm256_storeu_si256((__m256i *)(G + (size_t)r * n + j), to_bf16(v));
            if (Gf) _mm512_storeu_ps(Gf + (size_t)r * n + j, v);
        }
        _mm512_storeu_ps(dw_out + j, _mm512_add_ps(_mm512_loadu_ps(dw_out + j), dw));
        if (db) _mm512_storeu_ps(db + j, _mm512_add_ps(_mm512_loadu_ps(db + j), dbs));
    }
}

/* Hidden layer, backward: G[r] = P[r] * [H[r] > 0] (bf16, row-major), db += G[r] in fp32 (db may
 * be NULL); without G, P itself is masked in place. P = G_next W^T (rows, n) fp32, H the
 * layer's bf16 output. */
static void hidden_rows_backward(float *P, const bf16 *H, int rows, int n, bf16 *G, float *db) {
    const __m512i zero = _mm512_setzero_si512();
    for (int r = 0; r < rows; r++) {
        float *p = P + (size_t)r * n;
        const bf16 *h = H + (size_t)r * n;
        for (int j = 0; j < n; j += 32) {
            /* bf16 relu outputs are >= 0: nonzero bits mean positive */
            __mmask32 on = _mm512_cmpneq_epi16_mask(_mm512_loadu_si512(h + j), zero);
            __m512 a = _mm512_maskz_mov_ps((__mmask16)on, _mm512_loadu_ps(p + j));
            __m512 b = _mm512_maskz_mov_ps((__mmask16)(on >> 16), _mm512_loadu_ps(p + j + 16));
            if (db) {
                _mm512_storeu_ps(db + j, _mm512_add_ps(_mm512_loadu_ps(db + j), a));
                _mm512_storeu_ps(db + j + 16, _mm512_add_ps(_mm512_loadu_ps(db + j + 16), b));
            }
            if (G) {
                _mm512_storeu_si512(G + (size_t)r * n + j, to_bf16x2(a, b));
            } else {
                _mm512_storeu_ps(p + j, a);
                _mm512_storeu_ps(p + j + 16, b);
            }
        }
    }
}

/* One call: the rows, the fp32 master parameters, and where results go. Row r scores action r
 * against state r / n. Layer 0 comes in two parts: S = x W_state + b0 per state, computed by the
 * caller (it is B rows, not R), and the action part a W_action, done here in fp32. Every
 * pointer to per-member data is stacked over the E members. */
typedef struct {
    int R, n, B, da, H, L, E, threads;
    const float *S;                   /* (E, B, H) */
    const float *acts;                /* (R, da) */
    const float *w_action;            /* (E, da, H) */
    const float *const *w, *const *b; /* L - 1 of each: (E, H, H), (E, 1, H) */
    const float *w_out, *b_out;       /* (E, H, 1), (E, 1, 1) */
    bf16 *packed;                     /* E * higoc_critic_packed_size(): forward fills, backward reads */
    float *q;                         /* (E, R), forward */
    const float *gq;                  /* (E, R), backward */
    float *dS, *dw_action;            /* (E, B, H), (E, da, H): backward */
    float *const *dw, *const *db;
    float *dw_out;
} critic_call;

/* bf16 elements of one member's packed weights: per hidden layer after the first,
 * W | vnni(W) | W^T | vnni(W^T), each (H, H). */
long higoc_critic_packed_size(int H, int L) { return 4L * (L - 1) * H * H; }

static void to_bf16_rows(const float *src, size_t count, bf16 *dst) {
    for (size_t i = 0; i < count; i += 32) /* count: a multiple of H, so of 32 */
        _mm512_storeu_si512(dst + i, to_bf16x2(_mm512_loadu_ps(src + i), _mm512_loadu_ps(src + i + 16)));
}

static void pack_member(const critic_call *c, int m, bf16 *out) {
    const size_t HH = (size_t)c->H * c->H;
    for (int i = 0; i < c->L - 1; i++) {
        bf16 *wi = out + 4 * HH * i;
        to_bf16_rows(c->w[i] + (size_t)m * HH, HH, wi);
        rows_to_vnni(wi, c->H, c->H, wi + HH);
        transpose_rows(wi, c->H, c->H, wi + 2 * HH, wi + 3 * HH);
    }
}

#define MAX_DA 16 /* the most action dimensions taken (MAX_ACTION_DIM of amx.py) */

/* Layer 0, rows r0 .. r0 + rows - 1 (zero rows past the last, up to rb): S[r / n] + a_r W_action
 * in fp32, into P as it is (when layer 0 is the last) or into H as relu'd bf16. (Rows outer: the
 * stores run in order; columns outer, with W_action in registers, measured no faster.) */
static void layer0_rows(const critic_call *c, int m, int r0, int rows, int rb, float *restrict P,
                        bf16 *restrict Hout) {
    const int H = c->H, da = c->da;
    const float *S = c->S + (size_t)m * c->B * H, *wa = c->w_action + (size_t)m * da * H;
    const __m512 zero = _mm512_setzero_ps();
    for (int r = 0; r < rb; r++) {
        if (r >= rows) {
            if (P) memset(P + (size_t)r * H, 0, (size_t)H * 4);
            if (Hout) memset(Hout + (size_t)r * H, 0, (size_t)H * 2);
            continue;
        }
        const float *s = S + (size_t)((r0 + r) / c->n) * H, *a = c->acts + (size_t)(r0 + r) * da;
        for (int j = 0; j < H; j += 16) {
            __m512 v = _mm512_loadu_ps(s + j);
            for (int d = 0; d < da; d++) v = _mm512_fmadd_ps(_mm512_set1_ps(a[d]), _mm512_loadu_ps(wa + (size_t)d * H + j), v);
            if (P) _mm512_storeu_ps(P + (size_t)r * H + j, v);
            if (Hout) _mm256_storeu_si256((__m256i *)(Hout + (size_t)r * H + j), to_bf16(_mm512_max_ps(v, zero)));
        }
    }
}

/* The same, transposed and relu'd: HT[j][r] (H, rb) bf16, from ST = S^T (H, B) of the member and
 * the block's actions transposed, aT (da, rb). Sixteen consecutive rows see at most sixteen
 * consecutive states, so each lane's S value is a permute of one load. */
static void layer0_cols(const critic_call *c, int m, int r0, int rows, int rb, const float *ST, const float *aT,
                        bf16 *restrict HT) {
    const int H = c->H, da = c->da, B = c->B;
    const float *wa = c->w_action + (size_t)m * da * H;
    const __m512 zero = _mm512_setzero_ps();
    for (int r = 0; r < rb; r += 16) {
        int st[16];
        for (int t = 0; t < 16; t++) {
            int row = r0 + r + t < r0 + rows ? r0 + r + t : r0 + rows - 1; /* padding: any real row */
            st[t] = row / c->n;
        }
        const int base = st[0];
        const __m512i idx = _mm512_sub_epi32(_mm512_loadu_si512(st), _mm512_set1_epi32(base));
        const __mmask16 in = (__mmask16)(B - base >= 16 ? 0xFFFF : (1u << (B - base)) - 1);
        __m512 a[MAX_DA];
        for (int d = 0; d < da; d++) a[d] = _mm512_loadu_ps(aT + (size_t)d * rb + r);
        for (int j = 0; j < H; j++) {
            __m512 v = _mm512_permutexvar_ps(idx, _mm512_maskz_loadu_ps(in, ST + (size_t)j * B + base));
            for (int d = 0; d < da; d++) v = _mm512_fmadd_ps(a[d], _mm512_set1_ps(wa[(size_t)d * H + j]), v);
            _mm256_storeu_si256((__m256i *)(HT + (size_t)j * rb + r), to_bf16(_mm512_max_ps(v, zero)));
        }
    }
}

/* Layer 0, backward, from G0 (rows, H) fp32: dS[r / n] += G0[r], dW_action += a_r^T G0[r]. */
static void layer0_backward(const critic_call *c, int m, int r0, int rows, const float *G0) {
    const int H = c->H, da = c->da;
    float *dS = c->dS + (size_t)m * c->B * H, *dwa = c->dw_action + (size_t)m * da * H;
    for (int r = 0; r < rows; r++) {
        const float *g = G0 + (size_t)r * H, *a = c->acts + (size_t)(r0 + r) * da;
        float *ds = dS + (size_t)((r0 + r) / c->n) * H;
        for (int j = 0; j < H; j += 16) {
            __m512 v = _mm512_loadu_ps(g + j);
            _mm512_storeu_ps(ds + j, _mm512_add_ps(_mm512_loadu_ps(ds + j), v));
            for (int d = 0; d < da; d++) {
                float *w = dwa + (size_t)d * H + j;
                _mm512_storeu_ps(w, _mm512_fmadd_ps(_mm512_set1_ps(a[d]), v, _mm512_loadu_ps(w)));
            }
        }
    }
}

/* 0, or -2 when its scratch memory could not be had (nothing written then). */
static int run_member(const critic_call *c, int m, int backward) {
    const int R = c->R, H = c->H, L = c->L, B = c->B, da = c->da;
    const size_t HH = (size_t)H * H, HB = (size_t)H * RB;
    const int nh = L > 1 ? L - 1 : 1;
    const bf16 *pk = c->packed + (size_t)higoc_critic_packed_size(H, L) * m;
#define WV(i) (pk + 4 * HH * (i) + HH)      /* vnni of hidden layer i + 1 */
#define WT(i) (pk + 4 * HH * (i) + 2 * HH)  /* its transpose */
#define WTV(i) (pk + 4 * HH * (i) + 3 * HH) /* vnni of its transpose */
#define BIAS(i) (c->b[i] + (size_t)m * H)   /* bias of hidden layer i + 1 */
    /* P (RB, H) | PT (H, RB) fp32; Hrow, HT, VT (vnni of H^T) for L - 1 layers, G, Gv (RB, H)
     * bf16; q, gq and aT of a block, S^T (H, B) fp32 */
    float *P = aligned_alloc(64, HB * 4), *PT = L > 2 && backward ? aligned_alloc(64, HB * 4) : NULL;
    float *qb = aligned_alloc(64, (size_t)RB * 4 * (2 + da)), *gb = qb + RB, *aT = gb + RB;
    float *ST = backward && L > 1 ? aligned_alloc(64, ((size_t)H * B * 4 + 63) / 64 * 64) : NULL;
    bf16 *buf = aligned_alloc(64, HB * 2 * (3 * nh + 2));
    if (!P || (L > 2 && backward && !PT) || !qb || (backward && L > 1 && !ST) || !buf) {
        free(P);
        free(PT);
        free(qb);
        free(ST);
        free(buf);
        return -2;
    }
    bf16 *Hrow = buf, *HT = buf + HB * nh, *VT = buf + 2 * HB * nh, *G = buf + 3 * HB * nh, *Gv = G + HB;
    float *dwo = backward ? c->dw_out + (size_t)m * H : NULL;
    float *db_last = backward && L > 1 ? c->db[L - 2] + (size_t)m * H : NULL;
    tiles_on();
    if (backward) {
        memset(c->dS + (size_t)m * B * H, 0, (size_t)B * H * 4);
        memset(c->dw_action + (size_t)m * da * H, 0, (size_t)da * H * 4);
        for (int i = 0; i < L - 1; i++) {
            memset(c->dw[i] + (size_t)m * HH, 0, HH * 4);
            memset(c->db[i] + (size_t)m * H, 0, (size_t)H * 4);
        }
        memset(dwo, 0, (size_t)H * 4);
        if (ST) {
            const float *S = c->S + (size_t)m * B * H;
            for (int st = 0; st < B; st++)
                for (int j = 0; j < H; j++) ST[(size_t)j * B + st] = S[(size_t)st * H + j];
        }
    }
    for (int r0 = 0; r0 < R; r0 += RB) {
        const int rows = R - r0 < RB ? R - r0 : RB, rb = (rows + 31) / 32 * 32;
        /* forward, rows */
        layer0_rows(c, m, r0, rows, rb, L > 1 ? NULL : P, L > 1 ? Hrow : NULL); /* H_0, or P_0 if last */
        for (int i = 1; i < L; i++) { /* hidden layer i: P = H_{i-1} W_i, then H_i unless it is the last */
            gemm(rb, H, H, Hrow + HB * (i - 1), H, WV(i - 1), P, H, 0);
            if (i < L - 1) relu_rows(P, BIAS(i - 1), rb, H, Hrow + HB * i);
        }
        const float *bias = L > 1 ? BIAS(L - 2) : NULL; /* the last layer's, P holding its pre-bias sum */
        if (backward) {
            memset(gb, 0, RB * 4);
            memcpy(gb, c->gq + (size_t)m * R + r0, (size_t)rows * 4);
            output_rows_backward(P, bias, c->w_out + (size_t)m * H, gb, rb, H, L > 1 ? G : NULL, L > 1 ? NULL : P,
                                 dwo, db_last);
        } else {
            output_rows(P, bias, c->w_out + (size_t)m * H, c->b_out[m], rows, H, qb);
            memcpy(c->q + (size_t)m * R + r0, qb, (size_t)rows * 4);
        }
        if (!backward) continue;
        /* forward, transposed: H_i^T for i < L - 1, the row-reducing operands of dW_{i+1} */
        if (L > 1) {
            for (int d = 0; d < da; d++)
                for (int r = 0; r < rb; r++) aT[(size_t)d * rb + r] = r < rows ? c->acts[(size_t)(r0 + r) * da + d] : 0.0f;
        }
        for (int i = 0; i < L - 1; i++) {
            if (i == 0) {
                layer0_cols(c, m, r0, rows, rb, ST, aT, HT);
            } else {
                gemm(H, rb, H, WT(i - 1), H, VT + HB * (i - 1), PT, rb, 0);
                relu_cols(PT, BIAS(i - 1), H, rb, HT + HB * i);
            }
            if (i + 1 < L - 1) rows_to_vnni(HT + HB * i, H, rb, VT + HB * i);
        }
        /* backward: G holds G_i row-major, Gv its vnni over rows; G_0 ends in P, fp32 */
        for (int i = L - 1; i >= 1; i--) {
            rows_to_vnni(G, rb, H, Gv);
            gemm(H, H, rb, HT + HB * (i - 1), rb, Gv, c->dw[i - 1] + (size_t)m * HH, H, 1);
            gemm(rb, H, H, G, H, WTV(i - 1), P, H, 0);
            hidden_rows_backward(P, Hrow + HB * (i - 1), rb, H, i >= 2 ? G : NULL,
                                 i >= 2 ? c->db[i - 2] + (size_t)m * H : NULL);
        }
        layer0_backward(c, m, r0, rows, P);
    }
    _tile_release();
#undef WV
#undef WT
#undef WTV
#undef BIAS
    free(P);
    free(PT);
    free(qb);
    free(ST);
    free(buf);
    return 0;
}

static int valid(const critic_call *c) {
    return c->H % 32 == 0 && c->H > 0 && c->L >= 1 && c->E >= 1 && c->n >= 1 && c->R >= 1 && c->R == c->B * c->n &&
           c->da >= 0 && c->da <= MAX_DA;
}

/* Each member on its own thread of min(threads, E); 0, -1 for a call it does not take, -2 out
 * of memory. OpenMP here is torch's own libgomp (same
 * soname, loaded first), so they run on torch's intra-op pool instead of competing with it. */
int higoc_critic_forward(const critic_call *c) {
    if (!valid(c)) return -1;
    const int T = c->threads < 1 ? 1 : (c->threads > c->E ? c->E : c->threads);
    const long size = higoc_critic_packed_size(c->H, c->L);
    int rc = 0;
#pragma omp parallel for num_threads(T) schedule(static) reduction(min : rc)
    for (int m = 0; m < c->E; m++) {
        pack_member(c, m, c->packed + size * m);
        const int r = run_member(c, m, 0);
        if (r < rc) rc = r;
    }
    return rc;
}

/* Needs the forward's c->packed, for the same parameters. */
int higoc_critic_backward(const critic_call *c) {
    if (!valid(c)) return -1;
    const int T = c->threads < 1 ? 1 : (c->threads > c->E ? c->E : c->threads);
    int rc = 0;
#pragma omp parallel for num_threads(T) schedule(static) reduction(min : rc)
    for (int m = 0; m < c->E; m++) {
        const int r = run_member(c, m, 1);
        if (r < rc) rc = r;
    }
    return rc;
}

/* ---- A plain Linear/ReLU stack, forward only, for the planner's sequential decoder steps ----
 *
 * At the planner's 256 rows a oneDNN call costs about 18 us before any arithmetic and a decoder
 * step is three of them; here a step is one call, the rows in one block kept in L1/L2. */

static int up32(int n) { return (n + 31) / 32 * 32; }

/* Blocked vnni of W^T for a Linear weight W (out, in), fp32 row-major, zero-padded to
 * (up32(in), up32(out)): dst holds up32(in) * up32(out) bf16. 0, or -2 out of memory. */
int higoc_pack_linear(const float *w, int out, int in, bf16 *dst) {
    const int K = up32(in), N = up32(out);
    bf16 *t = aligned_alloc(64, (size_t)K * N * 2);
    if (!t) return -2;
    memset(t, 0, (size_t)K * N * 2);
    for (int k = 0; k < in; k++)
        for (int n = 0; n < out; n++)
            t[(size_t)k * N + n] = (bf16)_mm_extract_epi16((__m128i)_mm_cvtneps_pbh(_mm_set_ss(w[(size_t)n * in + k])), 0);
    rows_to_vnni(t, K, N, dst);
    free(t);
    return 0;
}

typedef struct {
    int rows, L;
    const bf16 *x;        /* (rows, dims[0]), row stride x_stride elements */
    int x_stride;
    const int *dims;      /* L + 1 widths: input, hidden ..., output */
    const bf16 *const *w; /* per layer, from higoc_pack_linear */
    const float *const *b; /* per layer, up32(dims[i + 1]) fp32, zero past dims[i + 1] */
    const int *relu;      /* per layer; every layer but the last must have it */
    float *out;           /* (rows, dims[L]) fp32, row stride out_stride */
    int out_stride;
} mlp_call;

/* out = the stack's output, fp32, on the calling thread. 0, -1 for a call it does not take,
 * -2 out of memory. */
int higoc_mlp_forward(const mlp_call *c) {
    if (c->rows < 1 || c->L < 1) return -1;
    int wmax = 0;
    for (int i = 0; i <= c->L; i++) {
        if (c->dims[i] < 1) return -1;
        if (i < c->L - 1 && !c->relu[i]) return -1;
        wmax = up32(c->dims[i]) > wmax ? up32(c->dims[i]) : wmax;
    }
    const size_t cells = (size_t)RB * wmax;
    bf16 *A = aligned_alloc(64, cells * 2 * 2);
    float *P = aligned_alloc(64, cells * 4);
    if (!A || !P) {
        free(A);
        free(P);
        return -2;
    }
    bf16 *A2 = A + cells;
    const __m512 zero = _mm512_setzero_ps();
    tiles_on();
    for (int r0 = 0; r0 < c->rows; r0 += RB) {
        const int rows = c->rows - r0 < RB ? c->rows - r0 : RB, rb = up32(rows);
        const int K0 = up32(c->dims[0]);
        memset(A, 0, (size_t)rb * K0 * 2);
        for (int r = 0; r < rows; r++)
            memcpy(A + (size_t)r * K0, c->x + (size_t)(r0 + r) * c->x_stride, (size_t)c->dims[0] * 2);
        bf16 *in = A, *next = A2;
        for (int i = 0; i < c->L; i++) {
            const int K = up32(c->dims[i]), N = up32(c->dims[i + 1]);
            gemm(rb, N, K, in, K, c->w[i], P, N, 0);
            if (i < c->L - 1) {
                relu_rows(P, c->b[i], rb, N, next);
                bf16 *t = in;
                in = next;
                next = t;
                continue;
            }
            const int n = c->dims[i + 1];
            for (int r = 0; r < rows; r++) {
                float *o = c->out + (size_t)(r0 + r) * c->out_stride;
                const float *p = P + (size_t)r * N;
                for (int j = 0; j < n; j += 16) {
                    const __mmask16 k = (__mmask16)(n - j >= 16 ? 0xFFFF : (1u << (n - j)) - 1);
                    __m512 v = _mm512_add_ps(_mm512_loadu_ps(p + j), _mm512_loadu_ps(c->b[i] + j));
                    if (c->relu[i]) v = _mm512_max_ps(v, zero);
                    _mm512_mask_storeu_ps(o + j, k, v);
                }
            }
        }
    }
    _tile_release();
    free(A);
    free(P);
    return 0;
}
