// The reference-configuration data of the total-Lagrangian formulation, computed natively:
// the same arrays as `model.reference_arrays` followed by `sph.pair_arrays` (the numpy
// reference, tests/test_native.py compares the two), in float64, from a neighbour list built by
// the host's k-d tree. It runs at every reference-configuration update (plasticity.rereference),
// where the numpy version took about 1 s for the 17,007 particles of the paper's sphere.
//
// A plain C function called through ctypes on numpy buffers, not an XLA FFI op: the data is
// float64 whatever the run's precision (jax_enable_x64 may be off), and it runs on the host
// between compiled chunks, so it has its own threads.
//
//   gw_ij = V_j dW/dr(r_ij) (X_i - X_j) / r_ij        B_i = -sum_j (X_i - X_j) (x) gw_ij
//   L_i = B_i^{-T}                                     g_ki = L_i gw_ij,  c_ki = L_j gw_ij
//   hg_ki = V_i V_j W(r_ij) / r_ij^2                   dwdr_ki = dW/dr(r_ij)
// with W the cubic spline of Eq. (6); empty slots (index n) give zeros and j = i.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <thread>
#include <vector>

namespace {

constexpr double kPi = 3.14159265358979323846;

struct Spline {         // Eq. (6), as kernel.w / kernel.dw_dr
  double h, c;
  Spline(double h_, int D) : h(h_), c(D == 3 ? 1.0 / (kPi * h_ * h_ * h_) : 10.0 / (7.0 * kPi * h_ * h_)) {}
  double w(double r) const {
    const double q = r / h;
    if (q <= 1.0) return c * 1.5 * (2.0 / 3.0 - q * q + 0.5 * q * q * q);
    const double t = std::max(2.0 - q, 0.0);
    return c * 0.25 * t * t * t;
  }
  double dwdr(double r) const {
    const double q = r / h;
    if (q <= 1.0) return c / h * 1.5 * (-2.0 * q + 1.5 * q * q);
    const double t = std::max(2.0 - q, 0.0);
    return c / h * (-0.75) * t * t;
  }
};

// body(i0, i1) over [0, n) in contiguous chunks on `threads` threads (the caller is one of them).
template <class Body>
void parallel_range(int64_t n, int threads, Body&& body) {
  threads = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(threads, n / 1024 + 1)));
  if (threads <= 1) { body(int64_t{0}, n); return; }
  std::vector<std::thread> pool;
  const int64_t step = (n + threads - 1) / threads;
  for (int t = 1; t < threads; ++t) {
    const int64_t i0 = std::min(n, t * step), i1 = std::min(n, (t + 1) * step);
    pool.emplace_back([&body, i0, i1] { body(i0, i1); });
  }
  body(int64_t{0}, std::min(n, step));
  for (auto& th : pool) th.join();
}

// Inverse transpose of a D x D matrix by cofactors; returns det.
template <int D>
double inverse_transpose(const double* B, double* L) {
  if constexpr (D == 2) {
    const double det = B[0] * B[3] - B[1] * B[2];
    const double s = det != 0.0 ? 1.0 / det : 0.0;
    L[0] = B[3] * s;  L[1] = -B[2] * s;     // (B^-1)^T
    L[2] = -B[1] * s; L[3] = B[0] * s;
    return det;
  } else {
    // cofactor matrix C_ab; B^{-1} = C^T / det, so B^{-T} = C / det
    double C[9];
    C[0] = B[4] * B[8] - B[5] * B[7];
    C[1] = B[5] * B[6] - B[3] * B[8];
    C[2] = B[3] * B[7] - B[4] * B[6];
    C[3] = B[2] * B[7] - B[1] * B[8];
    C[4] = B[0] * B[8] - B[2] * B[6];
    C[5] = B[1] * B[6] - B[0] * B[7];
    C[6] = B[1] * B[5] - B[2] * B[4];
    C[7] = B[2] * B[3] - B[0] * B[5];
    C[8] = B[0] * B[4] - B[1] * B[3];
    const double det = B[0] * C[0] + B[1] * C[1] + B[2] * C[2];
    const double s = det != 0.0 ? 1.0 / det : 0.0;
    for (int a = 0; a < 9; ++a) L[a] = C[a] * s;
    return det;
  }
}

template <int D>
int64_t reference(int64_t n, int64_t K, double h, const double* X, const double* vol,
                  const int32_t* idx, double* gw, double* L, double* gws, double* wref,
                  double* dwdr, int32_t* jT, double* g, double* c, double* gsum, double* hg,
                  double* dwdrT, int threads) {
  const Spline W(h, D);
  std::vector<double> det(n);
  // Pass 1: per particle, its kernel data and the correction L_i.
  parallel_range(n, threads, [&](int64_t i0, int64_t i1) {
    for (int64_t i = i0; i < i1; ++i) {
      double B[D * D] = {}, s[D] = {};
      for (int64_t k = 0; k < K; ++k) {
        const int64_t e = i * K + k;
        const int64_t j = idx[e];
        double* gwe = gw + e * D;
        if (j >= n) {
          for (int a = 0; a < D; ++a) gwe[a] = 0.0;
          wref[e] = dwdr[e] = 0.0;
          continue;
        }
        double d[D], r2 = 0.0;
        for (int a = 0; a < D; ++a) { d[a] = X[i * D + a] - X[j * D + a]; r2 += d[a] * d[a]; }
        const double r = std::sqrt(r2);
        const double dw = W.dwdr(r);
        wref[e] = W.w(r);
        dwdr[e] = dw;
        const double f = vol[j] * dw / r;
        for (int a = 0; a < D; ++a) { gwe[a] = f * d[a]; s[a] += gwe[a]; }
        for (int a = 0; a < D; ++a)
          for (int b = 0; b < D; ++b) B[a * D + b] -= d[a] * gwe[b];
      }
      for (int a = 0; a < D; ++a) gws[i * D + a] = s[a];
      det[i] = inverse_transpose<D>(B, L + i * D * D);
    }
  });
  int64_t worst = 0;
  for (int64_t i = 1; i < n; ++i)
    if (std::abs(det[i]) < std::abs(det[worst])) worst = i;
  if (n > 0 && std::abs(det[worst]) < 1e-8) return worst;   // the caller names the particle
  // Pass 2: the slot-major pair arrays (needs L_j of the neighbours).
  parallel_range(n, threads, [&](int64_t i0, int64_t i1) {
    for (int64_t i = i0; i < i1; ++i) {
      const double* Li = L + i * D * D;
      double s[D] = {};
      for (int64_t k = 0; k < K; ++k) {
        const int64_t e = i * K + k, o = k * n + i;
        const int64_t j = idx[e];
        if (j >= n) {
          jT[o] = static_cast<int32_t>(i);
          for (int a = 0; a < D; ++a) g[o * D + a] = c[o * D + a] = 0.0;
          hg[o] = dwdrT[o] = 0.0;
          continue;
        }
        jT[o] = static_cast<int32_t>(j);
        const double* gwe = gw + e * D;
        const double* Lj = L + j * D * D;
        for (int a = 0; a < D; ++a) {
          double gi = 0.0, cj = 0.0;
          for (int b = 0; b < D; ++b) { gi += Li[a * D + b] * gwe[b]; cj += Lj[a * D + b] * gwe[b]; }
          g[o * D + a] = gi;
          c[o * D + a] = cj;
          s[a] += gi;
        }
        double r2 = 0.0;
        for (int a = 0; a < D; ++a) { const double d = X[j * D + a] - X[i * D + a]; r2 += d * d; }
        hg[o] = vol[i] * vol[j] * wref[e] / r2;
        dwdrT[o] = dwdr[e];
      }
      for (int a = 0; a < D; ++a) gsum[i * D + a] = s[a];
    }
  });
  return -1;
}

}  // namespace

// Returns -1, or the particle whose correction matrix B is singular (|det B| < 1e-8).
extern "C" int64_t jsph_reference(int64_t n, int64_t K, int64_t D, double h, const double* X,
                                  const double* vol, const int32_t* idx, double* gw, double* L,
                                  double* gws, double* wref, double* dwdr, int32_t* jT, double* g,
                                  double* c, double* gsum, double* hg, double* dwdrT,
                                  int64_t threads) {
  const int t = static_cast<int>(threads);
  if (D == 3)
    return reference<3>(n, K, h, X, vol, idx, gw, L, gws, wref, dwdr, jT, g, c, gsum, hg, dwdrT, t);
  return reference<2>(n, K, h, X, vol, idx, gw, L, gws, wref, dwdr, jT, g, c, gsum, hg, dwdrT, t);
}
