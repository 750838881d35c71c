// Native transposes (reverse mode) of the linear pair sums of jsph.physics.sph, as XLA FFI custom
// calls (see jsph/native/ffi.py, `linear`'s `transpose`).
//
// Why: reverse mode transposes each linear pair sum. JAX's transpose of the pure-JAX slot loops
// turns every neighbour gather into a scatter-add over (n,) index arrays, which XLA's CPU
// backend runs element by element: on the quick sphere (2,053 particles, 92 slots) the
// transposes ran 10 to 40 times as long as the native forward loops, and they were most of a
// reverse-mode gradient (benchmarks/gradients.py). Here each pair is visited once and its
// contribution is added to the particle and to its neighbour in place.
//
// Each loop is the exact transpose of the pure function named beside it, reading the same stored
// pair weights (slot-major (K, n, ...); an empty slot points at the particle itself with zero
// weights and is skipped, as it adds exactly nothing):
//
//   jsph_grad_vjp       F_i = sum_k (x_j - x_i) (x) g_ki                  (`_grad_sum`, in x)
//                       xb_j += Fb_i g_ki,  xb_i -= Fb_i g_ki
//   jsph_force_vjp      f_i = V_i [P_i gsum_i + sum_k P_j c_ki]           (`_force_sum`, in P)
//                       Pb_i += V_i fb_i (x) gsum_i,  Pb_j += V_i fb_i (x) c_ki
//   jsph_hourglass_energy_vjp  s_i = sum_k hg delta,  Pi_i = sum_k hg delta (x) X_ij,
//                       delta = 1/2 (F_i + F_j) X_ij - (x_j - x_i)  (`_hourglass_energy_sums`, in
//                       (x, F)): with db = hg (sb_i + Pib_i X_ij),
//                       Fb_i += 1/2 db (x) X_ij,  Fb_j += 1/2 db (x) X_ij,  xb_i += db,  xb_j -= db
//   jsph_viscosity_vjp, jsph_grad_viscosity_vjp  the transposes of the tangent maps of
//                       jsph_viscosity_jvp and jsph_grad_viscosity_jvp in (dx, dv) at (x, v)
//                       (native_pairs.cc, viscosity_jvp_block): per pair, with its e, r, P, mu, c,
//                         mub = c (Ab.e + 2 mu Bb.e),  eb = c (mu Ab + mu^2 Bb),
//                         dxb_ij = (eb - e (e.eb)) / r + mub (h v_ij - 2 mu x_ij) / P
//                                  [- Fb_i g_ki with kGrad],
//                         dvb_ij = mub h x_ij / P,
//                       then dxb_i += dxb_ij, dxb_j -= dxb_ij (and the same for dv).
//
// and, for a rollout that updates its reference (jsph.physics.traced_reference), the transposes
// of the tangents in the stored pair weights:
//
//   jsph_grad_weights_vjp      F in g:  gb_ki = Fb_i^T (x_j - x_i)
//   jsph_viscosity_weights_vjp the viscosity sums in dwdr:  wb_ki = [on] m_j mu (Ab_i + mu Bb_i).e
//   jsph_grad_viscosity_weights_vjp  both, in (g, dwdr)
//   jsph_hourglass_energy_ref_vjp  the hourglass sums in (X, hg) (native_pairs.cc,
//                       hourglass_energy_ref_jvp_block): with wb = sb_i + Pib_i X_ij,
//                       hgb_ki = wb.delta,  Xb_ij = hg (1/2 (F_i + F_j)^T wb + Pib_i^T delta),
//                       Xb_j += Xb_ij,  Xb_i -= Xb_ij
//   jsph_hourglass_energy_geo_vjp  the same in (X, V) with hg = V_i V_j W(R) / R^2 formed from
//                       them (`sph._hourglass_weights`, as the packed loops recompute it), then
//                       hg's own transpose: Xb_ij += hgb dhg/dX_ij, Vb_i, Vb_j += hgb hg / V
//   jsph_force_weights_vjp  the internal force in (c, gsum, V):  cb_ki = V_i P_j^T fb_i,
//                       gsumb_i = V_i P_i^T fb_i,  Vb_i = fb_i.(P_i gsum_i + sum_k P_j c_ki)
//
// The loops that add to a neighbour's row run over fixed particle ranges into buffers of their
// own, summed in a fixed order (scatter_chunks), so a gradient is the same to the bit from run
// to run and at any thread count; the weights' transposes write one value per slot and run in
// parallel blocks. tests/test_native_tangents.py checks every transpose against the pure-JAX
// one (float64, 1e-10, irregular reference, 2-D and 3-D).
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <utility>
#include <vector>

#include "native_common.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using jsph::by_dim;
using jsph::kBlock;
using jsph::parallel_blocks;

// A transpose adds each pair's contribution to the particle and to its neighbour, whose row
// another block may own. So the particles are cut into kChunks fixed ranges; each range's pairs
// add into a zeroed (n, m) buffer of its own (in parallel), and the outputs are the buffers
// summed in range order. Neither the ranges nor the order depend on the thread count: a
// gradient is the same to the bit from run to run and on any pool. body(i0, i1, acc) adds the
// pairs of the particles [i0, i1) into acc; outs are (pointer, columns) with m columns in all,
// the buffer's row holding them one after the other.
constexpr int64_t kChunks = 8;

template <typename T, class Body>
void scatter_chunks(ffi::ThreadPool& pool, int64_t n, std::initializer_list<std::pair<T*, int>> outs,
                    Body&& body) {
  const std::vector<std::pair<T*, int>> ov(outs);
  int m = 0;
  for (const auto& o : ov) m += o.second;
  const int64_t C = std::max<int64_t>(1, std::min<int64_t>(kChunks, (n + kBlock - 1) / kBlock));
  std::vector<T> buf(size_t(C * n * m), T(0));
  parallel_blocks(pool, C * kBlock, [&](int64_t b0, int64_t) {
    const int64_t c = b0 / kBlock;
    body(c * n / C, (c + 1) * n / C, buf.data() + c * n * m);
  });
  parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
    for (int64_t i = i0; i < i1; ++i) {
      int q0 = 0;
      for (const auto& [out, mq] : ov) {
        for (int q = 0; q < mq; ++q) {
          T s = 0;
          for (int64_t c = 0; c < C; ++c) s += buf[size_t((c * n + i) * m + q0 + q)];
          out[i * mq + q] = s;
        }
        q0 += mq;
      }
    }
  });
}

template <typename T, int D>
void grad_vjp_range(const T* __restrict Fb, const int32_t* __restrict j, const T* __restrict g,
                    T* __restrict xb, int64_t n, int64_t K, int64_t i0, int64_t i1) {
  for (int64_t k = 0; k < K; ++k) {
    const int32_t* jk = j + k * n;
    const T* gk = g + k * n * D;
    for (int64_t i = i0; i < i1; ++i) {
      const int64_t jj = jk[i];
      if (jj == i) continue;
      for (int a = 0; a < D; ++a) {
        T u = 0;
        for (int b = 0; b < D; ++b) u += Fb[(i * D + a) * D + b] * gk[i * D + b];
        xb[jj * D + a] += u;
        xb[i * D + a] -= u;
      }
    }
  }
}

template <typename T, int D>
void force_vjp_range(const T* __restrict fb, const int32_t* __restrict j, const T* __restrict c,
                     const T* __restrict gsum, const T* __restrict vol, T* __restrict Pb,
                     int64_t n, int64_t K, int64_t i0, int64_t i1) {
  for (int64_t i = i0; i < i1; ++i)
    for (int a = 0; a < D; ++a)
      for (int b = 0; b < D; ++b)
        Pb[(i * D + a) * D + b] += vol[i] * fb[i * D + a] * gsum[i * D + b];
  for (int64_t k = 0; k < K; ++k) {
    const int32_t* jk = j + k * n;
    const T* ck = c + k * n * D;
    for (int64_t i = i0; i < i1; ++i) {
      const int64_t jj = jk[i];
      if (jj == i) continue;
      for (int a = 0; a < D; ++a) {
        const T q = vol[i] * fb[i * D + a];
        for (int b = 0; b < D; ++b) Pb[(jj * D + a) * D + b] += q * ck[i * D + b];
      }
    }
  }
}

template <typename T, int D>
void hourglass_energy_vjp_range(const T* __restrict sb, const T* __restrict Pib,
                                const int32_t* __restrict j, const T* __restrict X,
                                const T* __restrict hg, T* __restrict acc, int64_t n, int64_t K,
                                int64_t i0, int64_t i1) {
  constexpr int M = D + D * D;           // per particle: xb (D), then Fb (D x D)
  for (int64_t k = 0; k < K; ++k) {
    const int32_t* jk = j + k * n;
    const T* hk = hg + k * n;
    for (int64_t i = i0; i < i1; ++i) {
      const int64_t jj = jk[i];
      if (jj == i) continue;
      T Xk[D];
      for (int b = 0; b < D; ++b) Xk[b] = X[jj * D + b] - X[i * D + b];
      for (int a = 0; a < D; ++a) {
        T w = sb[i * D + a];
        for (int b = 0; b < D; ++b) w += Pib[(i * D + a) * D + b] * Xk[b];
        const T db = hk[i] * w;
        acc[i * M + a] += db;
        acc[jj * M + a] -= db;
        for (int b = 0; b < D; ++b) {
          const T half = T(0.5) * db * Xk[b];
          acc[i * M + D + a * D + b] += half;
          acc[jj * M + D + a * D + b] += half;
        }
      }
    }
  }
}

// The transpose of viscosity_jvp_block (native_pairs.cc) in (dx, dv): the pair's quantities as
// there (the switch and r^2 > 0 in `on`, c = 0 where it is off), then the adjoint of each line of
// its tangent, last line first.
template <typename T, int D, bool kGrad>
void viscosity_vjp_range(const T* __restrict x, const T* __restrict v, const T* __restrict m,
                        const int32_t* __restrict j, const T* __restrict g,
                        const T* __restrict dwdr, const T* __restrict Fb,
                        const T* __restrict Ab, const T* __restrict Bb, T h,
                        T* __restrict acc, int64_t n, int64_t K, int64_t i0, int64_t i1) {
  constexpr int M = 2 * D;               // per particle: dxb (D), then dvb (D)
  const T eps2 = T(0.01) * h * h;
  for (int64_t k = 0; k < K; ++k) {
    const int32_t* jk = j + k * n;
    const T* wk = dwdr + k * n;
    const T* gk = kGrad ? g + k * n * D : nullptr;
    for (int64_t i = i0; i < i1; ++i) {
      const int64_t jj = jk[i];
      if (jj == i) continue;
      T xij[D], vij[D], r2 = 0, vr = 0;
      for (int a = 0; a < D; ++a) {
        xij[a] = x[i * D + a] - x[jj * D + a];
        vij[a] = v[i * D + a] - v[jj * D + a];
        r2 += xij[a] * xij[a];
        vr += vij[a] * xij[a];
      }
      T xb_ij[D] = {}, vb_ij[D] = {};
      if ((vr < 0) && (r2 > 0)) {
        const T P = r2 + eps2, mu = h * vr / P, s = T(1) / std::sqrt(r2);
        const T c = m[jj] * wk[i];
        T e[D], eb[D], Ae = 0, Be = 0, eeb = 0;
        for (int a = 0; a < D; ++a) {
          e[a] = xij[a] * s;
          Ae += Ab[i * D + a] * e[a];
          Be += Bb[i * D + a] * e[a];
        }
        for (int a = 0; a < D; ++a) {
          eb[a] = c * (mu * Ab[i * D + a] + mu * mu * Bb[i * D + a]);
          eeb += e[a] * eb[a];
        }
        const T mub = c * (Ae + T(2) * mu * Be);
        const T vrb = mub * h / P, r2b = -mub * mu / P;   // dmu = (h dvr - mu dr2) / P
        for (int a = 0; a < D; ++a) {
          xb_ij[a] = (eb[a] - e[a] * eeb) * s + T(2) * r2b * xij[a] + vrb * vij[a];
          vb_ij[a] = vrb * xij[a];
        }
      }
      if constexpr (kGrad)
        for (int a = 0; a < D; ++a)
          for (int b = 0; b < D; ++b) xb_ij[a] -= Fb[(i * D + a) * D + b] * gk[i * D + b];
      for (int a = 0; a < D; ++a) {
        acc[i * M + a] += xb_ij[a];
        acc[jj * M + a] -= xb_ij[a];
        acc[i * M + D + a] += vb_ij[a];
        acc[jj * M + D + a] -= vb_ij[a];
      }
    }
  }
}

// The transposes of the viscosity sums (kVisc) and of F (kGrad) in their stored weights, per slot:
// wb_ki = [on] m_j mu (Ab_i + mu Bb_i).e (e = x_ij / r, as viscosity_weights_jvp_block forms the
// pair) and gb_ki = Fb_i^T (x_j - x_i).
template <typename T, int D, bool kGrad, bool kVisc>
void weights_vjp_block(const T* __restrict x, const T* __restrict v, const T* __restrict m,
                       const int32_t* __restrict j, const T* __restrict Fb,
                       const T* __restrict Ab, const T* __restrict Bb, T h, T* __restrict gb,
                       T* __restrict wb, int64_t n, int64_t K, int64_t i0, int64_t i1) {
  const T eps2 = T(0.01) * h * h;
  for (int64_t k = 0; k < K; ++k) {
    const int32_t* jk = j + k * n;
    for (int64_t i = i0; i < i1; ++i) {
      const int64_t jj = jk[i];
      if constexpr (kGrad)
        for (int b = 0; b < D; ++b) {
          T u = 0;
          for (int a = 0; a < D; ++a)
            u += Fb[(i * D + a) * D + b] * (x[jj * D + a] - x[i * D + a]);
          gb[(k * n + i) * D + b] = u;
        }
      if constexpr (kVisc) {
        T xij[D], r2 = 0, vr = 0;
        for (int a = 0; a < D; ++a) {
          xij[a] = x[i * D + a] - x[jj * D + a];
          r2 += xij[a] * xij[a];
          vr += (v[i * D + a] - v[jj * D + a]) * xij[a];
        }
        T w = 0;
        if ((vr < 0) && (r2 > 0)) {
          const T mu = h * vr / (r2 + eps2), s = T(1) / std::sqrt(r2);
          T q = 0;
          for (int a = 0; a < D; ++a) q += (Ab[i * D + a] + mu * Bb[i * D + a]) * xij[a] * s;
          w = m[jj] * mu * q;
        }
        wb[k * n + i] = w;
      }
    }
  }
}

// The cubic spline of Eq. (6) and its radial derivative at r = q h (jsph.core.kernel.w, dw_dr).
template <typename T, int D>
inline void spline(T q, T h, T& w, T& dw) {
  const T C = D == 3 ? T(1) / (T(M_PI) * h * h * h) : T(10) / (T(7) * T(M_PI) * h * h);
  if (q <= T(1)) {
    w = C * T(1.5) * (T(2) / T(3) - q * q + T(0.5) * q * q * q);
    dw = C / h * T(1.5) * (T(-2) * q + T(1.5) * q * q);
  } else {
    const T u = std::max(T(2) - q, T(0));
    w = C * T(0.25) * u * u * u;
    dw = C / h * T(-0.75) * u * u;
  }
}

// hourglass_energy_ref_vjp_loop with hg formed from (X, V) and its transpose added (kGeo), or
// read (the stored weights, hgb written per slot).
template <typename T, int D, bool kGeo>
void hourglass_energy_ref_vjp_range(const T* __restrict x, const T* __restrict F,
                                    const int32_t* __restrict j, const T* __restrict X,
                                    const T* __restrict hg, const T* __restrict vol, T h,
                                    const T* __restrict sb, const T* __restrict Pib,
                                    T* __restrict acc, T* __restrict hgb, int64_t n, int64_t K,
                                    int64_t i0, int64_t i1) {
  constexpr int M = kGeo ? D + 1 : D;    // per particle: Xb (D), then with kGeo Vb
  for (int64_t k = 0; k < K; ++k) {
    const int32_t* jk = j + k * n;
    for (int64_t i = i0; i < i1; ++i) {
      const int64_t jj = jk[i];
      if (jj == i) {
        if constexpr (!kGeo) hgb[k * n + i] = T(0);
        continue;
      }
      T Xk[D], Fs[D * D], dl[D], wb[D], R2 = 0;
      for (int b = 0; b < D; ++b) {
        Xk[b] = X[jj * D + b] - X[i * D + b];
        R2 += Xk[b] * Xk[b];
      }
      T hk, W = 0, dW = 0;
      if constexpr (kGeo) {
        if (!(R2 > 0)) continue;
        spline<T, D>(std::sqrt(R2) / h, h, W, dW);
        hk = vol[i] * vol[jj] * W / R2;
      } else {
        hk = hg[k * n + i];
      }
      T hb = 0;
      for (int a = 0; a < D; ++a) {
        T pred = 0;
        for (int b = 0; b < D; ++b) {
          Fs[a * D + b] = F[(i * D + a) * D + b] + F[(jj * D + a) * D + b];
          pred += Fs[a * D + b] * Xk[b];
        }
        dl[a] = T(0.5) * pred - (x[jj * D + a] - x[i * D + a]);
        wb[a] = sb[i * D + a];
        for (int b = 0; b < D; ++b) wb[a] += Pib[(i * D + a) * D + b] * Xk[b];
        hb += wb[a] * dl[a];
      }
      // hg = V_i V_j W(R) / R^2:  dhg/dX_ij = V_i V_j (W'(R) / R - 2 W / R^2) / R^2 X_ij
      T g = 0;
      if constexpr (kGeo) {
        const T R = std::sqrt(R2);
        g = hb * vol[i] * vol[jj] * (dW / R - T(2) * W / R2) / R2;
        acc[i * M + D] += hb * vol[jj] * W / R2;
        acc[jj * M + D] += hb * vol[i] * W / R2;
      } else {
        hgb[k * n + i] = hb;
      }
      for (int b = 0; b < D; ++b) {
        T u = 0;
        for (int a = 0; a < D; ++a)
          u += T(0.5) * wb[a] * Fs[a * D + b] + Pib[(i * D + a) * D + b] * dl[a];
        const T xb = hk * u + g * Xk[b];
        acc[jj * M + b] += xb;
        acc[i * M + b] -= xb;
      }
    }
  }
}

template <typename T, int D>
void force_weights_vjp_block(const T* __restrict P, const int32_t* __restrict j,
                             const T* __restrict c, const T* __restrict gsum,
                             const T* __restrict vol, const T* __restrict fb, T* __restrict cb,
                             T* __restrict gsumb, T* __restrict volb, int64_t n, int64_t K,
                             int64_t i0, int64_t i1) {
  for (int64_t i = i0; i < i1; ++i) {
    T s = 0;
    for (int b = 0; b < D; ++b) {
      T u = 0, own = 0;
      for (int a = 0; a < D; ++a) {
        u += fb[i * D + a] * P[(i * D + a) * D + b];
        own += P[(i * D + b) * D + a] * gsum[i * D + a];
      }
      gsumb[i * D + b] = vol[i] * u;
      s += fb[i * D + b] * own;
    }
    volb[i] = s;
  }
  for (int64_t k = 0; k < K; ++k) {
    const int32_t* jk = j + k * n;
    const T* ck = c + k * n * D;
    for (int64_t i = i0; i < i1; ++i) {
      const T* Pj = P + int64_t(jk[i]) * D * D;
      T s = 0;
      for (int b = 0; b < D; ++b) {
        T u = 0, nb = 0;
        for (int a = 0; a < D; ++a) {
          u += fb[i * D + a] * Pj[a * D + b];
          nb += Pj[b * D + a] * ck[i * D + a];
        }
        cb[(k * n + i) * D + b] = vol[i] * u;
        s += fb[i * D + b] * nb;
      }
      volb[i] += s;
    }
  }
}

// Shapes: a per-particle array (n, D, ...) and j (K, n); D from the axis after n.
ffi::Error Dims(ffi::AnyBuffer::Dimensions ad, ffi::AnyBuffer::Dimensions jd, int64_t& n,
                int64_t& K, int& D) {
  if (ad.size() < 2 || jd.size() != 2) return ffi::Error::InvalidArgument("jsph: bad ranks");
  n = ad[0];
  D = int(ad[1]);
  K = jd[0];
  if (jd[1] != n) return ffi::Error::InvalidArgument("jsph: j must be (K, n)");
  if (D != 2 && D != 3) return ffi::Error::InvalidArgument("jsph: dimension must be 2 or 3");
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error GradVjpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> Fb, ffi::Buffer<ffi::S32> j,
                       ffi::Buffer<DT> g, ffi::ResultBuffer<DT> xb) {
  using T = ffi::NativeType<DT>;
  int64_t n, K;
  int D;
  if (auto e = Dims(Fb.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  by_dim(D, [&](auto d) {
    scatter_chunks<T>(pool, n, {{xb->typed_data(), d.value}}, [&](int64_t i0, int64_t i1, T* acc) {
      grad_vjp_range<T, d.value>(Fb.typed_data(), j.typed_data(), g.typed_data(), acc, n, K, i0,
                                 i1);
    });
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error ForceVjpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> fb, ffi::Buffer<ffi::S32> j,
                        ffi::Buffer<DT> c, ffi::Buffer<DT> gsum, ffi::Buffer<DT> vol,
                        ffi::ResultBuffer<DT> Pb) {
  using T = ffi::NativeType<DT>;
  int64_t n, K;
  int D;
  if (auto e = Dims(fb.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  by_dim(D, [&](auto d) {
    constexpr int DD = d.value * d.value;
    scatter_chunks<T>(pool, n, {{Pb->typed_data(), DD}}, [&](int64_t i0, int64_t i1, T* acc) {
      force_vjp_range<T, d.value>(fb.typed_data(), j.typed_data(), c.typed_data(),
                                  gsum.typed_data(), vol.typed_data(), acc, n, K, i0, i1);
    });
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error HourglassEnergyVjpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> sb,
                                  ffi::Buffer<DT> Pib, ffi::Buffer<ffi::S32> j,
                                  ffi::Buffer<DT> X, ffi::Buffer<DT> hg,
                                  ffi::ResultBuffer<DT> xb, ffi::ResultBuffer<DT> Fb) {
  using T = ffi::NativeType<DT>;
  int64_t n, K;
  int D;
  if (auto e = Dims(sb.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  by_dim(D, [&](auto d) {
    constexpr int DD = d.value * d.value;
    scatter_chunks<T>(pool, n, {{xb->typed_data(), d.value}, {Fb->typed_data(), DD}},
                      [&](int64_t i0, int64_t i1, T* acc) {
                        hourglass_energy_vjp_range<T, d.value>(
                            sb.typed_data(), Pib.typed_data(), j.typed_data(), X.typed_data(),
                            hg.typed_data(), acc, n, K, i0, i1);
                      });
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error ViscosityVjpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v, ffi::Buffer<DT> m,
                            ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> dwdr, ffi::Buffer<DT> Ab,
                            ffi::Buffer<DT> Bb, double h, ffi::ResultBuffer<DT> dxb,
                            ffi::ResultBuffer<DT> dvb) {
  int64_t n, K;
  int D;
  if (auto e = Dims(x.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  using T = ffi::NativeType<DT>;
  by_dim(D, [&](auto d) {
    scatter_chunks<T>(pool, n, {{dxb->typed_data(), d.value}, {dvb->typed_data(), d.value}},
                      [&](int64_t i0, int64_t i1, T* acc) {
                        viscosity_vjp_range<T, d.value, false>(
                            x.typed_data(), v.typed_data(), m.typed_data(), j.typed_data(),
                            nullptr, dwdr.typed_data(), nullptr, Ab.typed_data(),
                            Bb.typed_data(), T(h), acc, n, K, i0, i1);
                      });
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error GradViscosityVjpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v, ffi::Buffer<DT> m,
                                ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> g,
                                ffi::Buffer<DT> dwdr, ffi::Buffer<DT> Fb, ffi::Buffer<DT> Ab,
                                ffi::Buffer<DT> Bb, double h, ffi::ResultBuffer<DT> dxb,
                                ffi::ResultBuffer<DT> dvb) {
  int64_t n, K;
  int D;
  if (auto e = Dims(x.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  using T = ffi::NativeType<DT>;
  by_dim(D, [&](auto d) {
    scatter_chunks<T>(pool, n, {{dxb->typed_data(), d.value}, {dvb->typed_data(), d.value}},
                      [&](int64_t i0, int64_t i1, T* acc) {
                        viscosity_vjp_range<T, d.value, true>(
                            x.typed_data(), v.typed_data(), m.typed_data(), j.typed_data(),
                            g.typed_data(), dwdr.typed_data(), Fb.typed_data(), Ab.typed_data(),
                            Bb.typed_data(), T(h), acc, n, K, i0, i1);
                      });
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT, bool kGrad, bool kVisc>
ffi::Error weights_vjp_call(ffi::ThreadPool& pool, ffi::Buffer<DT>& x, const ffi::Buffer<DT>* v,
                            const ffi::Buffer<DT>* m, ffi::Buffer<ffi::S32>& j,
                            const ffi::Buffer<DT>* Fb, const ffi::Buffer<DT>* Ab,
                            const ffi::Buffer<DT>* Bb, double h, ffi::ResultBuffer<DT>* gb,
                            ffi::ResultBuffer<DT>* wb) {
  using T = ffi::NativeType<DT>;
  int64_t n, K;
  int D;
  if (auto e = Dims(x.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  auto data = [](const ffi::Buffer<DT>* b) { return b ? b->typed_data() : nullptr; };
  T* pg = gb ? (*gb)->typed_data() : nullptr;
  T* pw = wb ? (*wb)->typed_data() : nullptr;
  parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
    by_dim(D, [&](auto d) {
      weights_vjp_block<T, d.value, kGrad, kVisc>(x.typed_data(), data(v), data(m),
                                                  j.typed_data(), data(Fb), data(Ab), data(Bb),
                                                  T(h), pg, pw, n, K, i0, i1);
    });
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error GradWeightsVjpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<ffi::S32> j,
                              ffi::Buffer<DT> Fb, ffi::ResultBuffer<DT> gb) {
  return weights_vjp_call<DT, true, false>(pool, x, nullptr, nullptr, j, &Fb, nullptr, nullptr,
                                           0.0, &gb, nullptr);
}

template <ffi::DataType DT>
ffi::Error ViscosityWeightsVjpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v,
                                   ffi::Buffer<DT> m, ffi::Buffer<ffi::S32> j,
                                   ffi::Buffer<DT> Ab, ffi::Buffer<DT> Bb, double h,
                                   ffi::ResultBuffer<DT> wb) {
  return weights_vjp_call<DT, false, true>(pool, x, &v, &m, j, nullptr, &Ab, &Bb, h, nullptr,
                                           &wb);
}

template <ffi::DataType DT>
ffi::Error GradViscosityWeightsVjpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x,
                                       ffi::Buffer<DT> v, ffi::Buffer<DT> m,
                                       ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> Fb,
                                       ffi::Buffer<DT> Ab, ffi::Buffer<DT> Bb, double h,
                                       ffi::ResultBuffer<DT> gb, ffi::ResultBuffer<DT> wb) {
  return weights_vjp_call<DT, true, true>(pool, x, &v, &m, j, &Fb, &Ab, &Bb, h, &gb, &wb);
}

template <ffi::DataType DT>
ffi::Error HourglassEnergyRefVjpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> F,
                                     ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> X,
                                     ffi::Buffer<DT> hg, ffi::Buffer<DT> sb,
                                     ffi::Buffer<DT> Pib, ffi::ResultBuffer<DT> Xb,
                                     ffi::ResultBuffer<DT> hgb) {
  int64_t n, K;
  int D;
  if (auto e = Dims(x.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  using T = ffi::NativeType<DT>;
  by_dim(D, [&](auto d) {
    scatter_chunks<T>(pool, n, {{Xb->typed_data(), d.value}}, [&](int64_t i0, int64_t i1, T* acc) {
      hourglass_energy_ref_vjp_range<T, d.value, false>(
          x.typed_data(), F.typed_data(), j.typed_data(), X.typed_data(), hg.typed_data(),
          nullptr, T(0), sb.typed_data(), Pib.typed_data(), acc, hgb->typed_data(), n, K, i0,
          i1);
    });
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error HourglassEnergyGeoVjpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> F,
                                     ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> X,
                                     ffi::Buffer<DT> vol, ffi::Buffer<DT> sb,
                                     ffi::Buffer<DT> Pib, double h, ffi::ResultBuffer<DT> Xb,
                                     ffi::ResultBuffer<DT> volb) {
  int64_t n, K;
  int D;
  if (auto e = Dims(x.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  using T = ffi::NativeType<DT>;
  by_dim(D, [&](auto d) {
    scatter_chunks<T>(pool, n, {{Xb->typed_data(), d.value}, {volb->typed_data(), 1}},
                      [&](int64_t i0, int64_t i1, T* acc) {
                        hourglass_energy_ref_vjp_range<T, d.value, true>(
                            x.typed_data(), F.typed_data(), j.typed_data(), X.typed_data(),
                            nullptr, vol.typed_data(), T(h), sb.typed_data(), Pib.typed_data(),
                            acc, nullptr, n, K, i0, i1);
                      });
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error ForceWeightsVjpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> P, ffi::Buffer<ffi::S32> j,
                               ffi::Buffer<DT> c, ffi::Buffer<DT> gsum, ffi::Buffer<DT> vol,
                               ffi::Buffer<DT> fb, ffi::ResultBuffer<DT> cb,
                               ffi::ResultBuffer<DT> gsumb, ffi::ResultBuffer<DT> volb) {
  int64_t n, K;
  int D;
  if (auto e = Dims(gsum.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
    by_dim(D, [&](auto d) {
      force_weights_vjp_block<ffi::NativeType<DT>, d.value>(
          P.typed_data(), j.typed_data(), c.typed_data(), gsum.typed_data(), vol.typed_data(),
          fb.typed_data(), cb->typed_data(), gsumb->typed_data(), volb->typed_data(), n, K, i0,
          i1);
    });
  });
  return ffi::Error::Success();
}

}  // namespace

#define JSPH_ADJOINT_HANDLERS(SUFFIX, DT)                                                     \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphGradVjp##SUFFIX, GradVjpImpl<DT>,                         \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphForceVjp##SUFFIX, ForceVjpImpl<DT>,                       \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphHourglassEnergyVjp##SUFFIX, HourglassEnergyVjpImpl<DT>,   \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphViscosityVjp##SUFFIX, ViscosityVjpImpl<DT>,               \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphGradViscosityVjp##SUFFIX, GradViscosityVjpImpl<DT>,       \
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
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphGradWeightsVjp##SUFFIX, GradWeightsVjpImpl<DT>,           \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphViscosityWeightsVjp##SUFFIX, ViscosityWeightsVjpImpl<DT>, \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphGradViscosityWeightsVjp##SUFFIX,                          \
                                GradViscosityWeightsVjpImpl<DT>,                              \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Attr<double>("h")                                        \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphHourglassEnergyRefVjp##SUFFIX,                            \
                                HourglassEnergyRefVjpImpl<DT>,                                \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphHourglassEnergyGeoVjp##SUFFIX,                            \
                                HourglassEnergyGeoVjpImpl<DT>,                                \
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
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphForceWeightsVjp##SUFFIX, ForceWeightsVjpImpl<DT>,         \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());

JSPH_ADJOINT_HANDLERS(F32, ffi::F32)
JSPH_ADJOINT_HANDLERS(F64, ffi::F64)
