// AVX-512 row gathers for the float32, 3-D pair loops of native_pairs.cc.
//
// Why: the portable loops of native_pairs.cc vectorise over the particles i of one neighbour slot
// (8 lanes as gcc compiles them here) and read each neighbour value with a hardware gather. Their
// single-thread times on the paper's sphere grow with the number of values read per pair, about
// 0.3-0.4 ns per value per pair (deformation gradient 3 values, force 9, hourglass 15: 1.5, 3.5 and
// 7.6 ms), so the gathers, not the arithmetic, set their cost. Here the values a loop reads of
// particle j are packed once per call into one 64-byte row (one cache line), 16 neighbour rows
// are read with 16 plain loads and turned into 16 component vectors by an in-register transpose
// (64 shuffles), and the particle's own values come from a packed column copy (one contiguous
// load each). Measured on the paper's sphere during the 500 m/s impact (17,007 particles, two
// threads, medians of 150 interleaved calls, benchmarks/pair_loops.py -> results/pair_loops.json,
// packing included): internal force 2.26 -> 1.89 ms, hourglass 4.71 -> 1.87, energy-form
// hourglass 5.16 -> 1.88, viscosity 2.37 -> 1.98 ms; the same results to the last bit except the
// force (order of additions, 2e-7 relative).
//
// Compiled only where the compiler targets AVX-512 (-march=native on such a CPU); elsewhere and
// for float64 or 2-D the portable loops run.
#pragma once

#if defined(__AVX512F__)
#include <immintrin.h>

#include <cmath>
#include <cstdint>
#include <cstdlib>

namespace jsph::simd {

constexpr int W = 16;   // floats per packed row = lanes per vector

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

// The first m lanes on (m <= 16).
inline __mmask16 lanes(int64_t m) {
  return m >= W ? __mmask16(0xFFFF) : m <= 0 ? __mmask16(0) : __mmask16((1u << m) - 1);
}

// c[a] = component a of the packed rows (n, 16) of the neighbours jk[0..m-1]; lanes >= m repeat
// jk[0] (a valid row; their results are never stored).
inline void neighbour_cols(const float* __restrict rows, const int32_t* __restrict jk, int64_t m,
                           __m512 c[16]) {
  for (int a = 0; a < W; ++a) c[a] = _mm512_load_ps(rows + int64_t(jk[a < m ? a : 0]) * W);
  transpose16(c);
}

// out[q] = component q of the m <= 16 consecutive 3-vectors at p (AoS), zero in lanes >= m.
// Masked loads: nothing past the m vectors is read.
inline void deinterleave3(const float* __restrict p, int64_t m, __m512 out[3]) {
  alignas(64) static const int32_t lo[3][16] = {     // elements 3l + q below 32, from (a, b)
      {0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 0, 0, 0, 0, 0},
      {1, 4, 7, 10, 13, 16, 19, 22, 25, 28, 31, 0, 0, 0, 0, 0},
      {2, 5, 8, 11, 14, 17, 20, 23, 26, 29, 0, 0, 0, 0, 0, 0}};
  alignas(64) static const int32_t hi[3][16] = {     // keep those lanes, the rest from c
      {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 17, 20, 23, 26, 29},
      {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 18, 21, 24, 27, 30},
      {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 16, 19, 22, 25, 28, 31}};
  const int64_t e = 3 * m;
  const __m512 a = _mm512_maskz_loadu_ps(lanes(e), p);
  const __m512 b = _mm512_maskz_loadu_ps(lanes(e - 16), p + 16);
  const __m512 c = _mm512_maskz_loadu_ps(lanes(e - 32), p + 32);
  for (int q = 0; q < 3; ++q) {
    const __m512 t = _mm512_permutex2var_ps(a, _mm512_load_si512(lo[q]), b);
    out[q] = _mm512_permutex2var_ps(t, _mm512_load_si512(hi[q]), c);
  }
}

// The packed copy of one call: rows (n, 16) and columns (16, stride), stride = n rounded up to
// 16 plus 16, so a 16-lane load at any i < n stays inside (the tail is zero). It lives in the
// calling thread's buffer, grown and never shrunk (no allocation per step); the call packs it,
// then its blocks (on any pool thread) read it, and the call returns only after they finish.
struct Packed {
  float* rows;
  float* cols;
  int64_t stride;
};

inline bool packed(int64_t n, bool with_cols, Packed& p) {
  struct Buf {
    float* ptr = nullptr;
    int64_t cap = 0;
    ~Buf() { std::free(ptr); }
  };
  thread_local Buf buf;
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

inline __m512 col(const Packed& p, int a, int64_t i) {
  return _mm512_load_ps(p.cols + a * p.stride + i);
}

// The cubic spline of Eq. (6) in 3-D (C = 1/(pi h^3)) on 16 reference pair distances at once,
// from their squares R2 > 0: dW/dr, dW/dr / r and, if asked, W. The packed loops recompute the
// per-pair reference weights (gw, hg, dwdr of sph.pair_arrays) this way from the reference
// positions in the neighbour rows instead of reading them: the 56 MB of stored pair weights of
// the paper's sphere were most of a step's memory traffic, and a reciprocal square root refined
// by one Newton step plus ~15 multiply-adds per 16 pairs cost less than streaming them (measured:
// README "Recomputed pair weights"). In float32 they agree with the float64-computed, then
// rounded, stored weights to a few units in the last place (tests/test_native.py).
struct Spline16 {
  __m512 inv_h, c, c_h;           // 1/h, C unit, C unit / h
  // unit (a power of two, volume_unit) scales the kernel: loops whose rows hold volumes in units
  // of V_ref take the kernel in units of 1/V_ref, so that V_j W stays V_j W.
  explicit Spline16(double h, float unit = 1.f)
      : inv_h(_mm512_set1_ps(float(1.0 / h))),
        c(_mm512_set1_ps(float(unit / (3.14159265358979323846 * h * h * h)))),
        c_h(_mm512_set1_ps(float(unit / (3.14159265358979323846 * h * h * h * h)))) {}
};

// The packed rows hold volumes in units of V_ref = 2^round(log2 h^3), an exact scaling, and the
// kernel in units of 1/V_ref (Spline16's unit): then V_j dW/dR is V_j dW/dR, the product
// V_i V_j of a pair is formed from numbers near 1 (the plain product of two float32 volumes is
// below the normal range, ~1e-38, for sub-micrometre particles) and is the same number from
// either end of the pair, which keeps the pair forces exactly antisymmetric (force_block16).
inline float volume_unit(double h) { return float(std::exp2(std::round(3.0 * std::log2(h)))); }

inline void spline16(const Spline16& S, __m512 R2, __m512& dw, __m512& dw_r, __m512* w) {
  __m512 y = _mm512_rsqrt14_ps(R2);                       // 14 bits, then one Newton step
  y = _mm512_mul_ps(y, _mm512_fnmadd_ps(_mm512_mul_ps(_mm512_set1_ps(0.5f), R2),
                                        _mm512_mul_ps(y, y), _mm512_set1_ps(1.5f)));
  const __m512 q = _mm512_mul_ps(_mm512_mul_ps(R2, y), S.inv_h);
  const __mmask16 inner = _mm512_cmp_ps_mask(q, _mm512_set1_ps(1.f), _CMP_LE_OQ);
  const __m512 t = _mm512_max_ps(_mm512_sub_ps(_mm512_set1_ps(2.f), q), _mm512_setzero_ps());
  // C/h 3/2 (-2q + 3/2 q^2) inside, C/h (-3/4) (2 - q)^2 outside
  const __m512 d_in = _mm512_mul_ps(_mm512_mul_ps(S.c_h, q),
                                    _mm512_fmadd_ps(_mm512_set1_ps(2.25f), q, _mm512_set1_ps(-3.f)));
  const __m512 d_out = _mm512_mul_ps(_mm512_mul_ps(S.c_h, _mm512_set1_ps(-0.75f)),
                                     _mm512_mul_ps(t, t));
  dw = _mm512_mask_blend_ps(inner, d_out, d_in);
  dw_r = _mm512_mul_ps(dw, y);
  if (w) {   // C (1 - 3/2 q^2 + 3/4 q^3) inside, C/4 (2 - q)^3 outside
    const __m512 q2 = _mm512_mul_ps(q, q);
    const __m512 w_in = _mm512_mul_ps(
        S.c, _mm512_fmadd_ps(q2, _mm512_fmadd_ps(_mm512_set1_ps(0.75f), q, _mm512_set1_ps(-1.5f)),
                             _mm512_set1_ps(1.f)));
    const __m512 w_out = _mm512_mul_ps(_mm512_mul_ps(S.c, _mm512_set1_ps(0.25f)),
                                       _mm512_mul_ps(t, _mm512_mul_ps(t, t)));
    *w = _mm512_mask_blend_ps(inner, w_out, w_in);
  }
}

}  // namespace jsph::simd
#endif
