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
// The loops are serial: a pair adds to its neighbour's row, which another block may own, and a
// serial loop adds in one fixed order, so a gradient is the same to the bit from run to run and
// at any thread count. tests/test_native_tangents.py checks every transpose against the pure-JAX
// one (float64, 1e-10, irregular reference, 2-D and 3-D).
#include <algorithm>
#include <cmath>
#include <cstdint>

#include "native_common.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using jsph::by_dim;

template <typename T, int D>
void grad_vjp_loop(const T* __restrict Fb, const int32_t* __restrict j, const T* __restrict g,
                   T* __restrict xb, int64_t n, int64_t K) {
  std::fill(xb, xb + n * D, T(0));
  for (int64_t k = 0; k < K; ++k) {
    const int32_t* jk = j + k * n;
    const T* gk = g + k * n * D;
    for (int64_t i = 0; i < n; ++i) {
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
void force_vjp_loop(const T* __restrict fb, const int32_t* __restrict j, const T* __restrict c,
                    const T* __restrict gsum, const T* __restrict vol, T* __restrict Pb,
                    int64_t n, int64_t K) {
  for (int64_t i = 0; i < n; ++i)
    for (int a = 0; a < D; ++a)
      for (int b = 0; b < D; ++b)
        Pb[(i * D + a) * D + b] = vol[i] * fb[i * D + a] * gsum[i * D + b];
  for (int64_t k = 0; k < K; ++k) {
    const int32_t* jk = j + k * n;
    const T* ck = c + k * n * D;
    for (int64_t i = 0; i < n; ++i) {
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
void hourglass_energy_vjp_loop(const T* __restrict sb, const T* __restrict Pib,
                               const int32_t* __restrict j, const T* __restrict X,
                               const T* __restrict hg, T* __restrict xb, T* __restrict Fb,
                               int64_t n, int64_t K) {
  std::fill(xb, xb + n * D, T(0));
  std::fill(Fb, Fb + n * D * D, T(0));
  for (int64_t k = 0; k < K; ++k) {
    const int32_t* jk = j + k * n;
    const T* hk = hg + k * n;
    for (int64_t i = 0; i < n; ++i) {
      const int64_t jj = jk[i];
      if (jj == i) continue;
      T Xk[D];
      for (int b = 0; b < D; ++b) Xk[b] = X[jj * D + b] - X[i * D + b];
      for (int a = 0; a < D; ++a) {
        T w = sb[i * D + a];
        for (int b = 0; b < D; ++b) w += Pib[(i * D + a) * D + b] * Xk[b];
        const T db = hk[i] * w;
        xb[i * D + a] += db;
        xb[jj * D + a] -= db;
        for (int b = 0; b < D; ++b) {
          const T half = T(0.5) * db * Xk[b];
          Fb[(i * D + a) * D + b] += half;
          Fb[(jj * D + a) * D + b] += half;
        }
      }
    }
  }
}

// The transpose of viscosity_jvp_block (native_pairs.cc) in (dx, dv): the pair's quantities as
// there (the switch and r^2 > 0 in `on`, c = 0 where it is off), then the adjoint of each line of
// its tangent, last line first.
template <typename T, int D, bool kGrad>
void viscosity_vjp_loop(const T* __restrict x, const T* __restrict v, const T* __restrict m,
                        const int32_t* __restrict j, const T* __restrict g,
                        const T* __restrict dwdr, const T* __restrict Fb,
                        const T* __restrict Ab, const T* __restrict Bb, T h,
                        T* __restrict dxb, T* __restrict dvb, int64_t n, int64_t K) {
  std::fill(dxb, dxb + n * D, T(0));
  std::fill(dvb, dvb + n * D, T(0));
  const T eps2 = T(0.01) * h * h;
  for (int64_t k = 0; k < K; ++k) {
    const int32_t* jk = j + k * n;
    const T* wk = dwdr + k * n;
    const T* gk = kGrad ? g + k * n * D : nullptr;
    for (int64_t i = 0; i < n; ++i) {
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
        dxb[i * D + a] += xb_ij[a];
        dxb[jj * D + a] -= xb_ij[a];
        dvb[i * D + a] += vb_ij[a];
        dvb[jj * D + a] -= vb_ij[a];
      }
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
ffi::Error GradVjpImpl(ffi::Buffer<DT> Fb, ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> g,
                       ffi::ResultBuffer<DT> xb) {
  int64_t n, K;
  int D;
  if (auto e = Dims(Fb.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  by_dim(D, [&](auto d) {
    grad_vjp_loop<ffi::NativeType<DT>, d.value>(Fb.typed_data(), j.typed_data(), g.typed_data(),
                                               xb->typed_data(), n, K);
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error ForceVjpImpl(ffi::Buffer<DT> fb, ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> c,
                        ffi::Buffer<DT> gsum, ffi::Buffer<DT> vol, ffi::ResultBuffer<DT> Pb) {
  int64_t n, K;
  int D;
  if (auto e = Dims(fb.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  by_dim(D, [&](auto d) {
    force_vjp_loop<ffi::NativeType<DT>, d.value>(fb.typed_data(), j.typed_data(), c.typed_data(),
                                                gsum.typed_data(), vol.typed_data(),
                                                Pb->typed_data(), n, K);
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error HourglassEnergyVjpImpl(ffi::Buffer<DT> sb, ffi::Buffer<DT> Pib,
                                  ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> X, ffi::Buffer<DT> hg,
                                  ffi::ResultBuffer<DT> xb, ffi::ResultBuffer<DT> Fb) {
  int64_t n, K;
  int D;
  if (auto e = Dims(sb.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  by_dim(D, [&](auto d) {
    hourglass_energy_vjp_loop<ffi::NativeType<DT>, d.value>(
        sb.typed_data(), Pib.typed_data(), j.typed_data(), X.typed_data(), hg.typed_data(),
        xb->typed_data(), Fb->typed_data(), n, K);
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error ViscosityVjpImpl(ffi::Buffer<DT> x, ffi::Buffer<DT> v, ffi::Buffer<DT> m,
                            ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> dwdr, ffi::Buffer<DT> Ab,
                            ffi::Buffer<DT> Bb, double h, ffi::ResultBuffer<DT> dxb,
                            ffi::ResultBuffer<DT> dvb) {
  int64_t n, K;
  int D;
  if (auto e = Dims(x.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  by_dim(D, [&](auto d) {
    viscosity_vjp_loop<ffi::NativeType<DT>, d.value, false>(
        x.typed_data(), v.typed_data(), m.typed_data(), j.typed_data(), nullptr,
        dwdr.typed_data(), nullptr, Ab.typed_data(), Bb.typed_data(),
        ffi::NativeType<DT>(h), dxb->typed_data(), dvb->typed_data(), n, K);
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error GradViscosityVjpImpl(ffi::Buffer<DT> x, ffi::Buffer<DT> v, ffi::Buffer<DT> m,
                                ffi::Buffer<ffi::S32> j, ffi::Buffer<DT> g,
                                ffi::Buffer<DT> dwdr, ffi::Buffer<DT> Fb, ffi::Buffer<DT> Ab,
                                ffi::Buffer<DT> Bb, double h, ffi::ResultBuffer<DT> dxb,
                                ffi::ResultBuffer<DT> dvb) {
  int64_t n, K;
  int D;
  if (auto e = Dims(x.dimensions(), j.dimensions(), n, K, D); e.failure()) return e;
  by_dim(D, [&](auto d) {
    viscosity_vjp_loop<ffi::NativeType<DT>, d.value, true>(
        x.typed_data(), v.typed_data(), m.typed_data(), j.typed_data(), g.typed_data(),
        dwdr.typed_data(), Fb.typed_data(), Ab.typed_data(), Bb.typed_data(),
        ffi::NativeType<DT>(h), dxb->typed_data(), dvb->typed_data(), n, K);
  });
  return ffi::Error::Success();
}

}  // namespace

#define JSPH_ADJOINT_HANDLERS(SUFFIX, DT)                                                     \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphGradVjp##SUFFIX, GradVjpImpl<DT>,                         \
                                ffi::Ffi::Bind()                                              \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphForceVjp##SUFFIX, ForceVjpImpl<DT>,                       \
                                ffi::Ffi::Bind()                                              \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphHourglassEnergyVjp##SUFFIX, HourglassEnergyVjpImpl<DT>,   \
                                ffi::Ffi::Bind()                                              \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                             \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Arg<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphViscosityVjp##SUFFIX, ViscosityVjpImpl<DT>,               \
                                ffi::Ffi::Bind()                                              \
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
                                    .Ret<ffi::Buffer<DT>>());

JSPH_ADJOINT_HANDLERS(F32, ffi::F32)
JSPH_ADJOINT_HANDLERS(F64, ffi::F64)
