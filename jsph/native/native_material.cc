// Native CPU material-point update of jsph.physics.plasticity (Johnson–Cook, Eq. (9)), as an XLA FFI
// custom call (see jsph/native/).
//
// Why: the pure-JAX update is ~40 small elementwise kernels over (n, 3, 3) arrays whose minor
// axis of 3 does not vectorise, plus 24 fixed Newton iterations on every particle (fixed so that
// it traces and differentiates): the largest term of the pure-JAX impact step
// (results/step_terms.json). Here one pass per particle keeps everything in
// registers, and the Newton iteration of the radial return stops when it has converged (elastic
// particles, most of them, never enter it).
//
// Same formulas, in the same order, as jsph.physics.plasticity._material_point (which stays the reference
// and gives the derivatives):
//   Hughes–Winget increment, Cayley rotation of the deviator, elastic predictor, J2 radial return
//   solved for dp by safeguarded Newton (bisection when a step leaves the bracket), adiabatic
//   heating, pressure from the EOS of J, P = J sigma F^-T, the step's stress power (trapezoid) and
//   plastic work, and the Green-strain norm that triggers a reference update.
// The only difference is the early exit: the iteration stops once an iterate repeats to within
// 4 ulp (the pure-JAX loop runs all 24; both stop at the root to rounding).
//
//   inputs  c (17,) constants (order: jsph.physics.plasticity.MATERIAL_CONSTANTS), F_old, F_new (n, d, d),
//           sigma (n, 3, 3), P_old (n, d, d), p, T, J0, V (n,)
//   attrs   eos_index (jsph.physics.eos.EOS_CHOICES: 0 linear, 1 Mie–Grüneisen), softening (0/1), iterations (at most)
//   outputs sigma (n, 3, 3), P (n, d, d), p, pdot, T, de, dwp, strain (n,)
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>

#include "native_common.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using jsph::by_dim;
using jsph::parallel_blocks;

// Indices into the constants vector (jsph.physics.plasticity.MATERIAL_CONSTANTS).
enum { kE, kNu, kRho, kA, kB, kN, kC, kPdot0, kT0, kTmelt, kM, kTq, kCp, kDt, kC0, kS, kG0, kNc };

template <typename T>
inline T safe_pow(T x, T a) {   // x^a for x > 0, 0 otherwise (plasticity._safe_pow: exp(a ln x))
  return x > T(0) ? std::exp(a * std::log(x)) : T(0);
}

template <typename T>
inline T safe_sqrt(T x) {
  return x > T(0) ? std::sqrt(x) : T(0);
}

// 3x3 row-major helpers.
template <typename T>
inline T inv3(const T* A, T* out) {   // adjugate / det; det returned (plasticity._inv3)
  const T a = A[0], b = A[1], c = A[2], d = A[3], e = A[4], f = A[5], g = A[6], h = A[7],
          i = A[8];
  const T det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g);
  const T s = det != T(0) ? det : T(1);
  out[0] = (e * i - f * h) / s; out[1] = (c * h - b * i) / s; out[2] = (b * f - c * e) / s;
  out[3] = (f * g - d * i) / s; out[4] = (a * i - c * g) / s; out[5] = (c * d - a * f) / s;
  out[6] = (d * h - e * g) / s; out[7] = (b * g - a * h) / s; out[8] = (a * e - b * d) / s;
  return det;
}

template <typename T>
inline void mul3(const T* A, const T* B, T* C) {
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) {
      T s = 0;
      for (int k = 0; k < 3; ++k) s += A[r * 3 + k] * B[k * 3 + c];
      C[r * 3 + c] = s;
    }
}

template <typename T>
inline void dev3(T* A) {
  const T m = (A[0] + A[4] + A[8]) / T(3);
  A[0] -= m; A[4] -= m; A[8] -= m;
}

template <typename T, int D>
inline void embed3(const T* A, T* out) {   // (d, d) -> 3x3 with A_zz = 1 for d = 2
  for (int k = 0; k < 9; ++k) out[k] = T(0);
  out[8] = T(1);
  for (int r = 0; r < D; ++r)
    for (int c = 0; c < D; ++c) out[r * 3 + c] = A[r * D + c];
}

template <typename T>
struct Consts {
  T E, nu, rho0, A, B, N, C, pdot0, T0, Tm, M, tq, cp, dt, c0, s, g0, G, K;
  explicit Consts(const T* c)
      : E(c[kE]), nu(c[kNu]), rho0(c[kRho]), A(c[kA]), B(c[kB]), N(c[kN]), C(c[kC]),
        pdot0(c[kPdot0]), T0(c[kT0]), Tm(c[kTmelt]), M(c[kM]), tq(c[kTq]), cp(c[kCp]),
        dt(c[kDt]), c0(c[kC0]), s(c[kS]), g0(c[kG0]),
        G(c[kE] / (T(2) * (T(1) + c[kNu]))), K(c[kE] / (T(3) * (T(1) - T(2) * c[kNu]))) {}
};

// Eq. (9) radial return: dp >= 0 with q_tr - 3 G dp = sigma_Y(p + dp, dp/dt, T)
// (plasticity.radial_return and _flow_and_slope).
template <typename T>
T radial_return(const Consts<T>& k, T q_tr, T p, T therm, int64_t iterations) {
  const T y0 = (k.A + k.B * safe_pow(p, k.N)) * therm;   // rate factor 1 at pdot = 0
  if (!(q_tr > y0)) return T(0);
  T lo = 0, hi = q_tr / (T(3) * k.G);
  T x = T(0.5) * (lo + hi);
  const T eps = std::numeric_limits<T>::epsilon();
  for (int64_t it = 0; it < iterations; ++it) {
    const T pt = p + x;
    const T ptN = safe_pow(pt, k.N);
    const T ratio = x / k.dt / k.pdot0;
    const bool fast = ratio > T(1);
    const T lr = fast ? std::log(ratio) : T(0);
    const T hard = k.A + k.B * ptN;
    const T rate = T(1) + k.C * lr;
    const T y = hard * rate * therm;
    const T d_hard = k.B * k.N * ptN / std::max(pt, T(1e-12));
    const T d_rate = fast ? k.C / x : T(0);
    const T dy = (d_hard * rate + hard * d_rate) * therm;
    const T gx = q_tr - T(3) * k.G * x - y;
    if (gx > T(0)) lo = x; else hi = x;
    const T xn = x - gx / (-T(3) * k.G - dy);
    const T next = (xn >= lo && xn <= hi) ? xn : T(0.5) * (lo + hi);
    const bool converged = std::abs(next - x) <= T(4) * eps * std::abs(x);
    x = next;
    if (converged) break;
  }
  return x;
}

template <typename T>
T pressure(const Consts<T>& k, int64_t eos, T J, T heat_density) {   // jsph.physics.eos.pressure
  const T mu = T(1) / J - T(1);
  if (eos == 0) return k.K * mu;
  const T k0 = k.rho0 * k.c0 * k.c0;
  const T mu_c = std::max(mu, T(0));
  const T den = std::max(T(1) - (k.s - T(1)) * mu_c, T(0.05));
  const T p_comp = k0 * mu_c * (T(1) + (T(1) - T(0.5) * k.g0) * mu_c) / (den * den);
  return p_comp + k0 * std::min(mu, T(0)) + k.g0 * heat_density;
}

template <typename T, int D>
void material_block(const Consts<T>& k, int64_t eos, bool softening, int64_t iterations,
                    const T* Fo, const T* Fn, const T* sig, const T* Po, const T* pp, const T* TT,
                    const T* J0, const T* V, T* sig_out, T* P_out, T* p_out, T* pdot_out,
                    T* T_out, T* de_out, T* dwp_out, T* strain_out, int64_t i0, int64_t i1) {
  constexpr int DD = D * D;
  for (int64_t i = i0; i < i1; ++i) {
    T F3o[9], F3n[9], Fm[9], Fm_inv[9], dF[9], dL[9], Am[9], Am_inv[9], Bp[9], Q[9];
    embed3<T, D>(Fo + i * DD, F3o);
    embed3<T, D>(Fn + i * DD, F3n);
    for (int a = 0; a < 9; ++a) {
      Fm[a] = T(0.5) * (F3o[a] + F3n[a]);
      dF[a] = F3n[a] - F3o[a];
    }
    inv3(Fm, Fm_inv);
    mul3(dF, Fm_inv, dL);                                  // Hughes–Winget increment
    T dD[9];
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) {
        dD[r * 3 + c] = T(0.5) * (dL[r * 3 + c] + dL[c * 3 + r]);
        const T w = T(0.5) * (dL[r * 3 + c] - dL[c * 3 + r]);
        const T id = r == c ? T(1) : T(0);
        Am[r * 3 + c] = id - T(0.5) * w;
        Bp[r * 3 + c] = id + T(0.5) * w;
      }
    inv3(Am, Am_inv);
    mul3(Am_inv, Bp, Q);                                   // Cayley rotation
    T s_old[9], tmp[9], s_tr[9];
    for (int a = 0; a < 9; ++a) s_old[a] = sig[i * 9 + a];
    dev3(s_old);
    mul3(Q, s_old, tmp);
    for (int r = 0; r < 3; ++r)                            // (Q s) Q^T
      for (int c = 0; c < 3; ++c) {
        T s = 0;
        for (int m = 0; m < 3; ++m) s += tmp[r * 3 + m] * Q[c * 3 + m];
        s_tr[r * 3 + c] = s;
      }
    dev3(dD);
    T ss = 0;
    for (int a = 0; a < 9; ++a) {
      s_tr[a] += T(2) * k.G * dD[a];
      ss += s_tr[a] * s_tr[a];
    }
    const T q_tr = safe_sqrt(T(1.5) * ss);
    T therm = T(1);
    if (softening) {
      const T theta = std::min(std::max((TT[i] - k.T0) / (k.Tm - k.T0), T(0)), T(1));
      therm = T(1) - safe_pow(theta, k.M);
    }
    const T dp = radial_return(k, q_tr, pp[i], therm, iterations);
    const T scale = q_tr > T(0) ? T(1) - T(3) * k.G * dp / q_tr : T(1);
    const T q = q_tr - T(3) * k.G * dp;
    T Fn_inv[9];
    const T detF = inv3(F3n, Fn_inv);
    const T J = J0[i] * detF;
    const T rho = k.rho0 / J;
    const T heat_rate = k.tq / (rho * k.cp);
    const T T_new = TT[i] + heat_rate * q * dp;           // adiabatic heating
    const T heat_density = k.rho0 * k.cp * (T_new - k.T0);
    const T pres = pressure(k, eos, J, heat_density);
    T sn[9];
    for (int a = 0; a < 9; ++a) sn[a] = s_tr[a] * scale;
    sn[0] -= pres; sn[4] -= pres; sn[8] -= pres;
    for (int a = 0; a < 9; ++a) sig_out[i * 9 + a] = sn[a];
    T de = 0;
    for (int r = 0; r < D; ++r)                            // P = det F sigma F^-T, first d x d
      for (int c = 0; c < D; ++c) {
        T s = 0;
        for (int m = 0; m < 3; ++m) s += sn[r * 3 + m] * Fn_inv[c * 3 + m];
        const T P = detF * s;
        P_out[i * DD + r * D + c] = P;
        de += (Po[i * DD + r * D + c] + P) * dF[r * 3 + c];
      }
    p_out[i] = pp[i] + dp;
    pdot_out[i] = dp / k.dt;
    T_out[i] = T_new;
    de_out[i] = V[i] * T(0.5) * de;                        // stress power, trapezoid
    dwp_out[i] = V[i] * (detF * q * dp);                   // plastic work
    T e2 = 0;                                              // |E|, E = (F^T F - I)/2, d x d
    const T* F = Fn + i * DD;
    for (int r = 0; r < D; ++r)
      for (int c = 0; c < D; ++c) {
        T s = 0;
        for (int m = 0; m < D; ++m) s += F[m * D + r] * F[m * D + c];
        const T e = T(0.5) * (s - (r == c ? T(1) : T(0)));
        e2 += e * e;
      }
    strain_out[i] = safe_sqrt(e2);
  }
}

template <ffi::DataType DT>
ffi::Error MaterialImpl(ffi::ThreadPool pool, ffi::Buffer<DT> c, ffi::Buffer<DT> Fo,
                        ffi::Buffer<DT> Fn, ffi::Buffer<DT> sig, ffi::Buffer<DT> Po,
                        ffi::Buffer<DT> p, ffi::Buffer<DT> T_, ffi::Buffer<DT> J0,
                        ffi::Buffer<DT> V, int64_t eos, int64_t softening, int64_t iterations,
                        ffi::ResultBuffer<DT> sig_out, ffi::ResultBuffer<DT> P_out,
                        ffi::ResultBuffer<DT> p_out, ffi::ResultBuffer<DT> pdot_out,
                        ffi::ResultBuffer<DT> T_out, ffi::ResultBuffer<DT> de_out,
                        ffi::ResultBuffer<DT> dwp_out, ffi::ResultBuffer<DT> strain_out) {
  using T = ffi::NativeType<DT>;
  auto fd = Fn.dimensions();
  if (fd.size() != 3 || fd[1] != fd[2] || (fd[1] != 2 && fd[1] != 3))
    return ffi::Error::InvalidArgument("jsph_material: F must be (n, d, d) with d = 2 or 3");
  if (c.element_count() != kNc)
    return ffi::Error::InvalidArgument("jsph_material: constants vector of the wrong length");
  const int64_t n = fd[0];
  const Consts<T> k(c.typed_data());
  parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
    by_dim(int(fd[1]), [&](auto d) {
      material_block<T, d.value>(k, eos, softening != 0, iterations, Fo.typed_data(),
                                 Fn.typed_data(), sig.typed_data(), Po.typed_data(),
                                 p.typed_data(), T_.typed_data(), J0.typed_data(),
                                 V.typed_data(), sig_out->typed_data(), P_out->typed_data(),
                                 p_out->typed_data(), pdot_out->typed_data(),
                                 T_out->typed_data(), de_out->typed_data(),
                                 dwp_out->typed_data(), strain_out->typed_data(), i0, i1);
    });
  });
  return ffi::Error::Success();
}

}  // namespace

#define JSPH_MATERIAL_HANDLER(SUFFIX, DT)                                                     \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphMaterial##SUFFIX, MaterialImpl<DT>,                      \
                                ffi::Ffi::Bind()                                              \
                                    .Ctx<ffi::ThreadPool>()                                   \
                                    .Arg<ffi::Buffer<DT>>() /* c */                           \
                                    .Arg<ffi::Buffer<DT>>() /* F_old */                       \
                                    .Arg<ffi::Buffer<DT>>() /* F_new */                       \
                                    .Arg<ffi::Buffer<DT>>() /* sigma */                       \
                                    .Arg<ffi::Buffer<DT>>() /* P_old */                       \
                                    .Arg<ffi::Buffer<DT>>() /* p */                           \
                                    .Arg<ffi::Buffer<DT>>() /* T */                           \
                                    .Arg<ffi::Buffer<DT>>() /* J0 */                          \
                                    .Arg<ffi::Buffer<DT>>() /* V */                           \
                                    .Attr<int64_t>("eos_index")                                     \
                                    .Attr<int64_t>("softening")                               \
                                    .Attr<int64_t>("iterations")                              \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());

JSPH_MATERIAL_HANDLER(F32, ffi::F32)
JSPH_MATERIAL_HANDLER(F64, ffi::F64)
