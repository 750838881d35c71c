// Native CPU pair loops of jsph.sph, as XLA FFI custom calls (see jsph/native.py).
//
// Why: XLA's CPU backend compiles the slot loops of jsph.sph into one elementwise kernel per
// output component and recomputes the pair arithmetic in each of them (measured: the hourglass
// term ran 3 x 219 arithmetic ops per 4 slots where 230 are needed), and its gathers materialise
// every neighbour row. Here each pair is computed once, its neighbour row is read once, and the
// particles are split into blocks over XLA's own intra-op thread pool.
//
// Same formulas as the pure-JAX functions of jsph.sph (which stay the reference and give the
// derivatives): slot-major pair data (K, n, ...), empty slots point at the particle itself with
// zero weights, so they add exactly nothing. The portable loops read the same stored pair
// weights (g, c, hg, dwdr) as the JAX functions and differ from them only by the order of
// floating-point additions; the packed float32 loops recompute those weights from the reference
// geometry (X, V, L, h: every op gets it after the JAX function's arrays) and agree to float32
// rounding (see "The packed loops do not read the stored per-pair weights" below).
//
//   jsph_grad       F_i = sum_k (x_j - x_i) (x) g_ki                         (n, d, d)
//   jsph_grad_viscosity  F and the viscosity sums A, B below in one pass (packed loops; the
//                   portable build runs the two loops)
//   jsph_force      f_i = V_i [P_i gsum_i + sum_k P_j c_ki]                   (n, d)
//   jsph_hourglass  f_i = sum_k hg_ki (((F_i + F_j) X_ij) . dx / |dx|^2 - 2) dx,  dx = x_j - x_i,
//                   X_ij = X_j - X_i from the reference positions (cheaper than reading it)
//   jsph_hourglass_energy  s_i = sum_k hg_ki delta_ki,  Pi_i = sum_k hg_ki delta_ki (x) X_ij,
//                   delta = 1/2 (F_i + F_j) X_ij - x_ij (the energy-form hourglass control)
//   jsph_viscosity  A_i = sum_k [v.x < 0] m_j dwdr_ki mu x^,  B_i = the same with mu^2,
//                   mu = h v_ij.x_ij / (|x_ij|^2 + 0.01 h^2),  x_ij = x_i - x_j, v_ij = v_i - v_j
//   (float32 in 3-D on an AVX-512 build: force, hourglass, hourglass_energy and viscosity read
//   the neighbours' values from packed 64-byte rows, see native_simd.h and the *_block16 loops)
//   jsph_jacobi     the projected Jacobi sweeps of the contact solve (jsph.contact._jacobi): on
//                   the compacted list of engaged constraints, until the relative residual is
//                   below tol or after `iters` sweeps. Serial: a few hundred constraints.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <optional>
#include <vector>

#include "native_common.h"
#include "native_simd.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using jsph::by_dim;
using jsph::kBlock;
using jsph::parallel_blocks;

// Slots a block needs: empty slots point at the particle itself and add exactly zero, so the
// block's loops can stop after the last slot where one of its particles has a neighbour
// (correct for any slot order; it pays because the neighbour lists fill their slots in order and
// the capacity has a margin: at the paper's sphere at most 80 of 92 slots are used, 76 % on
// average).
inline int64_t block_slots(const int32_t* __restrict j, int64_t n, int64_t K, int64_t i0,
                           int64_t i1) {
  for (int64_t k = K - 1; k >= 0; --k) {
    const int32_t* jk = j + k * n;
    for (int64_t i = i0; i < i1; ++i)
      if (jk[i] != i) return k + 1;
  }
  return 0;
}

template <typename T, int D>
void grad_block(const T* __restrict x, const int32_t* __restrict j, const T* __restrict g,
                T* __restrict F, int64_t n, int64_t K, int64_t i0, int64_t i1) {
  T acc[D * D][kBlock] = {};
  const int64_t Kb = block_slots(j, n, K, i0, i1);
  for (int64_t k = 0; k < Kb; ++k) {
    const int32_t* jk = j + k * n;
    const T* gk = g + k * n * D;
    for (int64_t i = i0; i < i1; ++i) {
      const int64_t jj = jk[i], l = i - i0;
      for (int a = 0; a < D; ++a) {
        const T dxa = x[jj * D + a] - x[i * D + a];
        for (int b = 0; b < D; ++b) acc[a * D + b][l] += dxa * gk[i * D + b];
      }
    }
  }
  for (int64_t i = i0; i < i1; ++i)
    for (int ab = 0; ab < D * D; ++ab) F[i * D * D + ab] = acc[ab][i - i0];
}

template <typename T, int D>
void force_block(const T* __restrict P, const int32_t* __restrict j, const T* __restrict c,
                 const T* __restrict gsum, const T* __restrict vol, T* __restrict f, int64_t n,
                 int64_t K, int64_t i0, int64_t i1) {
  T acc[D][kBlock] = {};
  const int64_t Kb = block_slots(j, n, K, i0, i1);
  for (int64_t k = 0; k < Kb; ++k) {
    const int32_t* jk = j + k * n;
    const T* ck = c + k * n * D;
    for (int64_t i = i0; i < i1; ++i) {
      const T* Pj = P + int64_t(jk[i]) * D * D;
      const int64_t l = i - i0;
      for (int a = 0; a < D; ++a) {
        T s = 0;
        for (int b = 0; b < D; ++b) s += Pj[a * D + b] * ck[i * D + b];
        acc[a][l] += s;
      }
    }
  }
  for (int64_t i = i0; i < i1; ++i) {
    const T* Pi = P + i * D * D;
    for (int a = 0; a < D; ++a) {
      T own = 0;
      for (int b = 0; b < D; ++b) own += Pi[a * D + b] * gsum[i * D + b];
      f[i * D + a] = vol[i] * (own + acc[a][i - i0]);
    }
  }
}

template <typename T, int D>
void hourglass_block(const T* __restrict x, const T* __restrict F, const int32_t* __restrict j,
                     const T* __restrict X, const T* __restrict hg, T* __restrict f, int64_t n,
                     int64_t K, int64_t i0, int64_t i1) {
  T acc[D][kBlock] = {};
  const int64_t Kb = block_slots(j, n, K, i0, i1);
  for (int64_t k = 0; k < Kb; ++k) {
    const int32_t* jk = j + k * n;
    const T* hk = hg + k * n;
    for (int64_t i = i0; i < i1; ++i) {
      const int64_t jj = jk[i], l = i - i0;
      const T* Fi = F + i * D * D;
      const T* Fj = F + jj * D * D;
      T dx[D], Xij[D], r2 = 0, pd = 0;
      for (int a = 0; a < D; ++a) {
        dx[a] = x[jj * D + a] - x[i * D + a];
        Xij[a] = X[jj * D + a] - X[i * D + a];
        r2 += dx[a] * dx[a];
      }
      for (int a = 0; a < D; ++a) {
        T pred = 0;
        for (int b = 0; b < D; ++b) pred += (Fi[a * D + b] + Fj[a * D + b]) * Xij[b];
        pd += pred * dx[a];
      }
      const T s = r2 > 0 ? hk[i] * (pd / r2 - T(2)) : T(0);
      for (int a = 0; a < D; ++a) acc[a][l] += s * dx[a];
    }
  }
  for (int64_t i = i0; i < i1; ++i)
    for (int a = 0; a < D; ++a) f[i * D + a] = acc[a][i - i0];
}

template <typename T, int D>
void hourglass_energy_block(const T* __restrict x, const T* __restrict F,
                            const int32_t* __restrict j, const T* __restrict X,
                            const T* __restrict hg, T* __restrict s, T* __restrict Pi, int64_t n,
                            int64_t K, int64_t i0, int64_t i1) {
  T acc[D][kBlock] = {}, accP[D * D][kBlock] = {};
  const int64_t Kb = block_slots(j, n, K, i0, i1);
  for (int64_t k = 0; k < Kb; ++k) {
    const int32_t* jk = j + k * n;
    const T* hk = hg + k * n;
    for (int64_t i = i0; i < i1; ++i) {
      const int64_t jj = jk[i], l = i - i0;
      const T* Fi = F + i * D * D;
      const T* Fj = F + jj * D * D;
      T Xij[D];
      for (int b = 0; b < D; ++b) Xij[b] = X[jj * D + b] - X[i * D + b];
      for (int a = 0; a < D; ++a) {
        T pred = 0;
        for (int b = 0; b < D; ++b) pred += (Fi[a * D + b] + Fj[a * D + b]) * Xij[b];
        const T w = hk[i] * (T(0.5) * pred - (x[jj * D + a] - x[i * D + a]));
        acc[a][l] += w;
        for (int b = 0; b < D; ++b) accP[a * D + b][l] += w * Xij[b];
      }
    }
  }
  for (int64_t i = i0; i < i1; ++i) {
    for (int a = 0; a < D; ++a) s[i * D + a] = acc[a][i - i0];
    for (int c = 0; c < D * D; ++c) Pi[i * D * D + c] = accP[c][i - i0];
  }
}

template <typename T, int D>
void viscosity_block(const T* __restrict x, const T* __restrict v, const T* __restrict m,
                     const int32_t* __restrict j, const T* __restrict dwdr, T h,
                     T* __restrict A, T* __restrict B, int64_t n, int64_t K, int64_t i0,
                     int64_t i1) {
  T accA[D][kBlock] = {}, accB[D][kBlock] = {};
  const T eps2 = T(0.01) * h * h;
  const int64_t Kb = block_slots(j, n, K, i0, i1);
  for (int64_t k = 0; k < Kb; ++k) {
    const int32_t* jk = j + k * n;
    const T* wk = dwdr + k * n;
    for (int64_t i = i0; i < i1; ++i) {
      const int64_t jj = jk[i], l = i - i0;
      T xij[D], r2 = 0, vr = 0;
      for (int a = 0; a < D; ++a) {
        xij[a] = x[i * D + a] - x[jj * D + a];
        r2 += xij[a] * xij[a];
        vr += (v[i * D + a] - v[jj * D + a]) * xij[a];
      }
      const bool on = (vr < 0) && (r2 > 0);
      const T mu = h * vr / (r2 + eps2);
      const T w = on ? m[jj] * wk[i] / std::sqrt(on ? r2 : T(1)) : T(0);
      for (int a = 0; a < D; ++a) {
        accA[a][l] += w * mu * xij[a];
        accB[a][l] += w * mu * mu * xij[a];
      }
    }
  }
  for (int64_t i = i0; i < i1; ++i)
    for (int a = 0; a < D; ++a) {
      A[i * D + a] = accA[a][i - i0];
      B[i * D + a] = accB[a][i - i0];
    }
}

#if defined(__AVX512F__)
// The same four loops for float32 in 3-D with packed neighbour rows (native_simd.h): per slot,
// 16 particles i at a time, their 16 neighbour rows loaded and transposed. Same formulas and
// order of additions as the portable loops above, except that the force adds its three products
// straight into the accumulator (results differ from the portable loop by ~1e-7 relative).
namespace simd = jsph::simd;

// The skeleton the four packed loops share: for each used slot k and each group of up to 16
// particles i..i+m-1 of the block (offset l in the block's accumulators), the neighbours' packed
// rows as 16 component vectors r, handed to body(k, i, l, m, r).
template <class Body>
inline void for_each_group16(const simd::Packed& p, const int32_t* __restrict j, int64_t n,
                             int64_t K, int64_t i0, int64_t i1, Body&& body) {
  const int64_t Kb = block_slots(j, n, K, i0, i1);
  for (int64_t k = 0; k < Kb; ++k) {
    const int32_t* jk = j + k * n;
    for (int64_t i = i0; i < i1; i += simd::W) {
      const int64_t m = std::min<int64_t>(simd::W, i1 - i);
      __m512 r[simd::W];
      simd::neighbour_cols(p.rows, jk + i, m, r);
      body(k, i, i - i0, m, r);
    }
  }
}

// The packed loops do not read the stored per-pair weights (g, c, hg, dwdr of sph.pair_arrays):
// they recompute them from the reference positions X and volumes V in the neighbour rows, with
// the correction L applied per particle (simd::spline16 says why). The portable loops read them.
// Pair (i, j), X_ij = X_i - X_j, R = |X_ij|:
//   gw_ij = V_j dW/dR(R) X_ij / R,  g = L_i gw,  c = L_j gw,  hg = V_i V_j W(R) / R^2,  dwdr = dW/dR
// Volumes are packed in units of V_ref and the kernel in units of 1/V_ref (simd::volume_unit);
// the pack functions and the loops derive V_ref from the same float h argument.
// Lanes of empty slots (j = i, R = 0) and past the block's end are masked to zero.
inline __mmask16 real_pairs(__m512 R2, int64_t m) {
  return _mm512_cmp_ps_mask(R2, _mm512_setzero_ps(), _CMP_GT_OQ) & simd::lanes(m);
}
// R2 with the masked lanes set to 1, so the spline stays finite there.
inline __m512 safe_r2(__mmask16 ok, __m512 R2) {
  return _mm512_mask_blend_ps(ok, _mm512_set1_ps(1.f), R2);
}

// Row layout of the deformation-gradient loop: x (0-2), X (3-5), V (6), and with the viscosity
// v (7-9), m (10).
inline void pack_grad(const simd::Packed& p, const float* x, const float* X, const float* V,
                      float h, const float* v, const float* m, int64_t i0, int64_t i1) {
  const float inv_vref = 1.f / simd::volume_unit(h);
  for (int64_t i = i0; i < i1; ++i) {
    float r[11] = {};
    for (int a = 0; a < 3; ++a) r[a] = x[i * 3 + a], r[3 + a] = X[i * 3 + a];
    r[6] = V[i] * inv_vref;
    if (v)
      for (int a = 0; a < 3; ++a) r[7 + a] = v[i * 3 + a];
    if (m) r[10] = m[i];
    simd::pack_row(p, i, r, 11);
  }
}

// F_i = [sum_j (x_j - x_i) (x) gw_ij] L_i^T (= sum_j (x_j - x_i) (x) g_ij), and with kVisc the
// viscosity sums A, B of viscosity_block from the same rows and the same dW/dR: one pass over
// the pairs instead of two (sph.deformation_gradient_and_viscosity).
template <bool kVisc>
void grad_block16(const simd::Packed& p, const int32_t* __restrict j, const float* __restrict L,
                  float h, float* __restrict F, float* __restrict A, float* __restrict B,
                  int64_t n, int64_t K, int64_t i0, int64_t i1) {
  alignas(64) float M[9][kBlock] = {}, accA[kVisc ? 3 : 1][kBlock] = {},
                    accB[kVisc ? 3 : 1][kBlock] = {};
  const float vref = simd::volume_unit(h);
  const simd::Spline16 S(h, vref);
  const __m512 zero = _mm512_setzero_ps(), hv = _mm512_set1_ps(h),
               eps2 = _mm512_set1_ps(0.01f * h * h), inv_vref = _mm512_set1_ps(1.f / vref);
  for_each_group16(p, j, n, K, i0, i1, [&](int64_t k, int64_t i, int64_t l, int64_t m,
                                         const __m512* r) {
    __m512 XX[3], dx[3], R2 = zero;
    for (int a = 0; a < 3; ++a) {
      XX[a] = _mm512_sub_ps(simd::col(p, 3 + a, i), r[3 + a]);      // X_i - X_j
      R2 = _mm512_fmadd_ps(XX[a], XX[a], R2);
      dx[a] = _mm512_sub_ps(r[a], simd::col(p, a, i));              // x_j - x_i
    }
    const __mmask16 ok = real_pairs(R2, m);
    __m512 dw, dw_r;
    simd::spline16(S, safe_r2(ok, R2), dw, dw_r, nullptr);
    const __m512 s = _mm512_maskz_mul_ps(ok, r[6], dw_r);          // gw = s X_ij
    for (int b = 0; b < 3; ++b) {
      const __m512 gwb = _mm512_mul_ps(s, XX[b]);
      for (int a = 0; a < 3; ++a)
        _mm512_store_ps(M[a * 3 + b] + l,
                        _mm512_fmadd_ps(dx[a], gwb, _mm512_load_ps(M[a * 3 + b] + l)));
    }
    if constexpr (kVisc) {        // as viscosity_block16, with x_ij = -dx
      __m512 r2 = zero, vr = zero;
      for (int a = 0; a < 3; ++a) {
        r2 = _mm512_fmadd_ps(dx[a], dx[a], r2);
        vr = _mm512_fmadd_ps(_mm512_sub_ps(r[7 + a], simd::col(p, 7 + a, i)), dx[a], vr);
      }
      const __mmask16 on = _mm512_cmp_ps_mask(vr, zero, _CMP_LT_OQ) &
                           _mm512_cmp_ps_mask(r2, zero, _CMP_GT_OQ) & ok;
      const __m512 mu = _mm512_div_ps(_mm512_mul_ps(hv, vr), _mm512_add_ps(r2, eps2));
      const __m512 w = _mm512_maskz_div_ps(on, _mm512_mul_ps(_mm512_mul_ps(r[10], dw), inv_vref),
                                           _mm512_sqrt_ps(r2));      // dW/dR itself
      const __m512 wm = _mm512_mul_ps(w, mu), wmm = _mm512_mul_ps(wm, mu);
      for (int a = 0; a < 3; ++a) {
        _mm512_store_ps(accA[a] + l, _mm512_fnmadd_ps(wm, dx[a], _mm512_load_ps(accA[a] + l)));
        _mm512_store_ps(accB[a] + l, _mm512_fnmadd_ps(wmm, dx[a], _mm512_load_ps(accB[a] + l)));
      }
    }
  });
  for (int64_t i = i0; i < i1; ++i) {
    const float* Li = L + i * 9;
    const int64_t o = i - i0;
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) {
        float s = 0;
        for (int c = 0; c < 3; ++c) s += M[a * 3 + c][o] * Li[b * 3 + c];
        F[i * 9 + a * 3 + b] = s;
      }
    if constexpr (kVisc)
      for (int a = 0; a < 3; ++a) A[i * 3 + a] = accA[a][o], B[i * 3 + a] = accB[a][o];
  }
}

// Row layout of the hourglass loops: x (0-2), F (3-11), X (12-14), V (15).
inline void pack_hourglass(const simd::Packed& p, const float* x, const float* F, const float* X,
                           const float* V, float h, int64_t i0, int64_t i1) {
  const float inv_vref = 1.f / simd::volume_unit(h);
  for (int64_t i = i0; i < i1; ++i) {
    float v[16];
    for (int a = 0; a < 3; ++a) v[a] = x[i * 3 + a], v[12 + a] = X[i * 3 + a];
    for (int a = 0; a < 9; ++a) v[3 + a] = F[i * 9 + a];
    v[15] = V[i] * inv_vref;
    simd::pack_row(p, i, v, 16);
  }
}

// hg_ij = V_i V_j W(R) / R^2, from V_i V_j W in units of V_ref (S in units of 1/V_ref; vref
// restores it): the same number from either end of the pair, so the hourglass pair forces stay
// exactly antisymmetric.
inline __m512 hourglass_weight(const simd::Packed& p, const simd::Spline16& S, __m512 vref,
                               int64_t i, const __m512* r, __mmask16 ok, __m512 R2) {
  __m512 dw, dw_r, w;
  const __m512 R2s = safe_r2(ok, R2);
  simd::spline16(S, R2s, dw, dw_r, &w);
  const __m512 vv = _mm512_mul_ps(simd::col(p, 15, i), r[15]);
  return _mm512_mul_ps(_mm512_maskz_div_ps(ok, _mm512_mul_ps(vv, w), R2s), vref);
}

void hourglass_block16(const simd::Packed& p, const int32_t* __restrict j, float h,
                       float* __restrict f, int64_t n, int64_t K, int64_t i0, int64_t i1) {
  alignas(64) float acc[3][kBlock] = {};
  const float vref = simd::volume_unit(h);
  const simd::Spline16 S(h, vref);
  const __m512 zero = _mm512_setzero_ps(), two = _mm512_set1_ps(2.f), vr = _mm512_set1_ps(vref);
  for_each_group16(p, j, n, K, i0, i1, [&](int64_t k, int64_t i, int64_t l, int64_t m,
                                         const __m512* r) {
    __m512 dx[3], Xij[3], r2 = zero, pd = zero, R2 = zero;
    for (int a = 0; a < 3; ++a) {
      dx[a] = _mm512_sub_ps(r[a], simd::col(p, a, i));
      Xij[a] = _mm512_sub_ps(r[12 + a], simd::col(p, 12 + a, i));
      r2 = _mm512_fmadd_ps(dx[a], dx[a], r2);
      R2 = _mm512_fmadd_ps(Xij[a], Xij[a], R2);
    }
    for (int a = 0; a < 3; ++a) {
      __m512 pred = zero;
      for (int b = 0; b < 3; ++b)
        pred = _mm512_fmadd_ps(_mm512_add_ps(simd::col(p, 3 + 3 * a + b, i), r[3 + 3 * a + b]),
                               Xij[b], pred);
      pd = _mm512_fmadd_ps(pred, dx[a], pd);
    }
    const __mmask16 real = real_pairs(R2, m);
    const __mmask16 ok = _mm512_cmp_ps_mask(r2, zero, _CMP_GT_OQ) & real;
    const __m512 hw = hourglass_weight(p, S, vr, i, r, real, R2);
    const __m512 s = _mm512_maskz_mul_ps(ok, hw,
                                         _mm512_sub_ps(_mm512_maskz_div_ps(ok, pd, r2), two));
    for (int a = 0; a < 3; ++a)
      _mm512_store_ps(acc[a] + l, _mm512_fmadd_ps(s, dx[a], _mm512_load_ps(acc[a] + l)));
  });
  for (int64_t i = i0; i < i1; ++i)
    for (int a = 0; a < 3; ++a) f[i * 3 + a] = acc[a][i - i0];
}

void hourglass_energy_block16(const simd::Packed& p, const int32_t* __restrict j, float h,
                              float* __restrict s, float* __restrict Pi, int64_t n, int64_t K,
                              int64_t i0, int64_t i1) {
  alignas(64) float acc[3][kBlock] = {}, accP[9][kBlock] = {};
  const float vref = simd::volume_unit(h);
  const simd::Spline16 S(h, vref);
  const __m512 zero = _mm512_setzero_ps(), half = _mm512_set1_ps(0.5f), vr = _mm512_set1_ps(vref);
  for_each_group16(p, j, n, K, i0, i1, [&](int64_t k, int64_t i, int64_t l, int64_t m,
                                         const __m512* r) {
    __m512 Xij[3], R2 = zero;
    for (int b = 0; b < 3; ++b) {
      Xij[b] = _mm512_sub_ps(r[12 + b], simd::col(p, 12 + b, i));
      R2 = _mm512_fmadd_ps(Xij[b], Xij[b], R2);
    }
    const __m512 hw = hourglass_weight(p, S, vr, i, r, real_pairs(R2, m), R2);
    for (int a = 0; a < 3; ++a) {
      __m512 pred = zero;
      for (int b = 0; b < 3; ++b)
        pred = _mm512_fmadd_ps(_mm512_add_ps(simd::col(p, 3 + 3 * a + b, i), r[3 + 3 * a + b]),
                               Xij[b], pred);
      const __m512 dxa = _mm512_sub_ps(r[a], simd::col(p, a, i));
      const __m512 w = _mm512_mul_ps(hw, _mm512_fmsub_ps(half, pred, dxa));
      _mm512_store_ps(acc[a] + l, _mm512_add_ps(_mm512_load_ps(acc[a] + l), w));
      for (int b = 0; b < 3; ++b)
        _mm512_store_ps(accP[a * 3 + b] + l,
                        _mm512_fmadd_ps(w, Xij[b], _mm512_load_ps(accP[a * 3 + b] + l)));
    }
  });
  for (int64_t i = i0; i < i1; ++i) {
    for (int a = 0; a < 3; ++a) s[i * 3 + a] = acc[a][i - i0];
    for (int c = 0; c < 9; ++c) Pi[i * 9 + c] = accP[c][i - i0];
  }
}

// Row layout of the force loop: P L (0-8), X (9-11), V (12), as rows and columns. With
// c_ij = L_j gw_ij and g_ij = L_i gw_ij the force is a sum of pair terms,
//   f_i = V_i [P_i sum_j g_ij + sum_j P_j c_ij] = sum_j V_i V_j dW/dR / R (P_i L_i + P_j L_j) X_ij,
// each formed here from numbers that are the same from either end of the pair (V_i V_j, R, the
// sum P_i L_i + P_j L_j) and X_ij = -X_ji, so the pair's two terms are exactly opposite in
// float32 too and a free body's momentum changes only by the rounding of the per-particle sums
// (the stored c and g, rounded separately, do not have this property).
inline void pack_force(const simd::Packed& p, const float* P, const float* L, const float* X,
                       const float* V, float h, int64_t i0, int64_t i1) {
  const float inv_vref = 1.f / simd::volume_unit(h);
  for (int64_t i = i0; i < i1; ++i) {
    float r[13];
    const float *Pi = P + i * 9, *Li = L + i * 9;
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) {
        float s = 0;
        for (int c = 0; c < 3; ++c) s += Pi[a * 3 + c] * Li[c * 3 + b];
        r[a * 3 + b] = s;
      }
    for (int a = 0; a < 3; ++a) r[9 + a] = X[i * 3 + a];
    r[12] = V[i] * inv_vref;
    simd::pack_row(p, i, r, 13);
  }
}

void force_block16(const simd::Packed& p, const int32_t* __restrict j, float h,
                   float* __restrict f, int64_t n, int64_t K, int64_t i0, int64_t i1) {
  alignas(64) float acc[3][kBlock] = {};
  const float vref = simd::volume_unit(h);
  const simd::Spline16 S(h, vref);          // V_i V_j dW/dR in units of V_ref, restored below
  const __m512 zero = _mm512_setzero_ps();
  for_each_group16(p, j, n, K, i0, i1, [&](int64_t k, int64_t i, int64_t l, int64_t m,
                                         const __m512* r) {
    __m512 XX[3], R2 = zero;
    for (int a = 0; a < 3; ++a) {
      XX[a] = _mm512_sub_ps(simd::col(p, 9 + a, i), r[9 + a]);      // X_i - X_j
      R2 = _mm512_fmadd_ps(XX[a], XX[a], R2);
    }
    const __mmask16 ok = real_pairs(R2, m);
    __m512 dw, dw_r;
    simd::spline16(S, safe_r2(ok, R2), dw, dw_r, nullptr);
    const __m512 w = _mm512_maskz_mul_ps(ok, _mm512_mul_ps(simd::col(p, 12, i), r[12]), dw_r);
    for (int a = 0; a < 3; ++a) {
      __m512 t = zero;
      for (int b = 0; b < 3; ++b)
        t = _mm512_fmadd_ps(_mm512_add_ps(simd::col(p, a * 3 + b, i), r[a * 3 + b]), XX[b], t);
      _mm512_store_ps(acc[a] + l, _mm512_fmadd_ps(w, t, _mm512_load_ps(acc[a] + l)));
    }
  });
  for (int64_t i = i0; i < i1; ++i)
    for (int a = 0; a < 3; ++a) f[i * 3 + a] = vref * acc[a][i - i0];
}

// Row layout of the viscosity loop: x (0-2), v (3-5), m (6), X (7-9).
inline void pack_viscosity(const simd::Packed& p, const float* x, const float* v, const float* m,
                           const float* X, int64_t i0, int64_t i1) {
  for (int64_t i = i0; i < i1; ++i) {
    float r[10];
    for (int a = 0; a < 3; ++a) r[a] = x[i * 3 + a], r[3 + a] = v[i * 3 + a], r[7 + a] = X[i * 3 + a];
    r[6] = m[i];
    simd::pack_row(p, i, r, 10);
  }
}

void viscosity_block16(const simd::Packed& p, const int32_t* __restrict j, float h,
                       float* __restrict A, float* __restrict B, int64_t n, int64_t K,
                       int64_t i0, int64_t i1) {
  alignas(64) float accA[3][kBlock] = {}, accB[3][kBlock] = {};
  const simd::Spline16 S(h);
  const __m512 zero = _mm512_setzero_ps(), hv = _mm512_set1_ps(h),
               eps2 = _mm512_set1_ps(0.01f * h * h);
  for_each_group16(p, j, n, K, i0, i1, [&](int64_t k, int64_t i, int64_t l, int64_t m,
                                         const __m512* r) {
    __m512 xij[3], r2 = zero, vr = zero, R2 = zero;
    for (int a = 0; a < 3; ++a) {
      xij[a] = _mm512_sub_ps(simd::col(p, a, i), r[a]);
      r2 = _mm512_fmadd_ps(xij[a], xij[a], r2);
      vr = _mm512_fmadd_ps(_mm512_sub_ps(simd::col(p, 3 + a, i), r[3 + a]), xij[a], vr);
      const __m512 Xa = _mm512_sub_ps(simd::col(p, 7 + a, i), r[7 + a]);
      R2 = _mm512_fmadd_ps(Xa, Xa, R2);
    }
    const __mmask16 real = real_pairs(R2, m);
    __m512 dw, dw_r;
    simd::spline16(S, safe_r2(real, R2), dw, dw_r, nullptr);
    const __mmask16 on = _mm512_cmp_ps_mask(vr, zero, _CMP_LT_OQ) &
                         _mm512_cmp_ps_mask(r2, zero, _CMP_GT_OQ) & real;
    const __m512 mu = _mm512_div_ps(_mm512_mul_ps(hv, vr), _mm512_add_ps(r2, eps2));
    const __m512 w = _mm512_maskz_div_ps(on, _mm512_mul_ps(r[6], dw), _mm512_sqrt_ps(r2));
    const __m512 wm = _mm512_mul_ps(w, mu), wmm = _mm512_mul_ps(wm, mu);
    for (int a = 0; a < 3; ++a) {
      _mm512_store_ps(accA[a] + l, _mm512_fmadd_ps(wm, xij[a], _mm512_load_ps(accA[a] + l)));
      _mm512_store_ps(accB[a] + l, _mm512_fmadd_ps(wmm, xij[a], _mm512_load_ps(accB[a] + l)));
    }
  });
  for (int64_t i = i0; i < i1; ++i)
    for (int a = 0; a < 3; ++a) {
      A[i * 3 + a] = accA[a][i - i0];
      B[i * 3 + a] = accB[a][i - i0];
    }
}

// The packed loop where it applies (float32 in 3-D): pack(p, i0, i1) in parallel blocks, then
// body(p, i0, i1) over the blocks, and the call's status; nothing where it does not apply (the
// caller then runs the portable loop). pack and body take `const auto& p`, so their bodies are
// compiled for float32 only.
template <ffi::DataType DT, class Pack, class Body>
std::optional<ffi::Error> packed_call(ffi::ThreadPool& pool, int64_t n, int D, bool with_cols,
                                      Pack&& pack, Body&& body) {
  if constexpr (DT == ffi::F32) {
    if (D == 3) {
      simd::Packed p;
      if (!simd::packed(n, with_cols, p))
        return ffi::Error(ffi::ErrorCode::kResourceExhausted,
                          "jsph: no memory for the packed rows");
      parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) { pack(p, i0, i1); });
      simd::zero_tail(p, n);
      parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) { body(p, i0, i1); });
      return ffi::Error::Success();
    }
  }
  return std::nullopt;
}
#endif

// Shapes: x (n, D); j (K, n). D is taken from the last axis of x.
ffi::Error Dims(ffi::AnyBuffer::Dimensions xd, ffi::AnyBuffer::Dimensions jd, int64_t& n,
                int64_t& K, int& D) {
  if (xd.size() != 2 || jd.size() != 2) return ffi::Error::InvalidArgument("jsph: bad ranks");
  n = xd[0];
  D = int(xd[1]);
  K = jd[0];
  if (jd[1] != n) return ffi::Error::InvalidArgument("jsph: j must be (K, n)");
  if (D != 2 && D != 3) return ffi::Error::InvalidArgument("jsph: dimension must be 2 or 3");
  return ffi::Error::Success();
}

// The pair ops' arguments: the arrays of the pure-JAX function of jsph.sph (which the portable
// loops read), then the reference geometry the packed loops recompute the pair weights from
// (X, V and L, with the attribute h).
template <ffi::DataType DT>
ffi::Error GradImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<ffi::S32> j,
                    ffi::Buffer<DT> g, ffi::Buffer<DT> X, ffi::Buffer<DT> vol, ffi::Buffer<DT> L,
                    double h, ffi::ResultBuffer<DT> F) {
  using T = ffi::NativeType<DT>;
  int64_t n, K;
  int D;
  if (auto e = Dims(x.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  const T *px = x.typed_data(), *pg = g.typed_data();
  const int32_t* pj = j.typed_data();
  T* pF = F->typed_data();
#if defined(__AVX512F__)
  if (auto e = packed_call<DT>(
          pool, n, D, true,
          [&](const auto& p, int64_t i0, int64_t i1) {
            pack_grad(p, px, X.typed_data(), vol.typed_data(), T(h), nullptr, nullptr, i0, i1);
          },
          [&](const auto& p, int64_t i0, int64_t i1) {
            grad_block16<false>(p, pj, L.typed_data(), T(h), pF, nullptr, nullptr, n, K, i0, i1);
          }))
    return *e;
#endif
  parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
    by_dim(D, [&](auto d) { grad_block<T, d.value>(px, pj, pg, pF, n, K, i0, i1); });
  });
  return ffi::Error::Success();
}

// F and the viscosity sums in one pass where the packed loops run, else the two portable loops.
template <ffi::DataType DT>
ffi::Error GradViscosityImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v,
                             ffi::Buffer<DT> m, ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> g,
                             ffi::Buffer<DT> dwdr, ffi::Buffer<DT> X, ffi::Buffer<DT> vol,
                             ffi::Buffer<DT> L, double h, ffi::ResultBuffer<DT> F,
                             ffi::ResultBuffer<DT> A, ffi::ResultBuffer<DT> B) {
  using T = ffi::NativeType<DT>;
  int64_t n, K;
  int D;
  if (auto e = Dims(x.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  const T *px = x.typed_data(), *pv = v.typed_data(), *pm = m.typed_data(),
          *pg = g.typed_data(), *pw = dwdr.typed_data();
  const int32_t* pj = j.typed_data();
  T *pF = F->typed_data(), *pA = A->typed_data(), *pB = B->typed_data();
#if defined(__AVX512F__)
  if (auto e = packed_call<DT>(
          pool, n, D, true,
          [&](const auto& p, int64_t i0, int64_t i1) {
            pack_grad(p, px, X.typed_data(), vol.typed_data(), T(h), pv, pm, i0, i1);
          },
          [&](const auto& p, int64_t i0, int64_t i1) {
            grad_block16<true>(p, pj, L.typed_data(), T(h), pF, pA, pB, n, K, i0, i1);
          }))
    return *e;
#endif
  parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
    by_dim(D, [&](auto d) {
      grad_block<T, d.value>(px, pj, pg, pF, n, K, i0, i1);
      viscosity_block<T, d.value>(px, pv, pm, pj, pw, T(h), pA, pB, n, K, i0, i1);
    });
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error ForceImpl(ffi::ThreadPool pool, ffi::Buffer<DT> P, ffi::Buffer<ffi::S32> j,
                     ffi::Buffer<DT> c, ffi::Buffer<DT> gsum, ffi::Buffer<DT> vol,
                     ffi::Buffer<DT> X, ffi::Buffer<DT> L, double h, ffi::ResultBuffer<DT> f) {
  using T = ffi::NativeType<DT>;
  int64_t n, K;
  int D;
  if (auto e = Dims(gsum.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  const T *pP = P.typed_data(), *pc = c.typed_data(), *ps = gsum.typed_data(),
          *pv = vol.typed_data();
  const int32_t* pj = j.typed_data();
  T* pf = f->typed_data();
#if defined(__AVX512F__)
  if (auto e = packed_call<DT>(
          pool, n, D, true,
          [&](const auto& p, int64_t i0, int64_t i1) {
            pack_force(p, pP, L.typed_data(), X.typed_data(), pv, T(h), i0, i1);
          },
          [&](const auto& p, int64_t i0, int64_t i1) {
            force_block16(p, pj, T(h), pf, n, K, i0, i1);
          }))
    return *e;
#endif
  parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
    by_dim(D, [&](auto d) { force_block<T, d.value>(pP, pj, pc, ps, pv, pf, n, K, i0, i1); });
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error HourglassImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> F,
                         ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> X, ffi::Buffer<DT> hg,
                         ffi::Buffer<DT> vol, double h, ffi::ResultBuffer<DT> f) {
  using T = ffi::NativeType<DT>;
  int64_t n, K;
  int D;
  if (auto e = Dims(x.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  const T *px = x.typed_data(), *pF = F.typed_data(), *pX = X.typed_data(),
          *ph = hg.typed_data();
  const int32_t* pj = j.typed_data();
  T* pf = f->typed_data();
#if defined(__AVX512F__)
  if (auto e = packed_call<DT>(
          pool, n, D, true,
          [&](const auto& p, int64_t i0, int64_t i1) {
            pack_hourglass(p, px, pF, pX, vol.typed_data(), T(h), i0, i1);
          },
          [&](const auto& p, int64_t i0, int64_t i1) {
            hourglass_block16(p, pj, T(h), pf, n, K, i0, i1);
          }))
    return *e;
#endif
  parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
    by_dim(D, [&](auto d) { hourglass_block<T, d.value>(px, pF, pj, pX, ph, pf, n, K, i0, i1); });
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error HourglassEnergyImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> F,
                               ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> X, ffi::Buffer<DT> hg,
                               ffi::Buffer<DT> vol, double h, ffi::ResultBuffer<DT> s,
                               ffi::ResultBuffer<DT> Pi) {
  using T = ffi::NativeType<DT>;
  int64_t n, K;
  int D;
  if (auto e = Dims(x.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  const T *px = x.typed_data(), *pF = F.typed_data(), *pX = X.typed_data(),
          *ph = hg.typed_data();
  const int32_t* pj = j.typed_data();
  T *ps = s->typed_data(), *pP = Pi->typed_data();
#if defined(__AVX512F__)
  if (auto e = packed_call<DT>(
          pool, n, D, true,
          [&](const auto& p, int64_t i0, int64_t i1) {
            pack_hourglass(p, px, pF, pX, vol.typed_data(), T(h), i0, i1);
          },
          [&](const auto& p, int64_t i0, int64_t i1) {
            hourglass_energy_block16(p, pj, T(h), ps, pP, n, K, i0, i1);
          }))
    return *e;
#endif
  parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
    by_dim(D, [&](auto d) {
      hourglass_energy_block<T, d.value>(px, pF, pj, pX, ph, ps, pP, n, K, i0, i1);
    });
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error ViscosityImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v,
                         ffi::Buffer<DT> m, ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> dwdr,
                         ffi::Buffer<DT> X, double h, ffi::ResultBuffer<DT> A,
                         ffi::ResultBuffer<DT> B) {
  using T = ffi::NativeType<DT>;
  int64_t n, K;
  int D;
  if (auto e = Dims(x.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  const T *px = x.typed_data(), *pv = v.typed_data(), *pm = m.typed_data(),
          *pw = dwdr.typed_data();
  const int32_t* pj = j.typed_data();
  T *pA = A->typed_data(), *pB = B->typed_data();
#if defined(__AVX512F__)
  if (auto e = packed_call<DT>(
          pool, n, D, true,
          [&](const auto& p, int64_t i0, int64_t i1) {
            pack_viscosity(p, px, pv, pm, X.typed_data(), i0, i1);
          },
          [&](const auto& p, int64_t i0, int64_t i1) {
            viscosity_block16(p, pj, T(h), pA, pB, n, K, i0, i1);
          }))
    return *e;
#endif
  parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
    by_dim(D, [&](auto d) {
      viscosity_block<T, d.value>(px, pv, pm, pj, pw, T(h), pA, pB, n, K, i0, i1);
    });
  });
  return ffi::Error::Success();
}

// The contact solve of jsph.contact (see `_jacobi` there for the formulas): Jacobi sweeps, every
// constraint re-solved from the same velocities with its own impulse removed, then all applied.
template <typename T, int D>
void jacobi(T* __restrict vs, const int32_t* __restrict a, const int32_t* __restrict b,
            const T* __restrict nrm, const T* __restrict ulo, const T* __restrict uhi,
            const T* __restrict cap, const T* __restrict ws, const T* __restrict wt,
            const int32_t* __restrict ok, const T* __restrict ims, T vref, int64_t ns,
            int64_t ka, double tol, int64_t iters, T* __restrict P, T* res, int32_t* it) {
  std::vector<T> dP(ka, T(0));
  std::vector<int64_t> list;
  for (int64_t k = 0; k < ka; ++k)
    if (ok[k] && a[k] < ns && b[k] < ns) list.push_back(k);
  for (int64_t k = 0; k < ka; ++k) P[k] = 0;
  *res = 0;
  *it = 0;
  for (int64_t sweep = 0; sweep < iters; ++sweep) {
    T rmax = 0;
    for (int64_t k : list) {
      const T* va = vs + int64_t(a[k]) * D;
      const T* vb = vs + int64_t(b[k]) * D;
      T u = 0;
      for (int c = 0; c < D; ++c) u += nrm[k * D + c] * (va[c] - vb[c]);
      const T ub = u - P[k] * ws[k];
      const T push = std::max(ulo[k] - ub, T(0)) / ws[k];
      const T pull = std::min(std::max(ub - uhi[k], T(0)) / ws[k], cap[k]);
      dP[k] = (push - pull) - P[k];
      rmax = std::max(rmax, std::abs(dP[k]) * wt[k]);
    }
    for (int64_t k : list) {
      const T f = dP[k];
      P[k] += f;
      T* va = vs + int64_t(a[k]) * D;
      T* vb = vs + int64_t(b[k]) * D;
      for (int c = 0; c < D; ++c) {
        va[c] += ims[a[k]] * f * nrm[k * D + c];
        vb[c] -= ims[b[k]] * f * nrm[k * D + c];
      }
    }
    const T r_now = rmax / vref;
    *res = r_now;
    *it = int32_t(sweep + 1);
    if (r_now < T(tol)) break;
  }
}

template <ffi::DataType DT>
ffi::Error JacobiImpl(ffi::Buffer<DT> vs, ffi::Buffer<ffi::S32> a, ffi::Buffer<ffi::S32> b,
                      ffi::Buffer<DT> nrm, ffi::Buffer<DT> ulo, ffi::Buffer<DT> uhi,
                      ffi::Buffer<DT> cap, ffi::Buffer<DT> ws, ffi::Buffer<DT> wt,
                      ffi::Buffer<ffi::S32> ok, ffi::Buffer<DT> ims, ffi::Buffer<DT> vref,
                      double tol, int64_t iters, ffi::ResultBuffer<DT> vs_out,
                      ffi::ResultBuffer<DT> P, ffi::ResultBuffer<DT> res,
                      ffi::ResultBuffer<ffi::S32> it) {
  using T = ffi::NativeType<DT>;
  auto vd = vs.dimensions();
  if (vd.size() != 2 || (vd[1] != 2 && vd[1] != 3))
    return ffi::Error::InvalidArgument("jsph_jacobi: vs must be (n_s, 2 or 3)");
  const int64_t ns = vd[0], ka = a.element_count();
  T* v = vs_out->typed_data();
  std::copy(vs.typed_data(), vs.typed_data() + ns * vd[1], v);
  const T vr = vref.typed_data()[0];
  by_dim(int(vd[1]), [&](auto d) {
    jacobi<T, d.value>(v, a.typed_data(), b.typed_data(), nrm.typed_data(), ulo.typed_data(),
                       uhi.typed_data(), cap.typed_data(), ws.typed_data(), wt.typed_data(),
                       ok.typed_data(), ims.typed_data(), vr, ns, ka, tol, iters,
                       P->typed_data(), res->typed_data(), it->typed_data());
  });
  return ffi::Error::Success();
}

}  // namespace

#define JSPH_HANDLERS(SUFFIX, DT)                                                             \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphGrad##SUFFIX, GradImpl<DT>,                               \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphGradViscosity##SUFFIX, GradViscosityImpl<DT>,             \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphForce##SUFFIX, ForceImpl<DT>,                             \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphHourglass##SUFFIX, HourglassImpl<DT>,                     \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphHourglassEnergy##SUFFIX, HourglassEnergyImpl<DT>,         \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphViscosity##SUFFIX, ViscosityImpl<DT>,                     \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphJacobi##SUFFIX, JacobiImpl<DT>,                          \
                                ffi::Ffi::Bind()                                              \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("tol")                                      \
                                    .Attr<int64_t>("iters")                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<ffi::S32>>());

JSPH_HANDLERS(F32, ffi::F32)
JSPH_HANDLERS(F64, ffi::F64)
