// Packed neighbour rows for the float32, 3-D pair loops of native_pairs.cc (native_packed.h), and
// the 16-lane vector layer they are written in, for AVX-512 (one __m512) and AVX2 (two __m256).
//
// Why packed rows: the portable loops of native_pairs.cc vectorise over the particles i of one
// neighbour slot and read each neighbour value with a gather. Their single-thread times on the
// paper's sphere grow with the number of values read per pair, about 0.3-0.4 ns per value per
// pair (deformation gradient 3 values, force 9, hourglass 15: 1.5, 3.5 and 7.6 ms on the Xeon),
// so the gathers, not the arithmetic, set their cost. Here the values a loop reads of particle j
// are packed once per call into one 64-byte row (one cache line), 16 neighbour rows are read with
// plain loads and turned into 16 component vectors by an in-register transpose, and the
// particle's own values come from a packed column copy (one contiguous load each). Figures:
// benchmarks/pair_loops.py (results/pair_loops*.json).
//
// Why one 16-lane layer for both ISAs: the loops are written once (native_packed.h) on the type
// V (16 floats) and Mask (16 lanes) below. On AVX-512 each operation is the one AVX-512
// instruction it names; on AVX2 it is the same operation on two 8-lane halves, so the two paths
// compute the same formulas in the same order. They differ only in the reciprocal square root
// estimate refined by spline16's Newton step (14 bits on AVX-512, 12 on AVX2), i.e. in the last
// bits of the recomputed pair weights. Hand-written intrinsics rather than a portable SIMD
// library: the loops need few operations (arithmetic, compares, masks, one transpose), the
// transpose and the masked loads are where the ISAs differ and want their own code, and the
// build needs no dependency beyond the compiler.
//
// How the variant is chosen: this header's second part and native_packed.h are compiled once per
// ISA inside a `#pragma GCC target` region of native_pairs.cc (namespaces jsph::simd::avx512 and
// jsph::simd::avx2), the rest of the library for the compiler's baseline target, and
// jsph::simd::isa() picks the variant at run time from the CPU's features
// (__builtin_cpu_supports, which also checks that the OS saves the vector registers), or a lower
// one if $JSPH_SIMD asks for it. float64, 2-D and CPUs without AVX2+FMA run the portable loops.
//
// Part 1 (once): ISA-independent declarations. Part 2 (each time JSPH_SIMD_NS is defined): the
// vector layer for the ISA JSPH_SIMD_ISA_AVX512 or JSPH_SIMD_ISA_AVX2 names.
#ifndef JSPH_NATIVE_SIMD_H_
#define JSPH_NATIVE_SIMD_H_

#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define JSPH_SIMD_X86 1
#include <immintrin.h>
#else
#define JSPH_SIMD_X86 0
#endif

// The target regions. GCC applies `#pragma GCC target` to every function defined inside,
// lambdas and templates included; clang takes the attribute through `pragma clang attribute`.
#if defined(__clang__)
#define JSPH_SIMD_PRAGMA(x) _Pragma(#x)
#define JSPH_SIMD_BEGIN(isa) \
  JSPH_SIMD_PRAGMA(clang attribute push(__attribute__((target(isa))), apply_to = function))
#define JSPH_SIMD_END _Pragma("clang attribute pop")
#else
#define JSPH_SIMD_PRAGMA(x) _Pragma(#x)
#define JSPH_SIMD_BEGIN(isa) _Pragma("GCC push_options") JSPH_SIMD_PRAGMA(GCC target(isa))
#define JSPH_SIMD_END _Pragma("GCC pop_options")
#endif
// The x86-64-v4 and x86-64-v3 feature sets (only AVX-512F, resp. AVX2 and FMA, are used by
// the intrinsics; the rest is what the CPUs that have them have, for the compiler's scalar code).
#define JSPH_SIMD_TARGET_AVX512 "avx512f,avx512cd,avx512bw,avx512dq,avx512vl,avx2,fma,bmi,bmi2,lzcnt,popcnt,f16c,movbe"
#define JSPH_SIMD_TARGET_AVX2 "avx2,fma,bmi,bmi2,lzcnt,popcnt,f16c,movbe"

namespace jsph::simd {

constexpr int W = 16;   // floats per packed row = lanes per vector

// The pair-loop variants, in the order of preference; the numbers are what jsph_simd_isa()
// returns to jsph/native/library.py (simd_path).
enum class Isa : int { kPortable = 0, kAvx2 = 1, kAvx512 = 2 };

// The best variant this CPU runs.
inline Isa supported() {
#if JSPH_SIMD_X86
  __builtin_cpu_init();
  if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512dq") &&
      __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512vl") &&
      __builtin_cpu_supports("avx512cd") && __builtin_cpu_supports("avx2") &&
      __builtin_cpu_supports("fma"))
    return Isa::kAvx512;
  if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) return Isa::kAvx2;
#endif
  return Isa::kPortable;
}

// The variant the loops run: supported(), or a lower one named by $JSPH_SIMD ("portable",
// "avx2", "avx512"; jsph/native/library.py refuses other values and higher ones before the first call).
// Read once per process.
inline Isa isa() {
  static const Isa chosen = [] {
    const Isa best = supported();
    const char* env = std::getenv("JSPH_SIMD");
    Isa want = best;
    if (env && std::strcmp(env, "portable") == 0) want = Isa::kPortable;
    if (env && std::strcmp(env, "avx2") == 0) want = Isa::kAvx2;
    if (env && std::strcmp(env, "avx512") == 0) want = Isa::kAvx512;
    return int(want) < int(best) ? want : best;
  }();
  return chosen;
}

// The packed copy of one call: rows (n, 16) and columns (16, stride), stride = n rounded up to
// 16 plus 16, so a 16-lane load at any i < n stays inside (the tail is zero). It lives in the
// calling thread's buffer number `slot` (a call that packs several row sets, e.g. a tangent
// kernel's primal and tangent rows, uses slots 0 to 4: the force's reference tangent packs its
// primal rows and four directions' tables), grown and never shrunk (no allocation per step);
// the call packs it, then its blocks (on any pool thread) read it, and the call returns only
// after they finish.
struct Packed {
  float* rows;
  float* cols;
  int64_t stride;
};

inline bool packed(int64_t n, bool with_cols, Packed& p, int slot = 0) {
  struct Buf {
    float* ptr = nullptr;
    int64_t cap = 0;
    ~Buf() { std::free(ptr); }
  };
  thread_local Buf bufs[5];
  Buf& buf = bufs[slot];
  p.stride = (n + W - 1) / W * W + W;
  const int64_t need = n * W + (with_cols ? W * p.stride : 0);
  if (buf.cap < need) {
    std::free(buf.ptr);
    buf.ptr = static_cast<float*>(std::aligned_alloc(64, size_t(need) * sizeof(float)));
    buf.cap = buf.ptr ? need : 0;
    if (!buf.ptr) return false;
  }
  p.rows = buf.ptr;
  p.cols = with_cols ? buf.ptr + n * W : nullptr;
  return true;
}

// Row i of the packed copy from `values` (count floats) and its column entries when kept.
inline void pack_row(const Packed& p, int64_t i, const float* values, int count) {
  float* r = p.rows + i * W;
  for (int a = 0; a < W; ++a) r[a] = a < count ? values[a] : 0.f;
  if (p.cols)
    for (int a = 0; a < W; ++a) p.cols[a * p.stride + i] = r[a];
}

// Zero the column tail [n, stride) so the last block's spare lanes read finite numbers.
inline void zero_tail(const Packed& p, int64_t n) {
  if (p.cols)
    for (int a = 0; a < W; ++a)
      for (int64_t i = n; i < p.stride; ++i) p.cols[a * p.stride + i] = 0.f;
}

// The packed rows hold volumes in units of V_ref = 2^round(log2 h^3), an exact scaling, and the
// kernel in units of 1/V_ref (Spline16's unit): then V_j dW/dR is V_j dW/dR, the product
// V_i V_j of a pair is formed from numbers near 1 (the plain product of two float32 volumes is
// below the normal range, ~1e-38, for sub-micrometre particles) and is the same number from
// either end of the pair, which keeps the pair forces exactly antisymmetric (force_block16).
inline float volume_unit(double h) { return float(std::exp2(std::round(3.0 * std::log2(h)))); }

}  // namespace jsph::simd

#endif  // JSPH_NATIVE_SIMD_H_

// ---- Part 2: the 16-lane layer of one ISA, inside that ISA's target region. ----
#if defined(JSPH_SIMD_NS)
namespace jsph::simd::JSPH_SIMD_NS {

#if defined(JSPH_SIMD_ISA_AVX512)
struct V {
  __m512 v;
};
struct Mask {
  __mmask16 k;
};
inline V set1(float a) { return {_mm512_set1_ps(a)}; }
inline V zero() { return {_mm512_setzero_ps()}; }
inline V load(const float* p) { return {_mm512_load_ps(p)}; }       // 64-byte aligned
inline void store(float* p, V a) { _mm512_store_ps(p, a.v); }
inline V add(V a, V b) { return {_mm512_add_ps(a.v, b.v)}; }
inline V sub(V a, V b) { return {_mm512_sub_ps(a.v, b.v)}; }
inline V mul(V a, V b) { return {_mm512_mul_ps(a.v, b.v)}; }
inline V div(V a, V b) { return {_mm512_div_ps(a.v, b.v)}; }
inline V sqrt(V a) { return {_mm512_sqrt_ps(a.v)}; }
inline V max(V a, V b) { return {_mm512_max_ps(a.v, b.v)}; }
inline V fmadd(V a, V b, V c) { return {_mm512_fmadd_ps(a.v, b.v, c.v)}; }     // a b + c
inline V fnmadd(V a, V b, V c) { return {_mm512_fnmadd_ps(a.v, b.v, c.v)}; }   // c - a b
inline V fmsub(V a, V b, V c) { return {_mm512_fmsub_ps(a.v, b.v, c.v)}; }     // a b - c
inline Mask gt(V a, V b) { return {_mm512_cmp_ps_mask(a.v, b.v, _CMP_GT_OQ)}; }
inline Mask lt(V a, V b) { return {_mm512_cmp_ps_mask(a.v, b.v, _CMP_LT_OQ)}; }
inline Mask le(V a, V b) { return {_mm512_cmp_ps_mask(a.v, b.v, _CMP_LE_OQ)}; }
inline Mask operator&(Mask a, Mask b) { return {__mmask16(a.k & b.k)}; }
// b where m is set, else a
inline V blend(Mask m, V a, V b) { return {_mm512_mask_blend_ps(m.k, a.v, b.v)}; }
// The products and quotients whose lanes off m must be zero.
inline V maskz_mul(Mask m, V a, V b) { return {_mm512_maskz_mul_ps(m.k, a.v, b.v)}; }
inline V maskz_div(Mask m, V a, V b) { return {_mm512_maskz_div_ps(m.k, a.v, b.v)}; }
// 1/sqrt(a) to 14 bits.
inline V rsqrt_estimate(V a) { return {_mm512_rsqrt14_ps(a.v)}; }

// The first m lanes on (m <= 16).
inline Mask lanes(int64_t m) {
  return {m >= W ? __mmask16(0xFFFF) : m <= 0 ? __mmask16(0) : __mmask16((1u << m) - 1)};
}

// r[a] = row a of a 16 x 16 float tile in, r[c] = column c out.
inline void transpose16(__m512 r[16]) {
  __m512 t[16];
  for (int i = 0; i < 8; ++i) {             // interleave pairs of rows
    t[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
    t[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
  }
  for (int i = 0; i < 4; ++i) {             // 4 x 4 blocks inside each 128-bit lane
    r[4 * i + 0] = _mm512_shuffle_ps(t[4 * i + 0], t[4 * i + 2], 0x44);
    r[4 * i + 1] = _mm512_shuffle_ps(t[4 * i + 0], t[4 * i + 2], 0xEE);
    r[4 * i + 2] = _mm512_shuffle_ps(t[4 * i + 1], t[4 * i + 3], 0x44);
    r[4 * i + 3] = _mm512_shuffle_ps(t[4 * i + 1], t[4 * i + 3], 0xEE);
  }
  for (int i = 0; i < 4; ++i) {             // then the 128-bit lanes themselves
    t[i] = _mm512_shuffle_f32x4(r[i], r[4 + i], 0x88);
    t[4 + i] = _mm512_shuffle_f32x4(r[i], r[4 + i], 0xDD);
    t[8 + i] = _mm512_shuffle_f32x4(r[8 + i], r[12 + i], 0x88);
    t[12 + i] = _mm512_shuffle_f32x4(r[8 + i], r[12 + i], 0xDD);
  }
  for (int i = 0; i < 4; ++i) {
    r[i] = _mm512_shuffle_f32x4(t[i], t[8 + i], 0x88);
    r[8 + i] = _mm512_shuffle_f32x4(t[i], t[8 + i], 0xDD);
    r[4 + i] = _mm512_shuffle_f32x4(t[4 + i], t[12 + i], 0x88);
    r[12 + i] = _mm512_shuffle_f32x4(t[4 + i], t[12 + i], 0xDD);
  }
}

// c[a] = component a of the packed rows (n, 16) of the neighbours jk[0..m-1]; lanes >= m repeat
// jk[0] (a valid row; their results are never stored). 16 row loads and a 64-shuffle transpose.
inline void neighbour_cols(const float* __restrict rows, const int32_t* __restrict jk, int64_t m,
                           V c[16]) {
  __m512 r[W];
  for (int a = 0; a < W; ++a) r[a] = _mm512_load_ps(rows + int64_t(jk[a < m ? a : 0]) * W);
  transpose16(r);
  for (int a = 0; a < W; ++a) c[a].v = r[a];
}

#elif defined(JSPH_SIMD_ISA_AVX2)
// Lanes 0-7 in lo, 8-15 in hi; a mask lane is all ones (on) or all zeros.
struct V {
  __m256 lo, hi;
};
struct Mask {
  __m256 lo, hi;
};
inline V set1(float a) { return {_mm256_set1_ps(a), _mm256_set1_ps(a)}; }
inline V zero() { return {_mm256_setzero_ps(), _mm256_setzero_ps()}; }
inline V load(const float* p) { return {_mm256_load_ps(p), _mm256_load_ps(p + 8)}; }
inline void store(float* p, V a) { _mm256_store_ps(p, a.lo), _mm256_store_ps(p + 8, a.hi); }
inline V add(V a, V b) { return {_mm256_add_ps(a.lo, b.lo), _mm256_add_ps(a.hi, b.hi)}; }
inline V sub(V a, V b) { return {_mm256_sub_ps(a.lo, b.lo), _mm256_sub_ps(a.hi, b.hi)}; }
inline V mul(V a, V b) { return {_mm256_mul_ps(a.lo, b.lo), _mm256_mul_ps(a.hi, b.hi)}; }
inline V div(V a, V b) { return {_mm256_div_ps(a.lo, b.lo), _mm256_div_ps(a.hi, b.hi)}; }
inline V sqrt(V a) { return {_mm256_sqrt_ps(a.lo), _mm256_sqrt_ps(a.hi)}; }
inline V max(V a, V b) { return {_mm256_max_ps(a.lo, b.lo), _mm256_max_ps(a.hi, b.hi)}; }
inline V fmadd(V a, V b, V c) {
  return {_mm256_fmadd_ps(a.lo, b.lo, c.lo), _mm256_fmadd_ps(a.hi, b.hi, c.hi)};
}
inline V fnmadd(V a, V b, V c) {
  return {_mm256_fnmadd_ps(a.lo, b.lo, c.lo), _mm256_fnmadd_ps(a.hi, b.hi, c.hi)};
}
inline V fmsub(V a, V b, V c) {
  return {_mm256_fmsub_ps(a.lo, b.lo, c.lo), _mm256_fmsub_ps(a.hi, b.hi, c.hi)};
}
inline Mask gt(V a, V b) {
  return {_mm256_cmp_ps(a.lo, b.lo, _CMP_GT_OQ), _mm256_cmp_ps(a.hi, b.hi, _CMP_GT_OQ)};
}
inline Mask lt(V a, V b) {
  return {_mm256_cmp_ps(a.lo, b.lo, _CMP_LT_OQ), _mm256_cmp_ps(a.hi, b.hi, _CMP_LT_OQ)};
}
inline Mask le(V a, V b) {
  return {_mm256_cmp_ps(a.lo, b.lo, _CMP_LE_OQ), _mm256_cmp_ps(a.hi, b.hi, _CMP_LE_OQ)};
}
inline Mask operator&(Mask a, Mask b) {
  return {_mm256_and_ps(a.lo, b.lo), _mm256_and_ps(a.hi, b.hi)};
}
inline V blend(Mask m, V a, V b) {
  return {_mm256_blendv_ps(a.lo, b.lo, m.lo), _mm256_blendv_ps(a.hi, b.hi, m.hi)};
}
// Computed in every lane, then the lanes off m cleared: the same numbers as AVX-512's
// zero-masked forms (an inf or NaN of a cleared lane goes nowhere; FP exceptions are masked).
inline V maskz_mul(Mask m, V a, V b) {
  const V p = mul(a, b);
  return {_mm256_and_ps(m.lo, p.lo), _mm256_and_ps(m.hi, p.hi)};
}
inline V maskz_div(Mask m, V a, V b) {
  const V q = div(a, b);
  return {_mm256_and_ps(m.lo, q.lo), _mm256_and_ps(m.hi, q.hi)};
}
// 1/sqrt(a) to 12 bits (relative error <= 1.5 2^-12).
inline V rsqrt_estimate(V a) { return {_mm256_rsqrt_ps(a.lo), _mm256_rsqrt_ps(a.hi)}; }

inline Mask lanes(int64_t m) {
  const __m256i n = _mm256_set1_epi32(int32_t(m < 0 ? 0 : m > W ? W : m));
  const __m256i lo = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  const __m256i hi = _mm256_setr_epi32(8, 9, 10, 11, 12, 13, 14, 15);
  return {_mm256_castsi256_ps(_mm256_cmpgt_epi32(n, lo)),
          _mm256_castsi256_ps(_mm256_cmpgt_epi32(n, hi))};
}

// c[a] = component a of the packed rows (n, 16) of the neighbours jk[0..m-1], as the AVX-512
// version. The transpose is done per 4 x 4 block of (8 rows) x (4 columns): two 128-bit loads per
// 256-bit register put rows r and r + 4 in its two lanes, so no shuffle crosses lanes: 64 loads
// and 64 in-lane shuffles for the tile, fewer where a loop reads fewer than 16 components (the
// compiler drops the unused blocks).
inline void neighbour_cols(const float* __restrict rows, const int32_t* __restrict jk, int64_t m,
                           V c[16]) {
  const float* row[W];
  for (int a = 0; a < W; ++a) row[a] = rows + int64_t(jk[a < m ? a : 0]) * W;
  for (int half = 0; half < 2; ++half)          // rows 0-7 -> lanes of lo, rows 8-15 -> hi
    for (int q = 0; q < 4; ++q) {               // columns 4q .. 4q+3
      const float* const* rr = row + 8 * half;
      __m256 t[4];
      for (int i = 0; i < 4; ++i)
        t[i] = _mm256_insertf128_ps(_mm256_castps128_ps256(_mm_load_ps(rr[i] + 4 * q)),
                                    _mm_load_ps(rr[i + 4] + 4 * q), 1);
      const __m256 u0 = _mm256_unpacklo_ps(t[0], t[1]), u1 = _mm256_unpackhi_ps(t[0], t[1]);
      const __m256 u2 = _mm256_unpacklo_ps(t[2], t[3]), u3 = _mm256_unpackhi_ps(t[2], t[3]);
      const __m256 col[4] = {_mm256_shuffle_ps(u0, u2, 0x44), _mm256_shuffle_ps(u0, u2, 0xEE),
                             _mm256_shuffle_ps(u1, u3, 0x44), _mm256_shuffle_ps(u1, u3, 0xEE)};
      for (int k = 0; k < 4; ++k) (half ? c[4 * q + k].hi : c[4 * q + k].lo) = col[k];
    }
}
#else
#error "JSPH_SIMD_NS needs JSPH_SIMD_ISA_AVX512 or JSPH_SIMD_ISA_AVX2"
#endif

// Component a of the particles i .. i+15 from the packed columns.
inline V col(const Packed& p, int a, int64_t i) { return load(p.cols + a * p.stride + i); }

// The cubic spline of Eq. (6) in 3-D (C = 1/(pi h^3)) on 16 reference pair distances at once,
// from their squares R2 > 0: dW/dr, dW/dr / r and, if asked, W. The packed loops recompute the
// per-pair reference weights (gw, hg, dwdr of sph.pair_arrays) this way from the reference
// positions in the neighbour rows instead of reading them: the 56 MB of stored pair weights of
// the paper's sphere were most of a step's memory traffic, and a reciprocal square root refined
// by one Newton step plus ~15 multiply-adds per 16 pairs cost less than streaming them (measured:
// README "Recomputed pair weights"). In float32 they agree with the float64-computed, then
// rounded, stored weights to a few units in the last place (tests/test_native.py).
struct Spline16 {
  V inv_h, c, c_h;                // 1/h, C unit, C unit / h
  // unit (a power of two, volume_unit) scales the kernel: loops whose rows hold volumes in units
  // of V_ref take the kernel in units of 1/V_ref, so that V_j W stays V_j W.
  explicit Spline16(double h, float unit = 1.f)
      : inv_h(set1(float(1.0 / h))),
        c(set1(float(unit / (3.14159265358979323846 * h * h * h)))),
        c_h(set1(float(unit / (3.14159265358979323846 * h * h * h * h)))) {}
};

// dw = dW/dR, dw_r = dW/dR / R and, where asked, w = W, d2w = d^2W/dR^2 (the reference tangent
// loops: d(dW/dR) = d2w dR) and inv_r = 1/R, all from R2 = R^2.
inline void spline16(const Spline16& S, V R2, V& dw, V& dw_r, V* w, V* d2w = nullptr,
                     V* inv_r = nullptr) {
  V y = rsqrt_estimate(R2);                               // then one Newton step
  y = mul(y, fnmadd(mul(set1(0.5f), R2), mul(y, y), set1(1.5f)));
  const V q = mul(mul(R2, y), S.inv_h);
  const Mask inner = le(q, set1(1.f));
  const V t = max(sub(set1(2.f), q), zero());
  // C/h 3/2 (-2q + 3/2 q^2) inside, C/h (-3/4) (2 - q)^2 outside
  const V d_in = mul(mul(S.c_h, q), fmadd(set1(2.25f), q, set1(-3.f)));
  const V d_out = mul(mul(S.c_h, set1(-0.75f)), mul(t, t));
  dw = blend(inner, d_out, d_in);
  dw_r = mul(dw, y);
  if (w) {   // C (1 - 3/2 q^2 + 3/4 q^3) inside, C/4 (2 - q)^3 outside
    const V q2 = mul(q, q);
    const V w_in = mul(S.c, fmadd(q2, fmadd(set1(0.75f), q, set1(-1.5f)), set1(1.f)));
    const V w_out = mul(mul(S.c, set1(0.25f)), mul(t, mul(t, t)));
    *w = blend(inner, w_out, w_in);
  }
  if (d2w) {  // C/h^2 3/2 (3q - 2) inside, C/h^2 3/2 (2 - q) outside (continuous at q = 1)
    const V c_hh = mul(mul(S.c_h, S.inv_h), set1(1.5f));
    *d2w = blend(inner, mul(c_hh, t), mul(c_hh, fmadd(set1(3.f), q, set1(-2.f))));
  }
  if (inv_r) *inv_r = y;
}

}  // namespace jsph::simd::JSPH_SIMD_NS
#endif  // JSPH_SIMD_NS
