// Forward-mode dual numbers for jsph's native tangent kernels: a value and K tangent directions,
// so that a per-particle update written once for a number type S (native_material.cc) gives its
// value with S = float/double and its derivative in K directions in one pass with S = Dual<T, K>.
//
// The rules are JAX's, so that a kernel's tangent equals the JVP of the pure-JAX function it
// mirrors to round-off, branches included: comparisons and selects act on the value only (a
// `jnp.where` passes the tangent of the branch taken), and max / min at a tie give each argument
// half the tangent (lax.max's balanced JVP), which matters where a tie is exact (J = 1 in the
// equation of state of an undeformed particle, T = T0 in the thermal factor).
#pragma once

#include <algorithm>
#include <cmath>

namespace jsph {

template <class T, int K>
struct Dual {
  T v;
  T d[K];
  Dual() : v(0) {
    for (int k = 0; k < K; ++k) d[k] = T(0);
  }
  Dual(T x) : v(x) {            // a constant: implicit, so the update's literals stay T(2) etc.
    for (int k = 0; k < K; ++k) d[k] = T(0);
  }
  Dual& operator+=(const Dual& b) { return *this = *this + b; }
  Dual& operator-=(const Dual& b) { return *this = *this - b; }
  Dual& operator*=(const Dual& b) { return *this = *this * b; }
  friend Dual operator+(const Dual& a, const Dual& b) {
    Dual r(a.v + b.v);
    for (int k = 0; k < K; ++k) r.d[k] = a.d[k] + b.d[k];
    return r;
  }
  friend Dual operator-(const Dual& a, const Dual& b) {
    Dual r(a.v - b.v);
    for (int k = 0; k < K; ++k) r.d[k] = a.d[k] - b.d[k];
    return r;
  }
  friend Dual operator-(const Dual& a) {
    Dual r(-a.v);
    for (int k = 0; k < K; ++k) r.d[k] = -a.d[k];
    return r;
  }
  friend Dual operator*(const Dual& a, const Dual& b) {
    Dual r(a.v * b.v);
    for (int k = 0; k < K; ++k) r.d[k] = a.d[k] * b.v + a.v * b.d[k];
    return r;
  }
  friend Dual operator/(const Dual& a, const Dual& b) {
    const T q = a.v / b.v;
    Dual r(q);
    for (int k = 0; k < K; ++k) r.d[k] = (a.d[k] - q * b.d[k]) / b.v;
    return r;
  }
  // The scalar forms, so that mixed arithmetic (T(2) * G, x / k.dt) needs no conversion.
  friend Dual operator+(const Dual& a, T b) { return a + Dual(b); }
  friend Dual operator+(T a, const Dual& b) { return Dual(a) + b; }
  friend Dual operator-(const Dual& a, T b) { return a - Dual(b); }
  friend Dual operator-(T a, const Dual& b) { return Dual(a) - b; }
  friend Dual operator*(const Dual& a, T b) {
    Dual r(a.v * b);
    for (int k = 0; k < K; ++k) r.d[k] = a.d[k] * b;
    return r;
  }
  friend Dual operator*(T a, const Dual& b) { return b * a; }
  friend Dual operator/(const Dual& a, T b) {
    Dual r(a.v / b);
    for (int k = 0; k < K; ++k) r.d[k] = a.d[k] / b;
    return r;
  }
  friend Dual operator/(T a, const Dual& b) { return Dual(a) / b; }
  // Comparisons on the value (the branch taken).
  friend bool operator<(const Dual& a, const Dual& b) { return a.v < b.v; }
  friend bool operator>(const Dual& a, const Dual& b) { return a.v > b.v; }
  friend bool operator<=(const Dual& a, const Dual& b) { return a.v <= b.v; }
  friend bool operator>=(const Dual& a, const Dual& b) { return a.v >= b.v; }
  friend bool operator==(const Dual& a, const Dual& b) { return a.v == b.v; }
  friend bool operator!=(const Dual& a, const Dual& b) { return a.v != b.v; }

  // The functions the updates call unqualified (found by argument-dependent lookup; the scalar
  // types get std's through a using-declaration at the call site).
  friend Dual exp(const Dual& a) {
    const T e = std::exp(a.v);
    Dual r(e);
    for (int k = 0; k < K; ++k) r.d[k] = e * a.d[k];
    return r;
  }
  friend Dual log(const Dual& a) {
    Dual r(std::log(a.v));
    for (int k = 0; k < K; ++k) r.d[k] = a.d[k] / a.v;
    return r;
  }
  friend Dual sqrt(const Dual& a) {
    const T s = std::sqrt(a.v);
    Dual r(s);
    for (int k = 0; k < K; ++k) r.d[k] = a.d[k] / (T(2) * s);
    return r;
  }
  friend Dual vmax(const Dual& a, const Dual& b) { return a.v > b.v ? a : b.v > a.v ? b : tie(a, b); }
  friend Dual vmin(const Dual& a, const Dual& b) { return a.v < b.v ? a : b.v < a.v ? b : tie(a, b); }

 private:
  static Dual tie(const Dual& a, const Dual& b) {   // lax.max / lax.min at a tie: half each
    Dual r(a.v);
    for (int k = 0; k < K; ++k) r.d[k] = T(0.5) * (a.d[k] + b.d[k]);
    return r;
  }
};

// max / min with the rules above, for the scalar types (plain std::max / std::min).
inline float vmax(float a, float b) { return std::max(a, b); }
inline double vmax(double a, double b) { return std::max(a, b); }
inline float vmin(float a, float b) { return std::min(a, b); }
inline double vmin(double a, double b) { return std::min(a, b); }

// The value of a number (the number itself for the scalar types).
inline float value(float a) { return a; }
inline double value(double a) { return a; }
template <class T, int K>
T value(const Dual<T, K>& a) {
  return a.v;
}

}  // namespace jsph
