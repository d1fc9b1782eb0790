/* The fp32 vector layer and register tile that higoc/kernels/critic_fp32.c and
 * higoc/kernels/planner_fp32.c share: AVX2+FMA vectors of VL = 8 floats, or AVX-512F at
 * twice the width where the file is built with -DHIGOC_AVX512, and one MR x NR tile (MR = 6
 * rows, NR = 2 vectors: BLIS's 6 x 16 for Haswell-class cores) with its epilogues. Included
 * by both sources (higoc/kernels/native.py hashes it into each build's name).
 */
#ifndef HIGOC_VEC_FP32_H
#define HIGOC_VEC_FP32_H

#include <immintrin.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#ifdef HIGOC_AVX512
#define VL 16
typedef __m512 vf;
#define vload _mm512_loadu_ps
#define vstore _mm512_storeu_ps
#define vset1 _mm512_set1_ps
#define vzero _mm512_setzero_ps
#define vfma _mm512_fmadd_ps
#define vadd _mm512_add_ps
#define vmul _mm512_mul_ps
#define vmax _mm512_max_ps
static inline vf vkeep_pos(vf g, vf h) {
    return _mm512_maskz_mov_ps(_mm512_cmp_ps_mask(h, _mm512_setzero_ps(), _CMP_GT_OQ), g);
}
static inline float vsum(vf v) { return _mm512_reduce_add_ps(v); }
#else
#define VL 8
typedef __m256 vf;
#define vload _mm256_loadu_ps
#define vstore _mm256_storeu_ps
#define vset1 _mm256_set1_ps
#define vzero _mm256_setzero_ps
#define vfma _mm256_fmadd_ps
#define vadd _mm256_add_ps
#define vmul _mm256_mul_ps
#define vmax _mm256_max_ps
static inline vf vkeep_pos(vf g, vf h) { return _mm256_and_ps(g, _mm256_cmp_ps(h, _mm256_setzero_ps(), _CMP_GT_OQ)); }
static inline float vsum(vf v) {
    __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    s = _mm_add_ss(s, _mm_movehdup_ps(s));
    return _mm_cvtss_f32(s);
}
#endif

#define NR (2 * VL)
#define MR 6
/* relu that keeps a NaN (max returns its second operand when either is NaN), so a diverged
 * critic still fails the trainer's finiteness check as the reference's torch.relu does */
#define vrelu(x) vmax(vzero(), (x))

enum { EP_BIAS, EP_BIAS_RELU, EP_MASK, EP_ACCUMULATE };

/* One MR x NR tile of C from A (element (i, k) at A[i * ars + k * aks]) times B (element
 * (k, c) at B[k * bks + c]) over k < K, and the epilogue ep as it is stored:
 *   EP_BIAS        C = AB + bias
 *   EP_BIAS_RELU   C = relu(AB + bias)
 *   EP_MASK        C = AB * [M > 0]  (M with C's row stride)
 *   EP_ACCUMULATE  C += AB
 * Always inlined with constant mr, ep and strides, so the accumulators live in registers. */
static inline __attribute__((always_inline)) void tile(const int mr, const int ep, int K, const float *A, long ars,
                                                       long aks, const float *B, long bks, float *C, long ldc,
                                                       const float *bias, const float *M) {
    vf c0[MR], c1[MR];
    for (int i = 0; i < mr; i++) {
        if (ep == EP_ACCUMULATE) {
            c0[i] = vload(C + i * ldc);
            c1[i] = vload(C + i * ldc + VL);
        } else {
            c0[i] = vzero();
            c1[i] = vzero();
        }
    }
    for (int k = 0; k < K; k++) {
        const vf b0 = vload(B + k * bks), b1 = vload(B + k * bks + VL);
        const float *a = A + k * aks;
        for (int i = 0; i < mr; i++) {
            const vf ai = vset1(a[i * ars]);
            c0[i] = vfma(ai, b0, c0[i]);
            c1[i] = vfma(ai, b1, c1[i]);
        }
    }
    for (int i = 0; i < mr; i++) {
        vf u = c0[i], v = c1[i];
        if (ep == EP_BIAS || ep == EP_BIAS_RELU) {
            u = vadd(u, vload(bias));
            v = vadd(v, vload(bias + VL));
            if (ep == EP_BIAS_RELU) {
                u = vrelu(u);
                v = vrelu(v);
            }
        } else if (ep == EP_MASK) {
            u = vkeep_pos(u, vload(M + i * ldc));
            v = vkeep_pos(v, vload(M + i * ldc + VL));
        }
        vstore(C + i * ldc, u);
        vstore(C + i * ldc + VL, v);
    }
}

#define TILE_CASES(EP, ...)                 \
    switch (mr) {                           \
    case 6: tile(6, EP, __VA_ARGS__); break; \
    case 5: tile(5, EP, __VA_ARGS__); break; \
    case 4: tile(4, EP, __VA_ARGS__); break; \
    case 3: tile(3, EP, __VA_ARGS__); break; \
    case 2: tile(2, EP, __VA_ARGS__); break; \
    default: tile(1, EP, __VA_ARGS__); break; \
    }

/* 64-byte aligned floats (at least one cache line) */
static inline float *alloc_floats(long count) {
    long bytes = ((count * (long)sizeof(float) + 63) / 64) * 64;
    return (float *)aligned_alloc(64, bytes > 0 ? bytes : 64);
}

#endif
