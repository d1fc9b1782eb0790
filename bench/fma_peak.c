/* The core's fp32 FMA peak: independent FMA chains on registers only (no memory), one thread.
 * Built and timed by bench/fma_peak.py; returns the FLOPs done. */
#include <immintrin.h>

#ifdef HIGOC_AVX512
#define VL 16
typedef __m512 vf;
#define vset1 _mm512_set1_ps
#define vfma _mm512_fmadd_ps
#define vadd _mm512_add_ps
#define vcvt(v) _mm512_reduce_add_ps(v)
#else
#define VL 8
typedef __m256 vf;
#define vset1 _mm256_set1_ps
#define vfma _mm256_fmadd_ps
#define vadd _mm256_add_ps
static float vcvt(vf v) {
    float t[VL];
    _mm256_storeu_ps(t, v);
    float s = 0;
    for (int i = 0; i < VL; i++) s += t[i];
    return s;
}
#endif

#define CHAINS 12 /* more than latency (4 cycles) x pipes (2): every FMA issue slot can be filled */

double higoc_fma_loop(long iterations, float *sink) {
    vf acc[CHAINS];
    for (int i = 0; i < CHAINS; i++) acc[i] = vset1(1.0f + 1e-3f * i);
    const vf m = vset1(0.999999f), a = vset1(1e-7f);
    for (long it = 0; it < iterations; it++) {
#pragma GCC unroll 12
        for (int i = 0; i < CHAINS; i++) acc[i] = vfma(acc[i], m, a);
    }
    vf s = acc[0];
    for (int i = 1; i < CHAINS; i++) s = vadd(s, acc[i]);
    *sink = vcvt(s);
    return 2.0 * VL * CHAINS * (double)iterations;
}
