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
// and defines the derivatives):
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
//
// jsph_material_jvp, the tangent loop: the same update on dual numbers (native_dual.h), up to
// kDir directions of one primal per pass (native_batch.h: the tangent ops' batch layout), with
// the radial return differentiated implicitly at the value loop's root dp = pdot dt as
// plasticity._return_tangent does (no iteration). Reference: plasticity._material_point_tangent.
//   inputs  the value loop's inputs, its pdot output, and the tangents dc ... dV of its inputs
//   outputs the tangents of its outputs
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>

#include "native_batch.h"
#include "native_common.h"
#include "native_dual.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using jsph::by_dim;
using jsph::parallel_blocks;

// Indices into the constants vector (jsph.physics.plasticity.MATERIAL_CONSTANTS).
enum { kE, kNu, kRho, kA, kB, kN, kC, kPdot0, kT0, kTmelt, kM, kTq, kCp, kDt, kC0, kS, kG0, kNc };

using jsph::Dual;
using jsph::value;
using jsph::vmax;
using jsph::vmin;
using std::exp;
using std::log;
using std::sqrt;

// The update is written once for a number type S: the value loop runs it with S = T (float or
// double), the tangent loop with S = Dual<T, nt> (native_dual.h: nt directions in one pass).

template <typename S>
inline S safe_pow(S x, S a) {   // x^a for x > 0, 0 otherwise (plasticity._safe_pow: exp(a ln x))
  return x > S(0) ? exp(a * log(x)) : S(0);
}

template <typename S>
inline S safe_sqrt(S x) {
  return x > S(0) ? sqrt(x) : S(0);
}

// 3x3 row-major helpers.
template <typename S>
inline S inv3(const S* A, S* out) {   // adjugate / det; det returned (plasticity._inv3)
  const S a = A[0], b = A[1], c = A[2], d = A[3], e = A[4], f = A[5], g = A[6], h = A[7],
          i = A[8];
  const S det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g);
  const S s = det != S(0) ? det : S(1);
  out[0] = (e * i - f * h) / s; out[1] = (c * h - b * i) / s; out[2] = (b * f - c * e) / s;
  out[3] = (f * g - d * i) / s; out[4] = (a * i - c * g) / s; out[5] = (c * d - a * f) / s;
  out[6] = (d * h - e * g) / s; out[7] = (b * g - a * h) / s; out[8] = (a * e - b * d) / s;
  return det;
}

template <typename S>
inline void mul3(const S* A, const S* B, S* C) {
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) {
      S s = A[r * 3] * B[c];
      for (int k = 1; k < 3; ++k) s += A[r * 3 + k] * B[k * 3 + c];
      C[r * 3 + c] = s;
    }
}

template <typename S>
inline void dev3(S* A) {
  const S m = (A[0] + A[4] + A[8]) / S(3);
  A[0] -= m; A[4] -= m; A[8] -= m;
}

template <typename S, int D>
inline void embed3(const S* A, S* out) {   // (d, d) -> 3x3 with A_zz = 1 for d = 2
  for (int k = 0; k < 9; ++k) out[k] = S(0);
  out[8] = S(1);
  for (int r = 0; r < D; ++r)
    for (int c = 0; c < D; ++c) out[r * 3 + c] = A[r * D + c];
}

template <typename S>
struct Consts {
  S E, nu, rho0, A, B, N, C, pdot0, T0, Tm, M, tq, cp, dt, c0, s, g0, G, K;
  explicit Consts(const S* c)
      : E(c[kE]), nu(c[kNu]), rho0(c[kRho]), A(c[kA]), B(c[kB]), N(c[kN]), C(c[kC]),
        pdot0(c[kPdot0]), T0(c[kT0]), Tm(c[kTmelt]), M(c[kM]), tq(c[kTq]), cp(c[kCp]),
        dt(c[kDt]), c0(c[kC0]), s(c[kS]), g0(c[kG0]),
        G(c[kE] / (S(2) * (S(1) + c[kNu]))), K(c[kE] / (S(3) * (S(1) - S(2) * c[kNu]))) {}
};

// Eq. (9) radial return: dp >= 0 with q_tr - 3 G dp = sigma_Y(p + dp, dp/dt, T)
// (plasticity.radial_return and _flow_and_slope). Values only: the tangent loop takes the root
// the value loop found and differentiates it implicitly (`return_tangent`).
template <typename T>
T radial_return(const Consts<T>& k, T q_tr, T p, T therm, int64_t iterations) {
  const T y0 = (k.A + k.B * safe_pow(p, k.N)) * therm;   // rate factor 1 at pdot = 0
  if (!(q_tr > y0)) return T(0);
  T lo = 0, hi = (q_tr - y0) / (T(3) * k.G);   // g(hi) <= 0: plasticity._newton_return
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

// The tangent of the root x of the radial return, implicit as plasticity._return_tangent:
// g(theta, x) = q_tr - 3 G x - sigma_Y(p + x, x / dt, T) = 0 at the root gives
// dx = -(dg/dtheta . dtheta) / (dg/dx) where yielding (x > 0), 0 where not.
template <typename T, int K>
Dual<T, K> return_tangent(const Consts<Dual<T, K>>& k, T x, Dual<T, K> q_tr, Dual<T, K> p,
                          Dual<T, K> therm) {
  using S = Dual<T, K>;
  if (!(x > T(0))) return S(0);
  const S ratio = S(x) / k.dt / k.pdot0;
  const S hard = k.A + k.B * safe_pow(p + S(x), k.N);
  const S rate = S(1) + k.C * (ratio > S(1) ? log(ratio) : S(0));
  const S g = q_tr - S(3) * k.G * S(x) - hard * rate * therm;
  // dg/dx at fixed theta, exact (d pt^N / d pt = N pt^N / pt, pt = p + x > 0 here).
  const T pt = value(p) + x, ptN = safe_pow(pt, value(k.N));
  const T r = x / value(k.dt) / value(k.pdot0);
  const T d_hard = value(k.B) * value(k.N) * ptN / pt;
  const T d_rate = r > T(1) ? value(k.C) / x : T(0);
  const T dgdx = -T(3) * value(k.G) -
                 (d_hard * value(rate) + value(hard) * d_rate) * value(therm);
  S out(x);
  for (int d = 0; d < K; ++d) out.d[d] = -g.d[d] / dgdx;
  return out;
}

template <typename S>
S pressure(const Consts<S>& k, int64_t eos, S J, S heat_density) {   // jsph.physics.eos.pressure
  const S mu = S(1) / J - S(1);
  if (eos == 0) return k.K * mu;
  const S k0 = k.rho0 * k.c0 * k.c0;
  const S mu_c = vmax(mu, S(0));
  const S den = vmax(S(1) - (k.s - S(1)) * mu_c, S(0.05));
  const S p_comp = k0 * mu_c * (S(1) + (S(1) - S(0.5) * k.g0) * mu_c) / (den * den);
  return p_comp + k0 * vmin(mu, S(0)) + k.g0 * heat_density;
}

// One material point (plasticity._material_point): F_old, F_new, P_old (D x D), sigma (3 x 3),
// p, T, J0, V in; sigma, P out, and out6 = (p, pdot, T, de, dwp, strain). `dp_of(q_tr, p,
// therm)` is the radial return: the Newton iteration in the value loop, the implicit tangent at
// the value loop's root in the tangent loop.
template <typename S, int D, class Return>
void material_point(const Consts<S>& k, int64_t eos, bool softening, const S* Fo, const S* Fn,
                    const S* sig, const S* Po, S p, S TT, S J0, S V, Return&& dp_of,
                    S* sig_out, S* P_out, S* out6) {
  S F3o[9], F3n[9], Fm[9], Fm_inv[9], dF[9], dL[9], Am[9], Am_inv[9], Bp[9], Q[9];
  embed3<S, D>(Fo, F3o);
  embed3<S, D>(Fn, F3n);
  for (int a = 0; a < 9; ++a) {
    Fm[a] = S(0.5) * (F3o[a] + F3n[a]);
    dF[a] = F3n[a] - F3o[a];
  }
  inv3(Fm, Fm_inv);
  mul3(dF, Fm_inv, dL);                                  // Hughes–Winget increment
  S dD[9];
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) {
      dD[r * 3 + c] = S(0.5) * (dL[r * 3 + c] + dL[c * 3 + r]);
      const S w = S(0.5) * (dL[r * 3 + c] - dL[c * 3 + r]);
      const S id = r == c ? S(1) : S(0);
      Am[r * 3 + c] = id - S(0.5) * w;
      Bp[r * 3 + c] = id + S(0.5) * w;
    }
  inv3(Am, Am_inv);
  mul3(Am_inv, Bp, Q);                                   // Cayley rotation
  S s_old[9], tmp[9], s_tr[9];
  for (int a = 0; a < 9; ++a) s_old[a] = sig[a];
  dev3(s_old);
  mul3(Q, s_old, tmp);
  for (int r = 0; r < 3; ++r)                            // (Q s) Q^T
    for (int c = 0; c < 3; ++c) {
      S s = tmp[r * 3] * Q[c * 3];
      for (int m = 1; m < 3; ++m) s += tmp[r * 3 + m] * Q[c * 3 + m];
      s_tr[r * 3 + c] = s;
    }
  dev3(dD);
  S ss(0);
  for (int a = 0; a < 9; ++a) {
    s_tr[a] += S(2) * k.G * dD[a];
    ss += s_tr[a] * s_tr[a];
  }
  const S q_tr = safe_sqrt(S(1.5) * ss);
  S therm(1);
  if (softening) {
    const S theta = vmin(vmax((TT - k.T0) / (k.Tm - k.T0), S(0)), S(1));
    therm = S(1) - safe_pow(theta, k.M);
  }
  const S dp = dp_of(q_tr, p, therm);
  const S scale = q_tr > S(0) ? S(1) - S(3) * k.G * dp / q_tr : S(1);
  const S q = q_tr - S(3) * k.G * dp;
  S Fn_inv[9];
  const S detF = inv3(F3n, Fn_inv);
  const S J = J0 * detF;
  const S rho = k.rho0 / J;
  const S heat_rate = k.tq / (rho * k.cp);
  const S T_new = TT + heat_rate * q * dp;               // adiabatic heating
  const S heat_density = k.rho0 * k.cp * (T_new - k.T0);
  const S pres = pressure(k, eos, J, heat_density);
  S sn[9];
  for (int a = 0; a < 9; ++a) sn[a] = s_tr[a] * scale;
  sn[0] -= pres; sn[4] -= pres; sn[8] -= pres;
  for (int a = 0; a < 9; ++a) sig_out[a] = sn[a];
  S de(0);
  for (int r = 0; r < D; ++r)                            // P = det F sigma F^-T, first d x d
    for (int c = 0; c < D; ++c) {
      S s = sn[r * 3] * Fn_inv[c * 3];
      for (int m = 1; m < 3; ++m) s += sn[r * 3 + m] * Fn_inv[c * 3 + m];
      const S P = detF * s;
      P_out[r * D + c] = P;
      de += (Po[r * D + c] + P) * dF[r * 3 + c];
    }
  S e2(0);                                               // |E|, E = (F^T F - I)/2, d x d
  for (int r = 0; r < D; ++r)
    for (int c = 0; c < D; ++c) {
      S s = Fn[r] * Fn[c];
      for (int m = 1; m < D; ++m) s += Fn[m * D + r] * Fn[m * D + c];
      const S e = S(0.5) * (s - (r == c ? S(1) : S(0)));
      e2 += e * e;
    }
  out6[0] = p + dp;
  out6[1] = dp / k.dt;
  out6[2] = T_new;
  out6[3] = V * S(0.5) * de;                             // stress power, trapezoid
  out6[4] = V * (detF * q * dp);                         // plastic work
  out6[5] = safe_sqrt(e2);
}

template <typename T, int D>
void material_block(const Consts<T>& k, int64_t eos, bool softening, int64_t iterations,
                    const T* Fo, const T* Fn, const T* sig, const T* Po, const T* pp, const T* TT,
                    const T* J0, const T* V, T* sig_out, T* P_out, T* const* out6,
                    int64_t i0, int64_t i1) {
  constexpr int DD = D * D;
  auto newton = [&](T q_tr, T p, T therm) { return radial_return(k, q_tr, p, therm, iterations); };
  for (int64_t i = i0; i < i1; ++i) {
    T o[6];
    material_point<T, D>(k, eos, softening, Fo + i * DD, Fn + i * DD, sig + i * 9, Po + i * DD,
                         pp[i], TT[i], J0[i], V[i], newton, sig_out + i * 9, P_out + i * DD, o);
    for (int a = 0; a < 6; ++a) out6[a][i] = o[a];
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
  T* const out6[6] = {p_out->typed_data(),  pdot_out->typed_data(), T_out->typed_data(),
                      de_out->typed_data(), dwp_out->typed_data(),  strain_out->typed_data()};
  parallel_blocks(pool, n, [&](int64_t i0, int64_t i1) {
    by_dim(int(fd[1]), [&](auto d) {
      material_block<T, d.value>(k, eos, softening != 0, iterations, Fo.typed_data(),
                                 Fn.typed_data(), sig.typed_data(), Po.typed_data(),
                                 p.typed_data(), T_.typed_data(), J0.typed_data(),
                                 V.typed_data(), sig_out->typed_data(), P_out->typed_data(),
                                 out6, i0, i1);
    });
  });
  return ffi::Error::Success();
}

// The tangent loop (material_jvp): the same point update on Dual<T, nt> numbers, nt directions
// of one primal per pass, the radial return differentiated at the value loop's root
// dp = pdot dt (`return_tangent`). Batched (TangentBatch): the primal arguments (c ... V, pdot)
// shared by the directions, the tangents (dc ... dV) one per direction.
template <typename T, int D, int NT>
void material_tangent_block(int64_t eos, bool softening, const T* const* prim,
                            const T* const (*tan)[9], T* const (*out)[8], int64_t i0,
                            int64_t i1) {
  using S = Dual<T, NT>;
  constexpr int DD = D * D;
  S cd[kNc];
  for (int a = 0; a < kNc; ++a) {
    cd[a] = S(prim[0][a]);
    for (int t = 0; t < NT; ++t) cd[a].d[t] = tan[t][0][a];
  }
  const Consts<S> k(cd);
  // arg: 0 c, 1 Fo, 2 Fn, 3 sig, 4 Po, 5 p, 6 T, 7 J0, 8 V (prim[9]: pdot)
  auto load = [&](int arg, int64_t at, S& s) {
    s = S(prim[arg][at]);
    for (int t = 0; t < NT; ++t) s.d[t] = tan[t][arg][at];
  };
  const T dt = value(k.dt);
  for (int64_t i = i0; i < i1; ++i) {
    S Fo[DD], Fn[DD], Po[DD], sig[9], p, TT, J0, V, sig_o[9], P_o[DD], o[6];
    for (int a = 0; a < DD; ++a) {
      load(1, i * DD + a, Fo[a]);
      load(2, i * DD + a, Fn[a]);
      load(4, i * DD + a, Po[a]);
    }
    for (int a = 0; a < 9; ++a) load(3, i * 9 + a, sig[a]);
    load(5, i, p);
    load(6, i, TT);
    load(7, i, J0);
    load(8, i, V);
    const T root = prim[9][i] * dt;
    auto implicit = [&](S q_tr, S pp, S therm) { return return_tangent(k, root, q_tr, pp, therm); };
    material_point<S, D>(k, eos, softening, Fo, Fn, sig, Po, p, TT, J0, V, implicit, sig_o, P_o,
                         o);
    for (int t = 0; t < NT; ++t) {
      for (int a = 0; a < 9; ++a) out[t][0][i * 9 + a] = sig_o[a].d[t];
      for (int a = 0; a < DD; ++a) out[t][1][i * DD + a] = P_o[a].d[t];
      for (int a = 0; a < 6; ++a) out[t][2 + a][i] = o[a].d[t];
    }
  }
}

template <ffi::DataType DT>
ffi::Error MaterialJvpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> c, ffi::Buffer<DT> Fo,
                           ffi::Buffer<DT> Fn, ffi::Buffer<DT> sig, ffi::Buffer<DT> Po,
                           ffi::Buffer<DT> p, ffi::Buffer<DT> T_, ffi::Buffer<DT> J0,
                           ffi::Buffer<DT> V, ffi::Buffer<DT> pdot, ffi::Buffer<DT> dc,
                           ffi::Buffer<DT> dFo, ffi::Buffer<DT> dFn, ffi::Buffer<DT> dsig,
                           ffi::Buffer<DT> dPo, ffi::Buffer<DT> dp, ffi::Buffer<DT> dT,
                           ffi::Buffer<DT> dJ0, ffi::Buffer<DT> dV, int64_t eos,
                           int64_t softening, ffi::ResultBuffer<DT> dsig_out,
                           ffi::ResultBuffer<DT> dP_out, ffi::ResultBuffer<DT> dp_out,
                           ffi::ResultBuffer<DT> dpdot_out, ffi::ResultBuffer<DT> dT_out,
                           ffi::ResultBuffer<DT> dde_out, ffi::ResultBuffer<DT> ddwp_out,
                           ffi::ResultBuffer<DT> dstrain_out) {
  using T = ffi::NativeType<DT>;
  constexpr int kA = jsph::TangentBatch::kMaxAxes;
  jsph::TangentBatch tb;
  int64_t st[19][kA], nd, groups;
  ffi::Buffer<DT>* args[19] = {&c,  &Fo,  &Fn,  &sig, &Po,  &p,   &T_,  &J0, &V,  &pdot,
                               &dc, &dFo, &dFn, &dsig, &dPo, &dp, &dT, &dJ0, &dV};
  // base ranks: c (17,), Fo Fn sig Po (n, ., .), p T J0 V pdot (n,); the tangents alike
  const int base[10] = {1, 3, 3, 3, 3, 1, 1, 1, 1, 1};
  auto d = [&](int a) { return args[a]->dimensions(); };
  auto arg = [&](int a) {
    return jsph::TangentArg{d(a), base[a < 10 ? a : a - 10], st[a], a < 10};
  };
  if (auto e = jsph::tangent_layout(
          dsig_out->dimensions(), 3,
          {arg(0), arg(1), arg(2), arg(3), arg(4), arg(5), arg(6), arg(7), arg(8), arg(9),
           arg(10), arg(11), arg(12), arg(13), arg(14), arg(15), arg(16), arg(17), arg(18)},
          tb, nd, groups);
      e.failure())
    return e;
  const int L = tb.L;
  auto fd = d(2);
  if (fd[L + 1] != fd[L + 2] || (fd[L + 1] != 2 && fd[L + 1] != 3))
    return ffi::Error::InvalidArgument("jsph_material_jvp: F must be (n, d, d) with d = 2 or 3");
  if (d(0)[L] != kNc || d(10)[L] != kNc)
    return ffi::Error::InvalidArgument("jsph_material_jvp: constants vector of the wrong length");
  const int64_t n = fd[L], D = fd[L + 1];
  // Each output's size per batch member.
  ffi::ResultBuffer<DT>* outs[8] = {&dsig_out, &dP_out, &dp_out,  &dpdot_out,
                                    &dT_out,   &dde_out, &ddwp_out, &dstrain_out};
  const int64_t per[8] = {9 * n, D * D * n, n, n, n, n, n, n};
  jsph::direction_chunks(pool, groups, nd, n, [&](int64_t first, int nt, int64_t i0,
                                                  int64_t i1) {
    const T* prim[10];
    const T* tan[jsph::kDir][9];
    T* out[jsph::kDir][8];
    for (int a = 0; a < 10; ++a) prim[a] = args[a]->typed_data() + tb.offset(first, st[a]);
    for (int t = 0; t < nt; ++t) {
      for (int a = 0; a < 9; ++a)
        tan[t][a] = args[10 + a]->typed_data() + tb.offset(first + t, st[10 + a]);
      for (int o = 0; o < 8; ++o) out[t][o] = (*outs[o])->typed_data() + (first + t) * per[o];
    }
    jsph::by_count(nt, [&](auto count) {
      by_dim(int(D), [&](auto dim) {
        material_tangent_block<T, dim.value, count.value>(eos, softening != 0, prim, tan, out,
                                                          i0, i1);
      });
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

#define JSPH_MATERIAL_JVP_HANDLER(SUFFIX, DT)                                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(JsphMaterialJvp##SUFFIX, MaterialJvpImpl<DT>,                \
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
                                    .Arg<ffi::Buffer<DT>>() /* pdot (the value loop's) */     \
                                    .Arg<ffi::Buffer<DT>>() /* dc */                          \
                                    .Arg<ffi::Buffer<DT>>() /* dF_old */                      \
                                    .Arg<ffi::Buffer<DT>>() /* dF_new */                      \
                                    .Arg<ffi::Buffer<DT>>() /* dsigma */                      \
                                    .Arg<ffi::Buffer<DT>>() /* dP_old */                      \
                                    .Arg<ffi::Buffer<DT>>() /* dp */                          \
                                    .Arg<ffi::Buffer<DT>>() /* dT */                          \
                                    .Arg<ffi::Buffer<DT>>() /* dJ0 */                         \
                                    .Arg<ffi::Buffer<DT>>() /* dV */                          \
                                    .Attr<int64_t>("eos_index")                               \
                                    .Attr<int64_t>("softening")                               \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>()                                   \
                                    .Ret<ffi::Buffer<DT>>());

JSPH_MATERIAL_JVP_HANDLER(F32, ffi::F32)
JSPH_MATERIAL_JVP_HANDLER(F64, ffi::F64)
