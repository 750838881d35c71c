// Native CPU pair loops of jsph.physics.sph, as XLA FFI custom calls (see jsph/native/).
//
// Why: XLA's CPU backend compiles the slot loops of jsph.physics.sph into one elementwise kernel per
// output component and recomputes the pair arithmetic in each of them (measured: the hourglass
// term ran 3 x 219 arithmetic ops per 4 slots where 230 are needed), and its gathers materialise
// every neighbour row. Here each pair is computed once, its neighbour row is read once, and the
// particles are split into blocks over XLA's own intra-op thread pool.
//
// Same formulas as the pure-JAX functions of jsph.physics.sph (which stay the reference and give the
// derivatives): slot-major pair data (K, n, ...), empty slots point at the particle itself with
// zero weights, so they add exactly nothing. The portable loops read the same stored pair
// weights (g, c, hg, dwdr) as the JAX functions and differ from them only by the order of
// floating-point additions; the packed float32 loops recompute those weights from the reference
// geometry (X, V, L, h: every op gets it after the JAX function's arrays) and agree to float32
// rounding (see "The packed loops do not read the stored per-pair weights" in native_packed.h).
//
//   jsph_grad       F_i = sum_k (x_j - x_i) (x) g_ki                         (n, d, d)
//   jsph_grad_viscosity  F and the viscosity sums A, B below in one pass (packed loops; the
//                   portable path runs the two loops)
//   jsph_force      f_i = V_i [P_i gsum_i + sum_k P_j c_ki]                   (n, d)
//   jsph_hourglass  f_i = sum_k hg_ki (((F_i + F_j) X_ij) . dx / |dx|^2 - 2) dx,  dx = x_j - x_i,
//                   X_ij = X_j - X_i from the reference positions (cheaper than reading it)
//   jsph_hourglass_energy  s_i = sum_k hg_ki delta_ki,  Pi_i = sum_k hg_ki delta_ki (x) X_ij,
//                   delta = 1/2 (F_i + F_j) X_ij - x_ij (the energy-form hourglass control)
//   jsph_viscosity  A_i = sum_k [v.x < 0] m_j dwdr_ki mu x^,  B_i = the same with mu^2,
//                   mu = h v_ij.x_ij / (|x_ij|^2 + 0.01 h^2),  x_ij = x_i - x_j, v_ij = v_i - v_j
//   (float32 in 3-D on a CPU with AVX-512 or AVX2+FMA, chosen at run time: grad,
//   grad_viscosity, force, hourglass, hourglass_energy and viscosity read the neighbours' values
//   from packed 64-byte rows, see native_simd.h and native_packed.h; force and hourglass_energy
//   take vmap's batch axes, and the members on one reference share a packed pass, kDir at a time)
//   jsph_hourglass_energy_ref_jvp  the tangent of jsph_hourglass_energy in the reference data
//                   (dX, dhg): a traced reference update (portable loop, reads stored hg)
//   jsph_hourglass_energy_geo_jvp  the same tangent in (dX, dV) on the packed loops, whose
//                   weights are recomputed from X and V: their tangents formed, not read
//   jsph_hourglass_energy_tangent  the whole tangent, in (dx, dF) and (dX, dV), in one packed pass
//   jsph_grad_weights_jvp, jsph_viscosity_weights_jvp, jsph_grad_viscosity_weights_jvp,
//   jsph_force_weights_jvp  the tangents of F, the viscosity sums (and F with them) and the force
//                   in their pair weights (and V) after a traced reference update (portable)
//   jsph_grad_geo_jvp, jsph_grad_viscosity_geo_jvp, jsph_force_geo_jvp  the same tangents on the
//                   packed loops, in (dX, dV, dL): the recomputed weights' tangents formed in the
//                   loop, with the spline's second derivative for the slope's
//   jsph_grad_tangent, jsph_grad_viscosity_tangent  the whole tangent of F (+ viscosity), in
//                   (dx, dv) and (dX, dV, dL), in one packed pass
//   (the tangent ops take every direction and sweep member of a vmap in one call: TangentBatch;
//   the directions of one primal share one pass over the pairs, kDir at a time)
//   jsph_viscosity_jvp, jsph_grad_viscosity_jvp  the tangents of jsph_viscosity (and of F) in
//                   directions (dx, dv), several directions per call (viscosity_jvp_block;
//                   float32 3-D: grad_viscosity_jvp_block16 on packed rows, up to kDir
//                   directions per pass)
//   jsph_jacobi     the projected Jacobi sweeps of the contact solve (jsph.physics.contact.solve._jacobi): on
//                   the compacted list of engaged constraints, until the relative residual is
//                   below tol or after `iters` sweeps. Serial: a few hundred constraints.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <optional>
#include <string>
#include <vector>

#include "native_batch.h"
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

using jsph::kDir;

// The tangent of hourglass_energy_block in the reference data (X, hg), for a traced reference
// update: with delta = 1/2 (F_i + F_j) X_ij - x_ij and ddelta = 1/2 (F_i + F_j) dX_ij,
//   ds_i  = sum_k dhg delta + hg ddelta,
//   dPi_i = sum_k dhg delta (x) X_ij + hg (ddelta (x) X_ij + delta (x) dX_ij).
// nt <= kDir directions (dX, dhg, ds, dPi one pointer each) in one pass: the pair's own numbers
// (F_i + F_j, X_ij, delta) are formed once for all of them.
template <typename T, int D>
void hourglass_energy_ref_jvp_block(const T* __restrict x, const T* __restrict F,
                                    const int32_t* __restrict j, const T* __restrict X,
                                    const T* __restrict hg, const T* const* dX,
                                    const T* const* dhg, T* const* ds, T* const* dPi, int nt,
                                    int64_t n, int64_t K, int64_t i0, int64_t i1) {
  T acc[kDir][D][kBlock] = {}, accP[kDir][D * D][kBlock] = {};
  // per slot, the block's pairs: X_ij, F_i + F_j, delta
  T Xs[D][kBlock], Fs[D * D][kBlock], dl[D][kBlock];
  const int64_t Kb = block_slots(j, n, K, i0, i1), nb = i1 - i0;
  for (int64_t k = 0; k < Kb; ++k) {
    const int32_t* jk = j + k * n;
    const T* hk = hg + k * n + i0;
    for (int64_t i = i0; i < i1; ++i) {
      const int64_t jj = jk[i], l = i - i0;
      const T* Fi = F + i * D * D;
      const T* Fj = F + jj * D * D;
      for (int b = 0; b < D; ++b) Xs[b][l] = X[jj * D + b] - X[i * D + b];
      for (int a = 0; a < D; ++a) {
        T pred = 0;
        for (int b = 0; b < D; ++b) {
          Fs[a * D + b][l] = Fi[a * D + b] + Fj[a * D + b];
          pred += Fs[a * D + b][l] * Xs[b][l];
        }
        dl[a][l] = T(0.5) * pred - (x[jj * D + a] - x[i * D + a]);
      }
    }
    // the directions, each one pass over the block
    for (int t = 0; t < nt; ++t) {
      const T* dh = dhg[t] + k * n + i0;
      const T* dXt = dX[t];
      for (int64_t l = 0; l < nb; ++l) {
        const int64_t i = i0 + l, jj = jk[i];
        T dXij[D];
        for (int b = 0; b < D; ++b) dXij[b] = dXt[jj * D + b] - dXt[i * D + b];
        for (int a = 0; a < D; ++a) {
          T dpred = 0;
          for (int b = 0; b < D; ++b) dpred += Fs[a * D + b][l] * dXij[b];
          const T w = dh[l] * dl[a][l] + hk[l] * T(0.5) * dpred, hdelta = hk[l] * dl[a][l];
          acc[t][a][l] += w;
          for (int b = 0; b < D; ++b)
            accP[t][a * D + b][l] += w * Xs[b][l] + hdelta * dXij[b];
        }
      }
    }
  }
  for (int t = 0; t < nt; ++t)
    for (int64_t i = i0; i < i1; ++i) {
      for (int a = 0; a < D; ++a) ds[t][i * D + a] = acc[t][a][i - i0];
      for (int c = 0; c < D * D; ++c) dPi[t][i * D * D + c] = accP[t][c][i - i0];
    }
}

// The pair quantities both portable viscosity loops read: x_ij = x_i - x_j, v_ij = v_i - v_j,
// r^2 = |x_ij|^2, v_ij.x_ij, and whether the pair acts (approaching, distinct positions).
template <typename T, int D>
inline bool viscosity_pair(const T* __restrict x, const T* __restrict v, int64_t i, int64_t jj,
                           T* xij, T* vij, T& r2, T& vr) {
  r2 = 0;
  vr = 0;
  for (int a = 0; a < D; ++a) {
    xij[a] = x[i * D + a] - x[jj * D + a];
    vij[a] = v[i * D + a] - v[jj * D + a];
    r2 += xij[a] * xij[a];
    vr += vij[a] * xij[a];
  }
  return (vr < 0) && (r2 > 0);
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
      T xij[D], vij[D], r2, vr;
      const bool on = viscosity_pair<T, D>(x, v, i, jj, xij, vij, r2, vr);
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


// The tangent of the viscosity sums (and with kGrad of F) in the directions (dx, dv): per pair,
// with e = x_ij / r, P = r^2 + 0.01 h^2, mu = h v_ij.x_ij / P and c = [v_ij.x_ij < 0] m_j dwdr,
//   d(r^2) = 2 x_ij.dx_ij,  d(vr) = dv_ij.x_ij + v_ij.dx_ij,  dmu = (h d(vr) - mu d(r^2)) / P,
//   de = (dx_ij - e (e.dx_ij)) / r,
//   dA += c (dmu e + mu de),  dB += c (2 mu dmu e + mu^2 de),  dF += (dx_j - dx_i) (x) g,
// the derivative of the pure-JAX `_viscosity_sums` (and `_grad_sum`) away from the switch
// v_ij.x_ij = 0, where the pure function's derivative is that of its branch too. m and the
// reference weights are fixed data (their tangents are zero; `sph` falls back to the pure rule
// otherwise). The pair's own quantities are computed once for all nt directions of the call:
// dx, dv and the outputs hold nt directions at a stride of n D (tangent batch, `TangentBatch`).
template <typename T, int D, bool kGrad>
void viscosity_jvp_block(const T* __restrict x, const T* __restrict v, const T* __restrict m,
                         const int32_t* __restrict j, const T* __restrict g,
                         const T* __restrict dwdr, const T* const* dx, const T* const* dv,
                         T h, T* const* dF, T* const* dA, T* const* dB, int nt, int64_t n,
                         int64_t K, int64_t i0, int64_t i1) {
  T accA[kDir][D][kBlock] = {}, accB[kDir][D][kBlock] = {};
  T accF[kGrad ? kDir : 1][kGrad ? D * D : 1][kBlock] = {};
  const T eps2 = T(0.01) * h * h;
  const int64_t Kb = block_slots(j, n, K, i0, i1);
  for (int64_t k = 0; k < Kb; ++k) {
    const int32_t* jk = j + k * n;
    const T* wk = dwdr + k * n;
    const T* gk = kGrad ? g + k * n * D : nullptr;
    for (int64_t i = i0; i < i1; ++i) {
      const int64_t jj = jk[i], l = i - i0;
      T xij[D], vij[D], r2, vr;
      const bool on = viscosity_pair<T, D>(x, v, i, jj, xij, vij, r2, vr);
      const T P = r2 + eps2, mu = h * vr / P;
      const T s = T(1) / std::sqrt(on ? r2 : T(1));
      const T c = on ? m[jj] * wk[i] : T(0);
      T e[D];
      for (int a = 0; a < D; ++a) e[a] = xij[a] * s;
      for (int t = 0; t < nt; ++t) {
        T dxij[D], dr2 = 0, dvr = 0, edx = 0;
        for (int a = 0; a < D; ++a) {
          dxij[a] = dx[t][i * D + a] - dx[t][jj * D + a];
          const T dvij = dv[t][i * D + a] - dv[t][jj * D + a];
          dr2 += T(2) * xij[a] * dxij[a];
          dvr += dvij * xij[a] + vij[a] * dxij[a];
          edx += e[a] * dxij[a];
        }
        const T dmu = (h * dvr - mu * dr2) / P;
        for (int a = 0; a < D; ++a) {
          const T de = (dxij[a] - e[a] * edx) * s;
          accA[t][a][l] += c * (dmu * e[a] + mu * de);
          accB[t][a][l] += c * (T(2) * mu * dmu * e[a] + mu * mu * de);
        }
        if constexpr (kGrad)
          for (int a = 0; a < D; ++a)
            for (int b = 0; b < D; ++b) accF[t][a * D + b][l] += -dxij[a] * gk[i * D + b];
      }
    }
  }
  for (int t = 0; t < nt; ++t)
    for (int64_t i = i0; i < i1; ++i) {
      for (int a = 0; a < D; ++a) {
        dA[t][i * D + a] = accA[t][a][i - i0];
        dB[t][i * D + a] = accB[t][a][i - i0];
      }
      if constexpr (kGrad)
        for (int ab = 0; ab < D * D; ++ab) dF[t][i * D * D + ab] = accF[t][ab][i - i0];
    }
}

// The tangent of the viscosity sums (and with kGrad of F) in the stored pair weights (dwdr, and
// g), in which they are linear: the sums of viscosity_block (and grad_block) on the weights'
// tangents, per pair
//   dA += [on] m_j ddwdr mu x_ij / r,  dB += the same with mu^2,  dF += (x_j - x_i) (x) dg.
// nt <= kDir directions in one pass over the pairs: the pair's viscosity quantities (the
// switch, mu, m_j / r) are formed once for all of them, and F's and the viscosity's sums share
// the pass (the primal's portable path runs two loops).
template <typename T, int D, bool kGrad>
void viscosity_weights_jvp_block(const T* __restrict x, const T* __restrict v,
                                 const T* __restrict m, const int32_t* __restrict j,
                                 const T* const* dg, const T* const* dw, T h, T* const* dF,
                                 T* const* dA, T* const* dB, int nt, int64_t n, int64_t K,
                                 int64_t i0, int64_t i1) {
  T accA[kDir][D][kBlock] = {}, accB[kDir][D][kBlock] = {};
  T accF[kGrad ? kDir : 1][kGrad ? D * D : 1][kBlock] = {};
  // per slot, the block's pairs: x_ij, and [on] m_j mu / r, [on] m_j mu^2 / r
  T xs[D][kBlock], s1[kBlock], s2[kBlock];
  const T eps2 = T(0.01) * h * h;
  const int64_t Kb = block_slots(j, n, K, i0, i1), nb = i1 - i0;
  for (int64_t k = 0; k < Kb; ++k) {
    const int32_t* jk = j + k * n;
    for (int64_t i = i0; i < i1; ++i) {
      const int64_t jj = jk[i], l = i - i0;
      T xij[D], vij[D], r2, vr;
      const bool on = viscosity_pair<T, D>(x, v, i, jj, xij, vij, r2, vr);
      const T mu = h * vr / (r2 + eps2);
      const T c = on ? m[jj] / std::sqrt(r2) : T(0);
      for (int a = 0; a < D; ++a) xs[a][l] = xij[a];
      s1[l] = c * mu;
      s2[l] = c * mu * mu;
    }
    // the directions, each a contiguous pass over the block (vectorised over particles)
    for (int t = 0; t < nt; ++t) {
      const T* wk = dw[t] + k * n + i0;
      for (int a = 0; a < D; ++a)
        for (int64_t l = 0; l < nb; ++l) {
          accA[t][a][l] += wk[l] * s1[l] * xs[a][l];
          accB[t][a][l] += wk[l] * s2[l] * xs[a][l];
        }
      if constexpr (kGrad) {
        const T* gk = dg[t] + (k * n + i0) * D;
        for (int a = 0; a < D; ++a)
          for (int b = 0; b < D; ++b)
            for (int64_t l = 0; l < nb; ++l) accF[t][a * D + b][l] -= xs[a][l] * gk[l * D + b];
      }
    }
  }
  for (int t = 0; t < nt; ++t)
    for (int64_t i = i0; i < i1; ++i) {
      for (int a = 0; a < D; ++a) {
        dA[t][i * D + a] = accA[t][a][i - i0];
        dB[t][i * D + a] = accB[t][a][i - i0];
      }
      if constexpr (kGrad)
        for (int ab = 0; ab < D * D; ++ab) dF[t][i * D * D + ab] = accF[t][ab][i - i0];
    }
}

// The tangent of F in its stored pair weights g, in which it is linear: grad_block on the
// weights' tangents, nt <= kDir directions in one pass (x_j - x_i formed once for them all).
template <typename T, int D>
void grad_weights_jvp_block(const T* __restrict x, const int32_t* __restrict j,
                            const T* const* dg, T* const* dF, int nt, int64_t n, int64_t K,
                            int64_t i0, int64_t i1) {
  T acc[kDir][D * D][kBlock] = {};
  T xs[D][kBlock];                      // per slot, the block's x_j - x_i
  const int64_t Kb = block_slots(j, n, K, i0, i1), nb = i1 - i0;
  for (int64_t k = 0; k < Kb; ++k) {
    const int32_t* jk = j + k * n;
    for (int64_t l = 0; l < nb; ++l) {
      const int64_t i = i0 + l, jj = jk[i];
      for (int a = 0; a < D; ++a) xs[a][l] = x[jj * D + a] - x[i * D + a];
    }
    for (int t = 0; t < nt; ++t) {
      const T* gk = dg[t] + (k * n + i0) * D;
      for (int a = 0; a < D; ++a)
        for (int b = 0; b < D; ++b)
          for (int64_t l = 0; l < nb; ++l) acc[t][a * D + b][l] += xs[a][l] * gk[l * D + b];
    }
  }
  for (int t = 0; t < nt; ++t)
    for (int64_t i = i0; i < i1; ++i)
      for (int ab = 0; ab < D * D; ++ab) dF[t][i * D * D + ab] = acc[t][ab][i - i0];
}

// The tangent of the internal force in its pair weights and volumes (c, gsum, V), in which
// f_i = V_i [P_i gsum_i + sum_k P_j c_ki] is bilinear:
//   df_i = dV_i [P_i gsum_i + sum_k P_j c_ki] + V_i [P_i dgsum_i + sum_k P_j dc_ki].
// nt <= kDir directions in one pass; P_j is read once per pair for the primal sum and them all.
template <typename T, int D>
void force_weights_jvp_block(const T* __restrict P, const int32_t* __restrict j,
                             const T* __restrict c, const T* __restrict gsum,
                             const T* __restrict vol, const T* const* dc, const T* const* dgsum,
                             const T* const* dvol, T* const* df, int nt, int64_t n, int64_t K,
                             int64_t i0, int64_t i1) {
  T acc0[D][kBlock] = {}, acc[kDir][D][kBlock] = {};
  T Ps[D * D][kBlock];                  // per slot, the block's neighbours' P_j
  const int64_t Kb = block_slots(j, n, K, i0, i1), nb = i1 - i0;
  for (int64_t k = 0; k < Kb; ++k) {
    const int32_t* jk = j + k * n;
    const T* ck = c + (k * n + i0) * D;
    for (int64_t l = 0; l < nb; ++l) {
      const T* Pj = P + int64_t(jk[i0 + l]) * D * D;
      for (int ab = 0; ab < D * D; ++ab) Ps[ab][l] = Pj[ab];
      for (int a = 0; a < D; ++a) {
        T s = 0;
        for (int b = 0; b < D; ++b) s += Ps[a * D + b][l] * ck[l * D + b];
        acc0[a][l] += s;
      }
    }
    for (int t = 0; t < nt; ++t) {
      const T* dck = dc[t] + (k * n + i0) * D;
      for (int64_t l = 0; l < nb; ++l)
        for (int a = 0; a < D; ++a) {
          T s = 0;
          for (int b = 0; b < D; ++b) s += Ps[a * D + b][l] * dck[l * D + b];
          acc[t][a][l] += s;
        }
    }
  }
  for (int64_t i = i0; i < i1; ++i) {
    const T* Pi = P + i * D * D;
    const int64_t l = i - i0;
    T f0[D];
    for (int a = 0; a < D; ++a) {
      T own = 0;
      for (int b = 0; b < D; ++b) own += Pi[a * D + b] * gsum[i * D + b];
      f0[a] = own + acc0[a][l];
    }
    for (int t = 0; t < nt; ++t)
      for (int a = 0; a < D; ++a) {
        T own = 0;
        for (int b = 0; b < D; ++b) own += Pi[a * D + b] * dgsum[t][i * D + b];
        df[t][i * D + a] = dvol[t][i] * f0[a] + vol[i] * (own + acc[t][a][l]);
      }
  }
}
}  // namespace

// The packed loops of native_packed.h, once per ISA, each in its own target region and namespace
// (native_simd.h says how the variant is chosen at run time).
#if JSPH_SIMD_X86
JSPH_SIMD_BEGIN(JSPH_SIMD_TARGET_AVX512)
#define JSPH_SIMD_NS avx512
#define JSPH_SIMD_ISA_AVX512
#include "native_simd.h"
#include "native_packed.h"
#undef JSPH_SIMD_ISA_AVX512
#undef JSPH_SIMD_NS
JSPH_SIMD_END

JSPH_SIMD_BEGIN(JSPH_SIMD_TARGET_AVX2)
#define JSPH_SIMD_NS avx2
#define JSPH_SIMD_ISA_AVX2
#include "native_simd.h"
#include "native_packed.h"
#undef JSPH_SIMD_ISA_AVX2
#undef JSPH_SIMD_NS
JSPH_SIMD_END
#endif

namespace {

namespace simd = jsph::simd;
using jsph::by_count;
using jsph::direction_chunks;
using jsph::tangent_layout;
using jsph::TangentBatch;

// run(impl) with impl the packed variant of this CPU (simd::<isa>::Loops), or nullopt where none
// runs (float64, 2-D, a CPU without AVX2): the caller then runs the portable loop. run takes
// `auto impl`, so its body is compiled for float32 only.
template <ffi::DataType DT, class Run>
std::optional<ffi::Error> packed_variant(int D, Run&& run) {
  if constexpr (DT == ffi::F32) {
#if JSPH_SIMD_X86
    if (D == 3) switch (simd::isa()) {
        case simd::Isa::kAvx512: return run(simd::avx512::Loops{});
        case simd::Isa::kAvx2: return run(simd::avx2::Loops{});
        case simd::Isa::kPortable: break;
      }
#endif
  }
  return std::nullopt;
}

ffi::Error no_packed_memory() {
  return ffi::Error(ffi::ErrorCode::kResourceExhausted, "jsph: no memory for the packed rows");
}

// The packed loop where it applies (packed_variant): pack(impl, p, i0, i1) in parallel blocks,
// then body(impl, p, i0, i1) over the blocks, and the call's status; nothing where it does not
// apply (the caller then runs the portable loop). pack and body take `auto impl, const auto& p`.
template <ffi::DataType DT, class Pack, class Body>
std::optional<ffi::Error> packed_call(ffi::ThreadPool& pool, int64_t n, int D, bool with_cols,
                                      Pack&& pack, Body&& body) {
  return packed_variant<DT>(D, [&](auto impl) -> ffi::Error {
    simd::Packed p;
    if (!simd::packed(n, with_cols, p)) return no_packed_memory();
    parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) { pack(impl, p, i0, i1); });
    simd::zero_tail(p, n);
    parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) { body(impl, p, i0, i1); });
    return ffi::Error::Success();
  });
}

// The skeleton of the packed tangent passes that read one table of rows per direction
// (force_geo_jvp, hourglass_energy_tangent, grad_tangent, grad_viscosity_tangent), run inside
// packed_variant: per member group (batch indices b0 .. b0 + nd - 1) the primal rows are packed
// once, pack_primal(p, b0, i0, i1); then every chunk of up to kDir directions packs one table
// per direction, pack_dir(q[t], b, i0, i1) for its batch index b, and runs one pass over the
// blocks, pass(count, p, q, b0, first, i0, i1), count the chunk's number of directions as a
// compile-time constant (by_count) and first its first direction's batch index.
template <class PackPrimal, class PackDir, class Pass>
ffi::Error direction_table_passes(ffi::ThreadPool& pool, int64_t n, int64_t nd, int64_t groups,
                                  PackPrimal&& pack_primal, PackDir&& pack_dir, Pass&& pass) {
  simd::Packed p, q[kDir];
  if (!simd::packed(n, true, p, 0)) return no_packed_memory();
  for (int64_t u = 0; u < std::min<int64_t>(nd, kDir); ++u)
    if (!simd::packed(n, true, q[u], u + 1)) return no_packed_memory();
  for (int64_t grp = 0; grp < groups; ++grp) {
    const int64_t b0 = grp * nd;
    parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) { pack_primal(p, b0, i0, i1); });
    simd::zero_tail(p, n);
    for (int64_t c = 0; c < nd; c += kDir) {
      const int nt = int(std::min<int64_t>(kDir, nd - c));
      parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
        for (int t = 0; t < nt; ++t) pack_dir(q[t], b0 + c + t, i0, i1);
      });
      for (int t = 0; t < nt; ++t) simd::zero_tail(q[t], n);
      by_count(nt, [&](auto count) {
        parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
          pass(count, p, q, b0, b0 + c, i0, i1);
        });
      });
    }
  }
  return ffi::Error::Success();
}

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

// The pair ops' arguments: the arrays of the pure-JAX function of jsph.physics.sph (which the portable
// loops read), then the reference geometry the packed loops recompute the pair weights from
// (X, V and L, with the attribute h). With the attribute `stored` non-zero, grad, grad_viscosity,
// force and viscosity run the portable loop, which reads the stored weights (the tangents in the
// weights of a traced reference update have batched ops of their own: *_weights_jvp).
template <ffi::DataType DT>
ffi::Error GradImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<ffi::S32> j,
                    ffi::Buffer<DT> g, ffi::Buffer<DT> X, ffi::Buffer<DT> vol, ffi::Buffer<DT> L,
                    double h, int64_t stored, ffi::ResultBuffer<DT> F) {
  using T = ffi::NativeType<DT>;
  int64_t n, K;
  int D;
  if (auto e = Dims(x.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  const T *px = x.typed_data(), *pg = g.typed_data();
  const int32_t* pj = j.typed_data();
  T* pF = F->typed_data();
  if (!stored)
    if (auto e = packed_call<DT>(
          pool, n, D, true,
          [&](auto impl, const auto& p, int64_t i0, int64_t i1) {
            impl.pack_grad(p, px, X.typed_data(), vol.typed_data(), T(h), nullptr, nullptr, i0, i1);
          },
          [&](auto impl, const auto& p, int64_t i0, int64_t i1) {
            impl.template grad_block16<false>(p, pj, L.typed_data(), T(h), pF, nullptr, nullptr, n, K, i0, i1);
          }))
      return *e;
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
                             ffi::Buffer<DT> L, double h, int64_t stored,
                             ffi::ResultBuffer<DT> F, ffi::ResultBuffer<DT> A,
                             ffi::ResultBuffer<DT> B) {
  using T = ffi::NativeType<DT>;
  int64_t n, K;
  int D;
  if (auto e = Dims(x.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  const T *px = x.typed_data(), *pv = v.typed_data(), *pm = m.typed_data(),
          *pg = g.typed_data(), *pw = dwdr.typed_data();
  const int32_t* pj = j.typed_data();
  T *pF = F->typed_data(), *pA = A->typed_data(), *pB = B->typed_data();
  if (!stored)
    if (auto e = packed_call<DT>(
          pool, n, D, true,
          [&](auto impl, const auto& p, int64_t i0, int64_t i1) {
            impl.pack_grad(p, px, X.typed_data(), vol.typed_data(), T(h), pv, pm, i0, i1);
          },
          [&](auto impl, const auto& p, int64_t i0, int64_t i1) {
            impl.template grad_block16<true>(p, pj, L.typed_data(), T(h), pF, pA, pB, n, K, i0, i1);
          }))
      return *e;
  parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
    by_dim(D, [&](auto d) {
      grad_block<T, d.value>(px, pj, pg, pF, n, K, i0, i1);
      viscosity_block<T, d.value>(px, pv, pm, pj, pw, T(h), pA, pB, n, K, i0, i1);
    });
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
  if (auto e = packed_call<DT>(
          pool, n, D, true,
          [&](auto impl, const auto& p, int64_t i0, int64_t i1) {
            impl.pack_hourglass(p, px, pF, pX, vol.typed_data(), T(h), i0, i1);
          },
          [&](auto impl, const auto& p, int64_t i0, int64_t i1) {
            impl.hourglass_block16(p, pj, T(h), pf, n, K, i0, i1);
          }))
    return *e;
  parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
    by_dim(D, [&](auto d) { hourglass_block<T, d.value>(px, pF, pj, pX, ph, pf, n, K, i0, i1); });
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error ViscosityImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v,
                         ffi::Buffer<DT> m, ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> dwdr,
                         ffi::Buffer<DT> X, double h, int64_t stored, ffi::ResultBuffer<DT> A,
                         ffi::ResultBuffer<DT> B) {
  using T = ffi::NativeType<DT>;
  int64_t n, K;
  int D;
  if (auto e = Dims(x.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  const T *px = x.typed_data(), *pv = v.typed_data(), *pm = m.typed_data(),
          *pw = dwdr.typed_data();
  const int32_t* pj = j.typed_data();
  T *pA = A->typed_data(), *pB = B->typed_data();
  if (!stored)
    if (auto e = packed_call<DT>(
          pool, n, D, true,
          [&](auto impl, const auto& p, int64_t i0, int64_t i1) {
            impl.pack_viscosity(p, px, pv, pm, X.typed_data(), i0, i1);
          },
          [&](auto impl, const auto& p, int64_t i0, int64_t i1) {
            impl.viscosity_block16(p, pj, T(h), pA, pB, n, K, i0, i1);
          }))
      return *e;
  parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
    by_dim(D, [&](auto d) {
      viscosity_block<T, d.value>(px, pv, pm, pj, pw, T(h), pA, pB, n, K, i0, i1);
    });
  });
  return ffi::Error::Success();
}

// Shapes of a pair op's particle arrays: n and D from the last two axes of x (n, D), K from j.
ffi::Error tangent_dims(ffi::AnyBuffer::Dimensions xd, ffi::AnyBuffer::Dimensions jd, int L,
                        int64_t& n, int64_t& K, int& D) {
  if (int(xd.size()) != L + 2 || int(jd.size()) != L + 2)
    return ffi::Error::InvalidArgument("jsph: bad ranks of a tangent op");
  n = xd[L];
  D = int(xd[L + 1]);
  K = jd[L];
  if (jd[L + 1] != n) return ffi::Error::InvalidArgument("jsph: j must be (K, n)");
  if (D != 2 && D != 3) return ffi::Error::InvalidArgument("jsph: dimension must be 2 or 3");
  return ffi::Error::Success();
}

// viscosity_jvp (kGrad false): x, v, m, j, dwdr, dx, dv -> dA, dB;
// grad_viscosity_jvp (kGrad true): the same with g after j, -> dF, dA, dB.
template <ffi::DataType DT, bool kGrad>
ffi::Error viscosity_jvp_call(ffi::ThreadPool& pool, ffi::Buffer<DT>& x, ffi::Buffer<DT>& v,
                              ffi::Buffer<DT>& m, ffi::Buffer<ffi::S32>& j, ffi::Buffer<DT>* g,
                              ffi::Buffer<DT>& dwdr, ffi::Buffer<DT>& dx, ffi::Buffer<DT>& dv,
                              ffi::Buffer<DT>& X, ffi::Buffer<DT>* vol, ffi::Buffer<DT>* L,
                              double h, ffi::ResultBuffer<DT>* dF, ffi::ResultBuffer<DT>& dA,
                              ffi::ResultBuffer<DT>& dB) {
  using T = ffi::NativeType<DT>;
  constexpr int kA = TangentBatch::kMaxAxes;
  int64_t sx[kA], sv[kA], sm[kA], sj[kA], sg[kA], sw[kA], sdx[kA], sdv[kA], sX[kA], sV[kA],
      sL[kA], nd, groups, n, K;
  int D;
  TangentBatch tb;
  // Directions: the last batch axis, when no primal argument is batched along it.
  auto e = g ? tangent_layout(dA->dimensions(), 2,
                              {{x.dimensions(), 2, sx, true}, {v.dimensions(), 2, sv, true},
                               {m.dimensions(), 1, sm, true}, {j.dimensions(), 2, sj, true},
                               {dwdr.dimensions(), 2, sw, true}, {X.dimensions(), 2, sX, true},
                               {g->dimensions(), 3, sg, true}, {vol->dimensions(), 1, sV, true},
                               {L->dimensions(), 3, sL, true}, {dx.dimensions(), 2, sdx, false},
                               {dv.dimensions(), 2, sdv, false}},
                              tb, nd, groups)
             : tangent_layout(dA->dimensions(), 2,
                              {{x.dimensions(), 2, sx, true}, {v.dimensions(), 2, sv, true},
                               {m.dimensions(), 1, sm, true}, {j.dimensions(), 2, sj, true},
                               {dwdr.dimensions(), 2, sw, true}, {X.dimensions(), 2, sX, true},
                               {dx.dimensions(), 2, sdx, false}, {dv.dimensions(), 2, sdv, false}},
                              tb, nd, groups);
  if (e.failure()) return e;
  if (auto e = tangent_dims(x.dimensions(), j.dimensions(), tb.L, n, K, D); e.failure()) return e;
  // float32 in 3-D with a packed variant: per member group the primal rows are packed once, then
  // every chunk of up to kDir directions packs its (dx, dv) rows (two per table) and runs one pass
  // (grad_viscosity_jvp_block16: the pair's primal numbers once for all the chunk's directions).
  if constexpr (DT == ffi::F32) {
    auto done = packed_variant<DT>(D, [&](auto impl) -> ffi::Error {
      simd::Packed p, q[2];
      if (!simd::packed(n, true, p, 0) || !simd::packed(n, true, q[0], 1) ||
          (nd > 2 && !simd::packed(n, true, q[1], 2)))
        return no_packed_memory();
      for (int64_t grp = 0; grp < groups; ++grp) {
        const int64_t b0 = grp * nd;
        const T *px = x.typed_data() + tb.offset(b0, sx), *pv = v.typed_data() + tb.offset(b0, sv),
                *pm = m.typed_data() + tb.offset(b0, sm), *pX = X.typed_data() + tb.offset(b0, sX),
                *pV = kGrad ? vol->typed_data() + tb.offset(b0, sV) : nullptr,
                *pL = kGrad ? L->typed_data() + tb.offset(b0, sL) : nullptr;
        const int32_t* pj = j.typed_data() + tb.offset(b0, sj);
        parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
          impl.pack_grad(p, px, pX, pV, T(h), pv, pm, i0, i1);
        });
        simd::zero_tail(p, n);
        for (int64_t c = 0; c < nd; c += kDir) {
          const int nt = int(std::min<int64_t>(kDir, nd - c));
          const T* pdx[kDir] = {};
          const T* pdv[kDir] = {};
          T *pdF[kDir] = {}, *pdA[kDir] = {}, *pdB[kDir] = {};
          for (int t = 0; t < nt; ++t) {
            const int64_t b = b0 + c + t;
            pdx[t] = dx.typed_data() + tb.offset(b, sdx);
            pdv[t] = dv.typed_data() + tb.offset(b, sdv);
            pdA[t] = dA->typed_data() + b * n * 3;
            pdB[t] = dB->typed_data() + b * n * 3;
            if constexpr (kGrad) pdF[t] = (*dF)->typed_data() + b * n * 9;
          }
          for (int u = 0; 2 * u < nt; ++u) {
            parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
              impl.pack_xv2(q[u], pdx + 2 * u, pdv + 2 * u, std::min(2, nt - 2 * u), i0, i1);
            });
            simd::zero_tail(q[u], n);
          }
          by_count(nt, [&](auto count) {
            parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
              impl.template grad_viscosity_jvp_block16<kGrad, decltype(count)::value>(
                  p, q, pj, pL, T(h), pdF, pdA, pdB, n, K, i0, i1);
            });
          });
        }
      }
      return ffi::Error::Success();
    });
    if (done) return *done;
  }
  direction_chunks(pool, groups, nd, n, [&](int64_t first, int nt, int64_t i0, int64_t i1) {
    const T* pdx[kDir];
    const T* pdv[kDir];
    T *pdF[kDir] = {}, *pdA[kDir], *pdB[kDir];
    for (int t = 0; t < nt; ++t) {
      pdx[t] = dx.typed_data() + tb.offset(first + t, sdx);
      pdv[t] = dv.typed_data() + tb.offset(first + t, sdv);
      pdA[t] = dA->typed_data() + (first + t) * n * D;
      pdB[t] = dB->typed_data() + (first + t) * n * D;
      if (dF) pdF[t] = (*dF)->typed_data() + (first + t) * n * D * D;
    }
    const T* pg = g ? g->typed_data() + tb.offset(first, sg) : nullptr;
    by_dim(D, [&](auto d) {
      viscosity_jvp_block<T, d.value, kGrad>(
          x.typed_data() + tb.offset(first, sx), v.typed_data() + tb.offset(first, sv),
          m.typed_data() + tb.offset(first, sm), j.typed_data() + tb.offset(first, sj), pg,
          dwdr.typed_data() + tb.offset(first, sw), pdx, pdv, T(h), pdF, pdA, pdB, nt, n, K,
          i0, i1);
    });
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error ViscosityJvpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v,
                            ffi::Buffer<DT> m, ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> dwdr,
                            ffi::Buffer<DT> dx, ffi::Buffer<DT> dv, ffi::Buffer<DT> X,
                            double h, ffi::ResultBuffer<DT> dA, ffi::ResultBuffer<DT> dB) {
  return viscosity_jvp_call<DT, false>(pool, x, v, m, j, nullptr, dwdr, dx, dv, X, nullptr,
                                       nullptr, h, nullptr, dA, dB);
}

template <ffi::DataType DT>
ffi::Error GradViscosityJvpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v,
                                ffi::Buffer<DT> m, ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> g,
                                ffi::Buffer<DT> dwdr, ffi::Buffer<DT> dx, ffi::Buffer<DT> dv,
                                ffi::Buffer<DT> X, ffi::Buffer<DT> vol, ffi::Buffer<DT> L,
                                double h, ffi::ResultBuffer<DT> dF, ffi::ResultBuffer<DT> dA,
                                ffi::ResultBuffer<DT> dB) {
  return viscosity_jvp_call<DT, true>(pool, x, v, m, j, &g, dwdr, dx, dv, X, &vol, &L, h, &dF,
                                      dA, dB);
}

// The reference tangent of the energy-form hourglass sums (hourglass_energy_ref_jvp_block):
// the directions in (dX, dhg) of one (x, F, X, hg) in one pass.
template <ffi::DataType DT>
ffi::Error HourglassEnergyRefJvpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> F,
                                     ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> X,
                                     ffi::Buffer<DT> hg, ffi::Buffer<DT> dX, ffi::Buffer<DT> dhg,
                                     double h, ffi::ResultBuffer<DT> ds,
                                     ffi::ResultBuffer<DT> dPi) {
  using T = ffi::NativeType<DT>;
  constexpr int kA = TangentBatch::kMaxAxes;
  int64_t sx[kA], sF[kA], sj[kA], sX[kA], sh[kA], sdX[kA], sdh[kA], nd, groups, n, K;
  int D;
  TangentBatch tb;
  if (auto e = tangent_layout(ds->dimensions(), 2,
                              {{x.dimensions(), 2, sx, true}, {F.dimensions(), 3, sF, true},
                               {j.dimensions(), 2, sj, true}, {X.dimensions(), 2, sX, true},
                               {hg.dimensions(), 2, sh, true}, {dX.dimensions(), 2, sdX, false},
                               {dhg.dimensions(), 2, sdh, false}},
                              tb, nd, groups);
      e.failure())
    return e;
  if (auto e = tangent_dims(x.dimensions(), j.dimensions(), tb.L, n, K, D); e.failure()) return e;
  direction_chunks(pool, groups, nd, n, [&](int64_t first, int nt, int64_t i0, int64_t i1) {
    const T* pdX[kDir];
    const T* pdh[kDir];
    T *pds[kDir], *pdP[kDir];
    for (int t = 0; t < nt; ++t) {
      pdX[t] = dX.typed_data() + tb.offset(first + t, sdX);
      pdh[t] = dhg.typed_data() + tb.offset(first + t, sdh);
      pds[t] = ds->typed_data() + (first + t) * n * D;
      pdP[t] = dPi->typed_data() + (first + t) * n * D * D;
    }
    by_dim(D, [&](auto d) {
      hourglass_energy_ref_jvp_block<T, d.value>(
          x.typed_data() + tb.offset(first, sx), F.typed_data() + tb.offset(first, sF),
          j.typed_data() + tb.offset(first, sj), X.typed_data() + tb.offset(first, sX),
          hg.typed_data() + tb.offset(first, sh), pdX, pdh, pds, pdP, nt, n, K, i0, i1);
    });
  });
  return ffi::Error::Success();
}

// The internal force and the energy-form hourglass sums take vmap's batch axes (Op.batched).
// Members that share the reference geometry (the tangent directions of a forward-mode
// derivative; the members of a sweep on one reference) run kDir at a time in one packed pass
// (force_block16 / hourglass_energy_block16 with NT members: the pair weight formed once, each
// member's arithmetic that of a pass of its own); every other batch index is a group of its own.
// The portable loops (float64, 2-D, `stored` for the force) run the members one by one.
template <ffi::DataType DT>
ffi::Error ForceImpl(ffi::ThreadPool pool, ffi::Buffer<DT> P, ffi::Buffer<ffi::S32> j,
                     ffi::Buffer<DT> c, ffi::Buffer<DT> gsum, ffi::Buffer<DT> vol,
                     ffi::Buffer<DT> X, ffi::Buffer<DT> L, double h, int64_t stored,
                     ffi::ResultBuffer<DT> f) {
  using T = ffi::NativeType<DT>;
  constexpr int kA = TangentBatch::kMaxAxes;
  int64_t sP[kA], sj[kA], sc[kA], sg[kA], sV[kA], sX[kA], sL[kA], nd, groups, n, K;
  int D;
  TangentBatch tb;
  if (auto e = tangent_layout(f->dimensions(), 2,
                              {{P.dimensions(), 3, sP, false}, {j.dimensions(), 2, sj, true},
                               {c.dimensions(), 3, sc, true}, {gsum.dimensions(), 2, sg, true},
                               {vol.dimensions(), 1, sV, true}, {X.dimensions(), 2, sX, true},
                               {L.dimensions(), 3, sL, true}},
                              tb, nd, groups);
      e.failure())
    return e;
  if (auto e = tangent_dims(gsum.dimensions(), j.dimensions(), tb.L, n, K, D); e.failure())
    return e;
  if (!stored) {
    auto done = packed_variant<DT>(D, [&](auto impl) -> ffi::Error {
      simd::Packed p[kDir];
      for (int64_t u = 0; u < std::min<int64_t>(nd, kDir); ++u)  // the tables a pass reads
        if (!simd::packed(n, true, p[u], u)) return no_packed_memory();
      for (int64_t grp = 0; grp < groups; ++grp) {
        const int64_t b0 = grp * nd;
        const T *pX = X.typed_data() + tb.offset(b0, sX), *pV = vol.typed_data() + tb.offset(b0, sV),
                *pL = L.typed_data() + tb.offset(b0, sL);
        const int32_t* pj = j.typed_data() + tb.offset(b0, sj);
        for (int64_t c0 = 0; c0 < nd; c0 += kDir) {
          const int nt = int(std::min<int64_t>(kDir, nd - c0));
          T* pf[kDir] = {};
          for (int t = 0; t < nt; ++t) pf[t] = f->typed_data() + (b0 + c0 + t) * n * 3;
          parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
            for (int t = 0; t < nt; ++t)
              impl.pack_force(p[t], P.typed_data() + tb.offset(b0 + c0 + t, sP), pL,
                              t == 0 ? pX : nullptr, pV, T(h), i0, i1);
          });
          for (int t = 0; t < nt; ++t) simd::zero_tail(p[t], n);
          by_count(nt, [&](auto count) {
            parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
              impl.template force_block16<decltype(count)::value>(p[0], p + 1, pj, T(h), pf, n,
                                                                   K, i0, i1);
            });
          });
        }
      }
      return ffi::Error::Success();
    });
    if (done) return *done;
  }
  for (int64_t b = 0; b < tb.size; ++b)
    parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
      by_dim(D, [&](auto d) {
        force_block<T, d.value>(P.typed_data() + tb.offset(b, sP), j.typed_data() + tb.offset(b, sj),
                                c.typed_data() + tb.offset(b, sc),
                                gsum.typed_data() + tb.offset(b, sg),
                                vol.typed_data() + tb.offset(b, sV), f->typed_data() + b * n * D, n,
                                K, i0, i1);
      });
    });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error HourglassEnergyImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> F,
                               ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> X, ffi::Buffer<DT> hg,
                               ffi::Buffer<DT> vol, double h, ffi::ResultBuffer<DT> s,
                               ffi::ResultBuffer<DT> Pi) {
  using T = ffi::NativeType<DT>;
  constexpr int kA = TangentBatch::kMaxAxes;
  int64_t sx[kA], sF[kA], sj[kA], sX[kA], sh[kA], sV[kA], nd, groups, n, K;
  int D;
  TangentBatch tb;
  if (auto e = tangent_layout(s->dimensions(), 2,
                              {{x.dimensions(), 2, sx, false}, {F.dimensions(), 3, sF, false},
                               {j.dimensions(), 2, sj, true}, {X.dimensions(), 2, sX, true},
                               {hg.dimensions(), 2, sh, true}, {vol.dimensions(), 1, sV, true}},
                              tb, nd, groups);
      e.failure())
    return e;
  if (auto e = tangent_dims(x.dimensions(), j.dimensions(), tb.L, n, K, D); e.failure()) return e;
  auto done = packed_variant<DT>(D, [&](auto impl) -> ffi::Error {
    simd::Packed p[kDir];
    for (int64_t u = 0; u < std::min<int64_t>(nd, kDir); ++u)   // the tables a pass reads
      if (!simd::packed(n, true, p[u], u)) return no_packed_memory();
    for (int64_t grp = 0; grp < groups; ++grp) {
      const int64_t b0 = grp * nd;
      const T *pX = X.typed_data() + tb.offset(b0, sX), *pV = vol.typed_data() + tb.offset(b0, sV);
      const int32_t* pj = j.typed_data() + tb.offset(b0, sj);
      for (int64_t c0 = 0; c0 < nd; c0 += kDir) {
        const int nt = int(std::min<int64_t>(kDir, nd - c0));
        T *ps[kDir] = {}, *pP[kDir] = {};
        for (int t = 0; t < nt; ++t) {
          ps[t] = s->typed_data() + (b0 + c0 + t) * n * 3;
          pP[t] = Pi->typed_data() + (b0 + c0 + t) * n * 9;
        }
        parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
          for (int t = 0; t < nt; ++t) {
            const T *px = x.typed_data() + tb.offset(b0 + c0 + t, sx),
                    *pF = F.typed_data() + tb.offset(b0 + c0 + t, sF);
            if (t == 0)
              impl.pack_hourglass(p[0], px, pF, pX, pV, T(h), i0, i1);
            else
              impl.pack_hourglass_xf(p[t], px, pF, i0, i1);
          }
        });
        for (int t = 0; t < nt; ++t) simd::zero_tail(p[t], n);
        by_count(nt, [&](auto count) {
          parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
            impl.template hourglass_energy_block16<decltype(count)::value>(p[0], p + 1, pj, T(h),
                                                                           ps, pP, n, K, i0, i1);
          });
        });
      }
    }
    return ffi::Error::Success();
  });
  if (done) return *done;
  for (int64_t b = 0; b < tb.size; ++b)
    parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
      by_dim(D, [&](auto d) {
        hourglass_energy_block<T, d.value>(
            x.typed_data() + tb.offset(b, sx), F.typed_data() + tb.offset(b, sF),
            j.typed_data() + tb.offset(b, sj), X.typed_data() + tb.offset(b, sX),
            hg.typed_data() + tb.offset(b, sh), s->typed_data() + b * n * D,
            Pi->typed_data() + b * n * D * D, n, K, i0, i1);
      });
    });
  return ffi::Error::Success();
}

// The error of a packed-only op called where the packed loops do not run (jsph.physics.sph
// calls it only where native.packed_applies() holds and takes the stored-weight op elsewhere).
ffi::Error not_packed(const char* op) {
  return ffi::Error::InvalidArgument(
      std::string("jsph: ") + op + " runs on the packed loops only (float32, 3-D, AVX2 or "
      "AVX-512); elsewhere the stored pair weights' tangent ops apply");
}

// The reference tangent of the packed energy-form hourglass sums in (X, V)
// (hourglass_energy_geo_jvp_block16): the weights' tangents formed from dX, dV in the loop, not
// read. Packed loops only (float32, 3-D, a packed variant): jsph.physics.sph calls it only where
// native.packed_applies() holds and takes the portable hourglass_energy_ref_jvp elsewhere.
// Per member group the primal rows are packed once, then every chunk of up to kDir directions
// packs its (dX, dV) rows and runs one pass.
template <ffi::DataType DT>
ffi::Error HourglassEnergyGeoJvpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> F,
                                     ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> X,
                                     ffi::Buffer<DT> vol, ffi::Buffer<DT> dX,
                                     ffi::Buffer<DT> dvol, double h, ffi::ResultBuffer<DT> ds,
                                     ffi::ResultBuffer<DT> dPi) {
  using T = ffi::NativeType<DT>;
  constexpr int kA = TangentBatch::kMaxAxes;
  int64_t sx[kA], sF[kA], sj[kA], sX[kA], sV[kA], sdX[kA], sdV[kA], nd, groups, n, K;
  int D;
  TangentBatch tb;
  if (auto e = tangent_layout(ds->dimensions(), 2,
                              {{x.dimensions(), 2, sx, true}, {F.dimensions(), 3, sF, true},
                               {j.dimensions(), 2, sj, true}, {X.dimensions(), 2, sX, true},
                               {vol.dimensions(), 1, sV, true}, {dX.dimensions(), 2, sdX, false},
                               {dvol.dimensions(), 1, sdV, false}},
                              tb, nd, groups);
      e.failure())
    return e;
  if (auto e = tangent_dims(x.dimensions(), j.dimensions(), tb.L, n, K, D); e.failure()) return e;
  auto done = packed_variant<DT>(D, [&](auto impl) -> ffi::Error {
    simd::Packed p, q;
    if (!simd::packed(n, true, p, 0) || !simd::packed(n, true, q, 1)) return no_packed_memory();
    for (int64_t grp = 0; grp < groups; ++grp) {
      const int64_t b0 = grp * nd;
      const T *px = x.typed_data() + tb.offset(b0, sx), *pF = F.typed_data() + tb.offset(b0, sF),
              *pX = X.typed_data() + tb.offset(b0, sX),
              *pV = vol.typed_data() + tb.offset(b0, sV);
      const int32_t* pj = j.typed_data() + tb.offset(b0, sj);
      parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
        impl.pack_hourglass(p, px, pF, pX, pV, T(h), i0, i1);
      });
      simd::zero_tail(p, n);
      for (int64_t c = 0; c < nd; c += kDir) {
        const int nt = int(std::min<int64_t>(kDir, nd - c));
        const T* pdX[kDir] = {};
        const T* pdV[kDir] = {};
        T *pds[kDir] = {}, *pdP[kDir] = {};
        for (int t = 0; t < nt; ++t) {
          pdX[t] = dX.typed_data() + tb.offset(b0 + c + t, sdX);
          pdV[t] = dvol.typed_data() + tb.offset(b0 + c + t, sdV);
          pds[t] = ds->typed_data() + (b0 + c + t) * n * 3;
          pdP[t] = dPi->typed_data() + (b0 + c + t) * n * 9;
        }
        parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
          impl.pack_geo4(q, pdX, pdV, nt, T(h), i0, i1);
        });
        simd::zero_tail(q, n);
        // the direction count as a template argument: each pass reads only its own columns
        by_count(nt, [&](auto count) {
          parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
            impl.template hourglass_energy_geo_jvp_block16<decltype(count)::value>(
                p, q, pj, T(h), pds, pdP, n, K, i0, i1);
          });
        });
      }
    }
    return ffi::Error::Success();
  });
  return done ? *done : not_packed("hourglass_energy_geo_jvp");
}

// The whole tangent of the packed energy-form hourglass sums, in (dx, dF) and in (dX, dV) in one
// pass (hourglass_energy_tangent_block16): x, F, j, X, vol, dx, dF, dX, dvol -> ds, dPi. Packed
// loops only. Per member group the primal rows are packed once, then every chunk of up to kDir
// directions packs one table per direction and runs one pass.
template <ffi::DataType DT>
ffi::Error HourglassEnergyTangentImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x,
                                      ffi::Buffer<DT> F, ffi::Buffer<ffi::S32> j,
                                      ffi::Buffer<DT> X, ffi::Buffer<DT> vol, ffi::Buffer<DT> dx,
                                      ffi::Buffer<DT> dF, ffi::Buffer<DT> dX,
                                      ffi::Buffer<DT> dvol, double h, ffi::ResultBuffer<DT> ds,
                                      ffi::ResultBuffer<DT> dPi) {
  using T = ffi::NativeType<DT>;
  constexpr int kA = TangentBatch::kMaxAxes;
  int64_t sx[kA], sF[kA], sj[kA], sX[kA], sV[kA], sdx[kA], sdF[kA], sdX[kA], sdV[kA], nd, groups,
      n, K;
  int D;
  TangentBatch tb;
  if (auto e = tangent_layout(ds->dimensions(), 2,
                              {{x.dimensions(), 2, sx, true}, {F.dimensions(), 3, sF, true},
                               {j.dimensions(), 2, sj, true}, {X.dimensions(), 2, sX, true},
                               {vol.dimensions(), 1, sV, true}, {dx.dimensions(), 2, sdx, false},
                               {dF.dimensions(), 3, sdF, false}, {dX.dimensions(), 2, sdX, false},
                               {dvol.dimensions(), 1, sdV, false}},
                              tb, nd, groups);
      e.failure())
    return e;
  if (auto e = tangent_dims(x.dimensions(), j.dimensions(), tb.L, n, K, D); e.failure()) return e;
  auto done = packed_variant<DT>(D, [&](auto impl) -> ffi::Error {
    return direction_table_passes(
        pool, n, nd, groups,
        [&](const simd::Packed& p, int64_t b0, int64_t i0, int64_t i1) {
          impl.pack_hourglass(p, x.typed_data() + tb.offset(b0, sx),
                              F.typed_data() + tb.offset(b0, sF),
                              X.typed_data() + tb.offset(b0, sX),
                              vol.typed_data() + tb.offset(b0, sV), T(h), i0, i1);
        },
        [&](const simd::Packed& q, int64_t b, int64_t i0, int64_t i1) {
          impl.pack_hourglass(q, dx.typed_data() + tb.offset(b, sdx),
                              dF.typed_data() + tb.offset(b, sdF),
                              dX.typed_data() + tb.offset(b, sdX),
                              dvol.typed_data() + tb.offset(b, sdV), T(h), i0, i1);
        },
        [&](auto count, const simd::Packed& p, const simd::Packed* q, int64_t b0, int64_t first,
            int64_t i0, int64_t i1) {
          constexpr int nt = decltype(count)::value;
          T *pds[nt], *pdP[nt];
          for (int t = 0; t < nt; ++t) {
            pds[t] = ds->typed_data() + (first + t) * n * 3;
            pdP[t] = dPi->typed_data() + (first + t) * n * 9;
          }
          impl.template hourglass_energy_tangent_block16<nt>(
              p, q, j.typed_data() + tb.offset(b0, sj), T(h), pds, pdP, n, K, i0, i1);
        });
  });
  return done ? *done : not_packed("hourglass_energy_tangent");
}

// The reference tangents of the packed F (+ viscosity) and force loops in (X, V, L)
// (grad_viscosity_geo_jvp_block16, force_geo_jvp_block16): the weights' tangents formed from dX,
// dV (and dL) in the loop, not read. Packed loops only, as hourglass_energy_geo_jvp: per member
// group the primal rows are packed once, then every chunk of directions packs its rows and runs
// one pass.
// grad_geo_jvp (kVisc false): x, j, X, vol, L, dX, dvol, dL -> dF;
// grad_viscosity_geo_jvp (kVisc true): x, v, m, j, X, vol, L, dX, dvol, dL -> dF, dA, dB.
template <ffi::DataType DT, bool kVisc>
ffi::Error grad_geo_call(ffi::ThreadPool& pool, ffi::Buffer<DT>& x, ffi::Buffer<DT>* v,
                         ffi::Buffer<DT>* m, ffi::Buffer<ffi::S32>& j, ffi::Buffer<DT>& X,
                         ffi::Buffer<DT>& vol, ffi::Buffer<DT>& L, ffi::Buffer<DT>& dX,
                         ffi::Buffer<DT>& dvol, ffi::Buffer<DT>& dL, double h,
                         ffi::ResultBuffer<DT>& dF, ffi::ResultBuffer<DT>* dA,
                         ffi::ResultBuffer<DT>* dB) {
  using T = ffi::NativeType<DT>;
  constexpr int kA = TangentBatch::kMaxAxes;
  int64_t sx[kA], sv[kA], sm[kA], sj[kA], sX[kA], sV[kA], sL[kA], sdX[kA], sdV[kA], sdL[kA], nd,
      groups, n, K;
  int D;
  TangentBatch tb;
  auto e = kVisc ? tangent_layout(dF->dimensions(), 3,
                                  {{x.dimensions(), 2, sx, true}, {v->dimensions(), 2, sv, true},
                                   {m->dimensions(), 1, sm, true}, {j.dimensions(), 2, sj, true},
                                   {X.dimensions(), 2, sX, true}, {vol.dimensions(), 1, sV, true},
                                   {L.dimensions(), 3, sL, true}, {dX.dimensions(), 2, sdX, false},
                                   {dvol.dimensions(), 1, sdV, false},
                                   {dL.dimensions(), 3, sdL, false}},
                                  tb, nd, groups)
                 : tangent_layout(dF->dimensions(), 3,
                                  {{x.dimensions(), 2, sx, true}, {j.dimensions(), 2, sj, true},
                                   {X.dimensions(), 2, sX, true}, {vol.dimensions(), 1, sV, true},
                                   {L.dimensions(), 3, sL, true}, {dX.dimensions(), 2, sdX, false},
                                   {dvol.dimensions(), 1, sdV, false},
                                   {dL.dimensions(), 3, sdL, false}},
                                  tb, nd, groups);
  if (e.failure()) return e;
  if (auto e = tangent_dims(x.dimensions(), j.dimensions(), tb.L, n, K, D); e.failure()) return e;
  auto done = packed_variant<DT>(D, [&](auto impl) -> ffi::Error {
    simd::Packed p, q;
    if (!simd::packed(n, true, p, 0) || !simd::packed(n, true, q, 1)) return no_packed_memory();
    for (int64_t grp = 0; grp < groups; ++grp) {
      const int64_t b0 = grp * nd;
      const T *px = x.typed_data() + tb.offset(b0, sx), *pX = X.typed_data() + tb.offset(b0, sX),
              *pV = vol.typed_data() + tb.offset(b0, sV), *pL = L.typed_data() + tb.offset(b0, sL);
      const T* pv = kVisc ? v->typed_data() + tb.offset(b0, sv) : nullptr;
      const T* pm = kVisc ? m->typed_data() + tb.offset(b0, sm) : nullptr;
      const int32_t* pj = j.typed_data() + tb.offset(b0, sj);
      parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
        impl.pack_grad(p, px, pX, pV, T(h), pv, pm, i0, i1);
      });
      simd::zero_tail(p, n);
      for (int64_t c = 0; c < nd; c += kDir) {
        const int nt = int(std::min<int64_t>(kDir, nd - c));
        const T *pdX[kDir] = {}, *pdV[kDir] = {}, *pdL[kDir] = {};
        T *pdF[kDir] = {}, *pdA[kDir] = {}, *pdB[kDir] = {};
        for (int t = 0; t < nt; ++t) {
          const int64_t b = b0 + c + t;
          pdX[t] = dX.typed_data() + tb.offset(b, sdX);
          pdV[t] = dvol.typed_data() + tb.offset(b, sdV);
          pdL[t] = dL.typed_data() + tb.offset(b, sdL);
          pdF[t] = dF->typed_data() + b * n * 9;
          if (kVisc) pdA[t] = (*dA)->typed_data() + b * n * 3, pdB[t] = (*dB)->typed_data() + b * n * 3;
        }
        parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
          impl.pack_geo4(q, pdX, pdV, nt, T(h), i0, i1);
        });
        simd::zero_tail(q, n);
        by_count(nt, [&](auto count) {
          parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
            impl.template grad_viscosity_geo_jvp_block16<kVisc, decltype(count)::value>(
                p, q, pj, pL, pdL, T(h), pdF, pdA, pdB, n, K, i0, i1);
          });
        });
      }
    }
    return ffi::Error::Success();
  });
  return done ? *done : not_packed(kVisc ? "grad_viscosity_geo_jvp" : "grad_geo_jvp");
}

template <ffi::DataType DT>
ffi::Error GradGeoJvpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<ffi::S32> j,
                          ffi::Buffer<DT> X, ffi::Buffer<DT> vol, ffi::Buffer<DT> L,
                          ffi::Buffer<DT> dX, ffi::Buffer<DT> dvol, ffi::Buffer<DT> dL, double h,
                          ffi::ResultBuffer<DT> dF) {
  return grad_geo_call<DT, false>(pool, x, nullptr, nullptr, j, X, vol, L, dX, dvol, dL, h, dF,
                                  nullptr, nullptr);
}

template <ffi::DataType DT>
ffi::Error GradViscosityGeoJvpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v,
                                   ffi::Buffer<DT> m, ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> X,
                                   ffi::Buffer<DT> vol, ffi::Buffer<DT> L, ffi::Buffer<DT> dX,
                                   ffi::Buffer<DT> dvol, ffi::Buffer<DT> dL, double h,
                                   ffi::ResultBuffer<DT> dF, ffi::ResultBuffer<DT> dA,
                                   ffi::ResultBuffer<DT> dB) {
  return grad_geo_call<DT, true>(pool, x, &v, &m, j, X, vol, L, dX, dvol, dL, h, dF, &dA, &dB);
}

// The whole tangent of the packed F (+ viscosity) loop for a traced reference update, in the
// run's inputs (dx, and with the viscosity dv) and in the geometry (dX, dV, dL) in one pass
// (grad_viscosity_tangent_block16). Packed loops only. Per member group the primal rows are
// packed once, then every chunk of up to kDir directions packs one table per direction
// (pack_grad's layout on the tangents) and runs one pass.
// grad_tangent (kVisc false): x, j, X, vol, L, dx, dX, dvol, dL -> dF;
// grad_viscosity_tangent (kVisc true): x, v, m, j, X, vol, L, dx, dv, dX, dvol, dL -> dF, dA, dB.
template <ffi::DataType DT, bool kVisc>
ffi::Error grad_tangent_call(ffi::ThreadPool& pool, ffi::Buffer<DT>& x, ffi::Buffer<DT>* v,
                             ffi::Buffer<DT>* m, ffi::Buffer<ffi::S32>& j, ffi::Buffer<DT>& X,
                             ffi::Buffer<DT>& vol, ffi::Buffer<DT>& L, ffi::Buffer<DT>& dx,
                             ffi::Buffer<DT>* dv, ffi::Buffer<DT>& dX, ffi::Buffer<DT>& dvol,
                             ffi::Buffer<DT>& dL, double h, ffi::ResultBuffer<DT>& dF,
                             ffi::ResultBuffer<DT>* dA, ffi::ResultBuffer<DT>* dB) {
  using T = ffi::NativeType<DT>;
  constexpr int kA = TangentBatch::kMaxAxes;
  int64_t sx[kA], sv[kA], sm[kA], sj[kA], sX[kA], sV[kA], sL[kA], sdx[kA], sdv[kA], sdX[kA],
      sdV[kA], sdL[kA], nd, groups, n, K;
  int D;
  TangentBatch tb;
  auto e = kVisc ? tangent_layout(dF->dimensions(), 3,
                                  {{x.dimensions(), 2, sx, true}, {v->dimensions(), 2, sv, true},
                                   {m->dimensions(), 1, sm, true}, {j.dimensions(), 2, sj, true},
                                   {X.dimensions(), 2, sX, true}, {vol.dimensions(), 1, sV, true},
                                   {L.dimensions(), 3, sL, true}, {dx.dimensions(), 2, sdx, false},
                                   {dv->dimensions(), 2, sdv, false},
                                   {dX.dimensions(), 2, sdX, false},
                                   {dvol.dimensions(), 1, sdV, false},
                                   {dL.dimensions(), 3, sdL, false}},
                                  tb, nd, groups)
                 : tangent_layout(dF->dimensions(), 3,
                                  {{x.dimensions(), 2, sx, true}, {j.dimensions(), 2, sj, true},
                                   {X.dimensions(), 2, sX, true}, {vol.dimensions(), 1, sV, true},
                                   {L.dimensions(), 3, sL, true}, {dx.dimensions(), 2, sdx, false},
                                   {dX.dimensions(), 2, sdX, false},
                                   {dvol.dimensions(), 1, sdV, false},
                                   {dL.dimensions(), 3, sdL, false}},
                                  tb, nd, groups);
  if (e.failure()) return e;
  if (auto e = tangent_dims(x.dimensions(), j.dimensions(), tb.L, n, K, D); e.failure()) return e;
  auto done = packed_variant<DT>(D, [&](auto impl) -> ffi::Error {
    return direction_table_passes(
        pool, n, nd, groups,
        [&](const simd::Packed& p, int64_t b0, int64_t i0, int64_t i1) {
          impl.pack_grad(p, x.typed_data() + tb.offset(b0, sx), X.typed_data() + tb.offset(b0, sX),
                         vol.typed_data() + tb.offset(b0, sV), T(h),
                         kVisc ? v->typed_data() + tb.offset(b0, sv) : nullptr,
                         kVisc ? m->typed_data() + tb.offset(b0, sm) : nullptr, i0, i1);
        },
        [&](const simd::Packed& q, int64_t b, int64_t i0, int64_t i1) {
          impl.pack_grad(q, dx.typed_data() + tb.offset(b, sdx),
                         dX.typed_data() + tb.offset(b, sdX),
                         dvol.typed_data() + tb.offset(b, sdV), T(h),
                         kVisc ? dv->typed_data() + tb.offset(b, sdv) : nullptr, nullptr, i0, i1);
        },
        [&](auto count, const simd::Packed& p, const simd::Packed* q, int64_t b0, int64_t first,
            int64_t i0, int64_t i1) {
          constexpr int nt = decltype(count)::value;
          const T* pdL[nt];
          T *pdF[nt], *pdA[nt] = {}, *pdB[nt] = {};
          for (int t = 0; t < nt; ++t) {
            pdL[t] = dL.typed_data() + tb.offset(first + t, sdL);
            pdF[t] = dF->typed_data() + (first + t) * n * 9;
            if (kVisc)
              pdA[t] = (*dA)->typed_data() + (first + t) * n * 3,
              pdB[t] = (*dB)->typed_data() + (first + t) * n * 3;
          }
          impl.template grad_viscosity_tangent_block16<kVisc, nt>(
              p, q, j.typed_data() + tb.offset(b0, sj), L.typed_data() + tb.offset(b0, sL), pdL,
              T(h), pdF, pdA, pdB, n, K, i0, i1);
        });
  });
  return done ? *done : not_packed(kVisc ? "grad_viscosity_tangent" : "grad_tangent");
}

template <ffi::DataType DT>
ffi::Error GradTangentImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<ffi::S32> j,
                           ffi::Buffer<DT> X, ffi::Buffer<DT> vol, ffi::Buffer<DT> L,
                           ffi::Buffer<DT> dx, ffi::Buffer<DT> dX, ffi::Buffer<DT> dvol,
                           ffi::Buffer<DT> dL, double h, ffi::ResultBuffer<DT> dF) {
  return grad_tangent_call<DT, false>(pool, x, nullptr, nullptr, j, X, vol, L, dx, nullptr, dX,
                                      dvol, dL, h, dF, nullptr, nullptr);
}

template <ffi::DataType DT>
ffi::Error GradViscosityTangentImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v,
                                    ffi::Buffer<DT> m, ffi::Buffer<ffi::S32> j,
                                    ffi::Buffer<DT> X, ffi::Buffer<DT> vol, ffi::Buffer<DT> L,
                                    ffi::Buffer<DT> dx, ffi::Buffer<DT> dv, ffi::Buffer<DT> dX,
                                    ffi::Buffer<DT> dvol, ffi::Buffer<DT> dL, double h,
                                    ffi::ResultBuffer<DT> dF, ffi::ResultBuffer<DT> dA,
                                    ffi::ResultBuffer<DT> dB) {
  return grad_tangent_call<DT, true>(pool, x, &v, &m, j, X, vol, L, dx, &dv, dX, dvol, dL, h,
                                     dF, &dA, &dB);
}

// force_geo_jvp: P, j, X, vol, L, dP, dX, dvol, dL -> df, the force's tangent in P and in the
// geometry (X, V, L). The direction tables are pack_force_tangent's rows; a pass takes up to kDir
// directions (tables 1..kDir, table 0 the primal's).
template <ffi::DataType DT>
ffi::Error ForceGeoJvpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> P, ffi::Buffer<ffi::S32> j,
                           ffi::Buffer<DT> X, ffi::Buffer<DT> vol, ffi::Buffer<DT> L,
                           ffi::Buffer<DT> dP, ffi::Buffer<DT> dX, ffi::Buffer<DT> dvol,
                           ffi::Buffer<DT> dL, double h, ffi::ResultBuffer<DT> df) {
  using T = ffi::NativeType<DT>;
  constexpr int kA = TangentBatch::kMaxAxes;
  int64_t sP[kA], sj[kA], sX[kA], sV[kA], sL[kA], sdP[kA], sdX[kA], sdV[kA], sdL[kA], nd, groups,
      n, K;
  int D;
  TangentBatch tb;
  if (auto e = tangent_layout(df->dimensions(), 2,
                              {{P.dimensions(), 3, sP, true}, {j.dimensions(), 2, sj, true},
                               {X.dimensions(), 2, sX, true}, {vol.dimensions(), 1, sV, true},
                               {L.dimensions(), 3, sL, true}, {dP.dimensions(), 3, sdP, false},
                               {dX.dimensions(), 2, sdX, false},
                               {dvol.dimensions(), 1, sdV, false},
                               {dL.dimensions(), 3, sdL, false}},
                              tb, nd, groups);
      e.failure())
    return e;
  if (auto e = tangent_dims(X.dimensions(), j.dimensions(), tb.L, n, K, D); e.failure()) return e;
  auto done = packed_variant<DT>(D, [&](auto impl) -> ffi::Error {
    return direction_table_passes(
        pool, n, nd, groups,
        [&](const simd::Packed& p, int64_t b0, int64_t i0, int64_t i1) {
          impl.pack_force(p, P.typed_data() + tb.offset(b0, sP), L.typed_data() + tb.offset(b0, sL),
                          X.typed_data() + tb.offset(b0, sX), vol.typed_data() + tb.offset(b0, sV),
                          T(h), i0, i1);
        },
        [&](const simd::Packed& q, int64_t b, int64_t i0, int64_t i1) {
          const int64_t b0 = b / nd * nd;      // the direction's member group: its P and L
          impl.pack_force_tangent(q, P.typed_data() + tb.offset(b0, sP),
                                  L.typed_data() + tb.offset(b0, sL),
                                  dP.typed_data() + tb.offset(b, sdP),
                                  dL.typed_data() + tb.offset(b, sdL),
                                  dX.typed_data() + tb.offset(b, sdX),
                                  dvol.typed_data() + tb.offset(b, sdV), T(h), i0, i1);
        },
        [&](auto count, const simd::Packed& p, const simd::Packed* q, int64_t b0, int64_t first,
            int64_t i0, int64_t i1) {
          constexpr int nt = decltype(count)::value;
          T* pdf[nt];
          for (int t = 0; t < nt; ++t) pdf[t] = df->typed_data() + (first + t) * n * 3;
          impl.template force_geo_jvp_block16<nt>(p, q, j.typed_data() + tb.offset(b0, sj), T(h),
                                                  pdf, n, K, i0, i1);
        });
  });
  return done ? *done : not_packed("force_geo_jvp");
}

// viscosity_weights_jvp (kGrad false): x, v, m, j, dwdr -> dA, dB; grad_viscosity_weights_jvp
// (kGrad true): x, v, m, j, g, dwdr -> dF, dA, dB, with the weights' tangents in place of the
// weights (viscosity_weights_jvp_block): the directions of one (x, v, m) in one pass.
template <ffi::DataType DT, bool kGrad>
ffi::Error viscosity_weights_call(ffi::ThreadPool& pool, ffi::Buffer<DT>& x, ffi::Buffer<DT>& v,
                                  ffi::Buffer<DT>& m, ffi::Buffer<ffi::S32>& j,
                                  ffi::Buffer<DT>* g, ffi::Buffer<DT>& dwdr, double h,
                                  ffi::ResultBuffer<DT>* dF, ffi::ResultBuffer<DT>& dA,
                                  ffi::ResultBuffer<DT>& dB) {
  using T = ffi::NativeType<DT>;
  constexpr int kA = TangentBatch::kMaxAxes;
  int64_t sx[kA], sv[kA], sm[kA], sj[kA], sg[kA], sw[kA], nd, groups, n, K;
  int D;
  TangentBatch tb;
  auto e = g ? tangent_layout(dA->dimensions(), 2,
                              {{x.dimensions(), 2, sx, true}, {v.dimensions(), 2, sv, true},
                               {m.dimensions(), 1, sm, true}, {j.dimensions(), 2, sj, true},
                               {g->dimensions(), 3, sg, false}, {dwdr.dimensions(), 2, sw, false}},
                              tb, nd, groups)
             : tangent_layout(dA->dimensions(), 2,
                              {{x.dimensions(), 2, sx, true}, {v.dimensions(), 2, sv, true},
                               {m.dimensions(), 1, sm, true}, {j.dimensions(), 2, sj, true},
                               {dwdr.dimensions(), 2, sw, false}},
                              tb, nd, groups);
  if (e.failure()) return e;
  if (auto e = tangent_dims(x.dimensions(), j.dimensions(), tb.L, n, K, D); e.failure()) return e;
  direction_chunks(pool, groups, nd, n, [&](int64_t first, int nt, int64_t i0, int64_t i1) {
    const T* pg[kDir] = {};
    const T* pw[kDir];
    T *pdF[kDir] = {}, *pdA[kDir], *pdB[kDir];
    for (int t = 0; t < nt; ++t) {
      pw[t] = dwdr.typed_data() + tb.offset(first + t, sw);
      pdA[t] = dA->typed_data() + (first + t) * n * D;
      pdB[t] = dB->typed_data() + (first + t) * n * D;
      if (g) {
        pg[t] = g->typed_data() + tb.offset(first + t, sg);
        pdF[t] = (*dF)->typed_data() + (first + t) * n * D * D;
      }
    }
    by_dim(D, [&](auto d) {
      viscosity_weights_jvp_block<T, d.value, kGrad>(
          x.typed_data() + tb.offset(first, sx), v.typed_data() + tb.offset(first, sv),
          m.typed_data() + tb.offset(first, sm), j.typed_data() + tb.offset(first, sj), pg, pw,
          T(h), pdF, pdA, pdB, nt, n, K, i0, i1);
    });
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error ViscosityWeightsJvpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v,
                                   ffi::Buffer<DT> m, ffi::Buffer<ffi::S32> j,
                                   ffi::Buffer<DT> dwdr, double h, ffi::ResultBuffer<DT> dA,
                                   ffi::ResultBuffer<DT> dB) {
  return viscosity_weights_call<DT, false>(pool, x, v, m, j, nullptr, dwdr, h, nullptr, dA, dB);
}

template <ffi::DataType DT>
ffi::Error GradViscosityWeightsJvpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x,
                                       ffi::Buffer<DT> v, ffi::Buffer<DT> m,
                                       ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> g,
                                       ffi::Buffer<DT> dwdr, double h, ffi::ResultBuffer<DT> dF,
                                       ffi::ResultBuffer<DT> dA, ffi::ResultBuffer<DT> dB) {
  return viscosity_weights_call<DT, true>(pool, x, v, m, j, &g, dwdr, h, &dF, dA, dB);
}

// F's tangent in its weights (grad_weights_jvp_block): the directions of one x in one pass.
template <ffi::DataType DT>
ffi::Error GradWeightsJvpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<ffi::S32> j,
                              ffi::Buffer<DT> g, double h, ffi::ResultBuffer<DT> dF) {
  using T = ffi::NativeType<DT>;
  constexpr int kA = TangentBatch::kMaxAxes;
  int64_t sx[kA], sj[kA], sg[kA], nd, groups, n, K;
  int D;
  TangentBatch tb;
  if (auto e = tangent_layout(dF->dimensions(), 3,
                              {{x.dimensions(), 2, sx, true}, {j.dimensions(), 2, sj, true},
                               {g.dimensions(), 3, sg, false}},
                              tb, nd, groups);
      e.failure())
    return e;
  if (auto e = tangent_dims(x.dimensions(), j.dimensions(), tb.L, n, K, D); e.failure()) return e;
  direction_chunks(pool, groups, nd, n, [&](int64_t first, int nt, int64_t i0, int64_t i1) {
    const T* pg[kDir];
    T* pdF[kDir];
    for (int t = 0; t < nt; ++t) {
      pg[t] = g.typed_data() + tb.offset(first + t, sg);
      pdF[t] = dF->typed_data() + (first + t) * n * D * D;
    }
    by_dim(D, [&](auto d) {
      grad_weights_jvp_block<T, d.value>(x.typed_data() + tb.offset(first, sx),
                                         j.typed_data() + tb.offset(first, sj), pg, pdF, nt, n,
                                         K, i0, i1);
    });
  });
  return ffi::Error::Success();
}

// The internal force's tangent in (c, gsum, V) (force_weights_jvp_block): the directions of one
// (P, c, gsum, V) in one pass.
template <ffi::DataType DT>
ffi::Error ForceWeightsJvpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> P, ffi::Buffer<ffi::S32> j,
                               ffi::Buffer<DT> c, ffi::Buffer<DT> gsum, ffi::Buffer<DT> vol,
                               ffi::Buffer<DT> dc, ffi::Buffer<DT> dgsum, ffi::Buffer<DT> dvol,
                               ffi::ResultBuffer<DT> df) {
  using T = ffi::NativeType<DT>;
  constexpr int kA = TangentBatch::kMaxAxes;
  int64_t sP[kA], sj[kA], sc[kA], ss[kA], sV[kA], sdc[kA], sds[kA], sdV[kA], nd, groups, n, K;
  int D;
  TangentBatch tb;
  if (auto e = tangent_layout(df->dimensions(), 2,
                              {{P.dimensions(), 3, sP, true}, {j.dimensions(), 2, sj, true},
                               {c.dimensions(), 3, sc, true}, {gsum.dimensions(), 2, ss, true},
                               {vol.dimensions(), 1, sV, true}, {dc.dimensions(), 3, sdc, false},
                               {dgsum.dimensions(), 2, sds, false},
                               {dvol.dimensions(), 1, sdV, false}},
                              tb, nd, groups);
      e.failure())
    return e;
  if (auto e = tangent_dims(gsum.dimensions(), j.dimensions(), tb.L, n, K, D); e.failure())
    return e;
  direction_chunks(pool, groups, nd, n, [&](int64_t first, int nt, int64_t i0, int64_t i1) {
    const T* pdc[kDir];
    const T* pds[kDir];
    const T* pdV[kDir];
    T* pdf[kDir];
    for (int t = 0; t < nt; ++t) {
      pdc[t] = dc.typed_data() + tb.offset(first + t, sdc);
      pds[t] = dgsum.typed_data() + tb.offset(first + t, sds);
      pdV[t] = dvol.typed_data() + tb.offset(first + t, sdV);
      pdf[t] = df->typed_data() + (first + t) * n * D;
    }
    by_dim(D, [&](auto d) {
      force_weights_jvp_block<T, d.value>(
          P.typed_data() + tb.offset(first, sP), j.typed_data() + tb.offset(first, sj),
          c.typed_data() + tb.offset(first, sc), gsum.typed_data() + tb.offset(first, ss),
          vol.typed_data() + tb.offset(first, sV), pdc, pds, pdV, pdf, nt, n, K, i0, i1);
    });
  });
  return ffi::Error::Success();
}

// The contact solve of jsph.physics.contact.solve (see `_jacobi` there for the formulas): Jacobi sweeps, every
// constraint re-solved from the same velocities with its own impulse removed, then all applied,
// starting from the warm-start impulses P0 applied to vs.
template <typename T, int D>
void jacobi(T* __restrict vs, const int32_t* __restrict a, const int32_t* __restrict b,
            const T* __restrict nrm, const T* __restrict ulo, const T* __restrict uhi,
            const T* __restrict cap, const T* __restrict ws, const T* __restrict wt,
            const int32_t* __restrict ok, const T* __restrict ims, T vref,
            const T* __restrict P0, int64_t ns, int64_t ka, double tol, int64_t iters,
            bool accel, T* __restrict P, T* res, int32_t* it) {
  std::vector<T> dP(ka, T(0));
  std::vector<int64_t> list;
  for (int64_t k = 0; k < ka; ++k)
    if (ok[k] && a[k] < ns && b[k] < ns) list.push_back(k);
  for (int64_t k = 0; k < ka; ++k) P[k] = 0;
  for (int64_t k : list) {
    P[k] = P0[k];
    T* va = vs + int64_t(a[k]) * D;
    T* vb = vs + int64_t(b[k]) * D;
    for (int c = 0; c < D; ++c) {
      va[c] += ims[a[k]] * P[k] * nrm[k * D + c];
      vb[c] -= ims[b[k]] * P[k] * nrm[k * D + c];
    }
  }
  *res = 0;
  *it = 0;
  if (accel) {
    // Nesterov's extrapolation with gradient restart (`_jacobi`): each sweep re-solves every
    // constraint at Y = P + beta (P - P_prev), whose velocities are v(P) + beta (v(P) - v(P_prev))
    // (v is affine in P), and restarts the momentum when the step points uphill.
    std::vector<int64_t> parts;
    {
      std::vector<char> seen(ns, 0);
      for (int64_t k : list)
        for (int64_t p : {int64_t(a[k]), int64_t(b[k])})
          if (!seen[p]) { seen[p] = 1; parts.push_back(p); }
    }
    std::vector<T> Pm(P, P + ka), Y(ka, T(0)), vm(vs, vs + ns * D), vy(vs, vs + ns * D);
    T tk = 1;
    for (int64_t sweep = 0; sweep < iters; ++sweep) {
      const T tn = (T(1) + std::sqrt(T(1) + T(4) * tk * tk)) / T(2);
      const T beta = (tk - T(1)) / tn;
      for (int64_t p : parts)
        for (int c = 0; c < D; ++c)
          vy[p * D + c] = vs[p * D + c] + beta * (vs[p * D + c] - vm[p * D + c]);
      T rmax = 0, descent = 0;
      for (int64_t k : list) {
        Y[k] = P[k] + beta * (P[k] - Pm[k]);
        const T* va = vy.data() + int64_t(a[k]) * D;
        const T* vb = vy.data() + int64_t(b[k]) * D;
        T u = 0;
        for (int c = 0; c < D; ++c) u += nrm[k * D + c] * (va[c] - vb[c]);
        const T ub = u - Y[k] * ws[k];
        const T push = std::max(ulo[k] - ub, T(0)) / ws[k];
        const T pull = std::min(std::max(ub - uhi[k], T(0)) / ws[k], cap[k]);
        const T Pn = push - pull;
        dP[k] = Pn - Y[k];
        rmax = std::max(rmax, std::abs(dP[k]) * wt[k]);
        descent += ws[k] * dP[k] * (Pn - P[k]);
        Pm[k] = P[k];
        P[k] = Pn;
      }
      for (int64_t p : parts)
        for (int c = 0; c < D; ++c) {
          vm[p * D + c] = vs[p * D + c];
          vs[p * D + c] = vy[p * D + c];
        }
      for (int64_t k : list) {
        const T f = dP[k];
        T* va = vs + int64_t(a[k]) * D;
        T* vb = vs + int64_t(b[k]) * D;
        for (int c = 0; c < D; ++c) {
          va[c] += ims[a[k]] * f * nrm[k * D + c];
          vb[c] -= ims[b[k]] * f * nrm[k * D + c];
        }
      }
      tk = descent < T(0) ? T(1) : tn;
      const T r_now = rmax / vref;
      *res = r_now;
      *it = int32_t(sweep + 1);
      if (r_now < T(tol)) break;
    }
    return;
  }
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
                      ffi::Buffer<DT> P0, double tol, int64_t iters, int64_t accel,
                      ffi::ResultBuffer<DT> vs_out,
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
                       ok.typed_data(), ims.typed_data(), vr, P0.typed_data(), ns, ka, tol, iters,
                       accel != 0,
                       P->typed_data(), res->typed_data(), it->typed_data());
  });
  return ffi::Error::Success();
}

}  // namespace

// The pair-loop variant this process runs (simd::Isa: 0 portable, 1 AVX2, 2 AVX-512) and the
// best one the CPU supports, for jsph/native/library.py (simd_path) through ctypes.
extern "C" int64_t jsph_simd_isa() { return int64_t(jsph::simd::isa()); }
extern "C" int64_t jsph_simd_supported() { return int64_t(jsph::simd::supported()); }

// The hash of the native sources this library was compiled from (CMakeLists.txt at install
// time, jsph/native/library.py's developer build at run time, both with -DJSPH_SOURCE_HASH), so that
// jsph/native/library.py loads a library only for the sources beside it, never by its file name alone.
#ifndef JSPH_SOURCE_HASH
#define JSPH_SOURCE_HASH "unknown"
#endif
extern "C" const char* jsph_source_hash() { return JSPH_SOURCE_HASH; }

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
                                    .Attr<int64_t>("stored")                                  \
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
                                    .Attr<int64_t>("stored")                                  \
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
                                    .Attr<int64_t>("stored")                                  \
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
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphHourglassEnergyRefJvp##SUFFIX,                          \
                                HourglassEnergyRefJvpImpl<DT>,                                \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphHourglassEnergyGeoJvp##SUFFIX,                          \
                                HourglassEnergyGeoJvpImpl<DT>,                                \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphHourglassEnergyTangent##SUFFIX,                           \
                                HourglassEnergyTangentImpl<DT>,                               \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphGradGeoJvp##SUFFIX, GradGeoJvpImpl<DT>,                   \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphGradViscosityGeoJvp##SUFFIX, GradViscosityGeoJvpImpl<DT>, \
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
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphGradTangent##SUFFIX, GradTangentImpl<DT>,                 \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphGradViscosityTangent##SUFFIX, GradViscosityTangentImpl<DT>, \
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
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphForceGeoJvp##SUFFIX, ForceGeoJvpImpl<DT>,                 \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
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
                                    .Attr<int64_t>("stored")                                  \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphGradWeightsJvp##SUFFIX, GradWeightsJvpImpl<DT>,           \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphViscosityWeightsJvp##SUFFIX, ViscosityWeightsJvpImpl<DT>, \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphGradViscosityWeightsJvp##SUFFIX,                          \
                                GradViscosityWeightsJvpImpl<DT>,                              \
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
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphForceWeightsJvp##SUFFIX, ForceWeightsJvpImpl<DT>,         \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphViscosityJvp##SUFFIX, ViscosityJvpImpl<DT>,               \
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
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphGradViscosityJvp##SUFFIX, GradViscosityJvpImpl<DT>,       \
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
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>()                                   \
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
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("tol")                                      \
                                    .Attr<int64_t>("iters")                                   \
                                    .Attr<int64_t>("accel")                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<ffi::S32>>());

JSPH_HANDLERS(F32, ffi::F32)
JSPH_HANDLERS(F64, ffi::F64)
