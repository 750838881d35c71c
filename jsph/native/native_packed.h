// The float32, 3-D pair loops of native_pairs.cc with packed neighbour rows (native_simd.h): per
// slot, 16 particles i at a time, their 16 neighbour rows loaded and transposed. Same formulas and
// order of additions as the portable loops of native_pairs.cc, except that the force adds its
// three products straight into the accumulator (results differ from the portable loop by ~1e-7
// relative).
//
// Written once on the 16-lane layer of native_simd.h and compiled once per ISA: native_pairs.cc
// includes this file inside each target region with JSPH_SIMD_NS naming the ISA's namespace
// (jsph::simd::avx512, jsph::simd::avx2), so every function here is that ISA's own copy. The
// entry points are the static members of Loops (a tag type the FFI handlers dispatch on).
// No include guard: included once per ISA.
#if !defined(JSPH_SIMD_NS)
#error "native_packed.h is included by native_pairs.cc inside a target region"
#endif

namespace jsph::simd::JSPH_SIMD_NS {

struct Loops {
  // The skeleton the packed loops share: for each used slot k and each group of up to 16
  // particles i..i+m-1 of the block (offset l in the block's accumulators), the neighbours'
  // packed rows as 16 component vectors r, handed to body(k, i, l, m, r).
  template <class Body>
  static void for_each_group16(const Packed& p, const int32_t* __restrict j, int64_t n, int64_t K,
                               int64_t i0, int64_t i1, Body&& body) {
    const int64_t Kb = block_slots(j, n, K, i0, i1);
    for (int64_t k = 0; k < Kb; ++k) {
      const int32_t* jk = j + k * n;
      for (int64_t i = i0; i < i1; i += W) {
        const int64_t m = i1 - i < W ? i1 - i : W;
        V r[W];
        neighbour_cols(p.rows, jk + i, m, r);
        body(k, i, i - i0, m, r);
      }
    }
  }

  // The packed loops do not read the stored per-pair weights (g, c, hg, dwdr of
  // sph.pair_arrays): they recompute them from the reference positions X and volumes V in the
  // neighbour rows, with the correction L applied per particle (spline16 says why). The portable
  // loops read them. Pair (i, j), X_ij = X_i - X_j, R = |X_ij|:
  //   gw_ij = V_j dW/dR(R) X_ij / R,  g = L_i gw,  c = L_j gw,  hg = V_i V_j W(R) / R^2,
  //   dwdr = dW/dR
  // Volumes are packed in units of V_ref and the kernel in units of 1/V_ref (volume_unit); the
  // pack functions and the loops derive V_ref from the same float h argument.
  // Lanes of empty slots (j = i, R = 0) and past the block's end are masked to zero.
  static Mask real_pairs(V R2, int64_t m) { return gt(R2, zero()) & lanes(m); }
  // R2 with the masked lanes set to 1, so the spline stays finite there.
  static V safe_r2(Mask ok, V R2) { return blend(ok, set1(1.f), R2); }

  // Row layout of the deformation-gradient loop: x (0-2), X (3-5), V (6), and with the
  // viscosity v (7-9), m (10).
  static void pack_grad(const Packed& p, const float* x, const float* X, const float* V_,
                        float h, const float* v, const float* m, int64_t i0, int64_t i1) {
    const float inv_vref = 1.f / volume_unit(h);
    for (int64_t i = i0; i < i1; ++i) {
      float r[11] = {};
      for (int a = 0; a < 3; ++a) r[a] = x[i * 3 + a], r[3 + a] = X[i * 3 + a];
      r[6] = V_ ? V_[i] * inv_vref : 0.f;      // null: the viscosity tangent without F
      if (v)
        for (int a = 0; a < 3; ++a) r[7 + a] = v[i * 3 + a];
      if (m) r[10] = m[i];
      pack_row(p, i, r, 11);
    }
  }

  // F_i = [sum_j (x_j - x_i) (x) gw_ij] L_i^T (= sum_j (x_j - x_i) (x) g_ij), and with kVisc the
  // viscosity sums A, B of viscosity_block from the same rows and the same dW/dR: one pass over
  // the pairs instead of two (sph.deformation_gradient_and_viscosity).
  template <bool kVisc>
  static void grad_block16(const Packed& p, const int32_t* __restrict j,
                           const float* __restrict L, float h, float* __restrict F,
                           float* __restrict A, float* __restrict B, int64_t n, int64_t K,
                           int64_t i0, int64_t i1) {
    alignas(64) float M[9][kBlock] = {}, accA[kVisc ? 3 : 1][kBlock] = {},
                      accB[kVisc ? 3 : 1][kBlock] = {};
    const float vref = volume_unit(h);
    const Spline16 S(h, vref);
    const V zr = zero(), hv = set1(h), eps2 = set1(0.01f * h * h), inv_vref = set1(1.f / vref);
    for_each_group16(p, j, n, K, i0, i1, [&](int64_t k, int64_t i, int64_t l, int64_t m,
                                           const V* r) {
      V XX[3], dx[3], R2 = zr;
      for (int a = 0; a < 3; ++a) {
        XX[a] = sub(col(p, 3 + a, i), r[3 + a]);      // X_i - X_j
        R2 = fmadd(XX[a], XX[a], R2);
        dx[a] = sub(r[a], col(p, a, i));              // x_j - x_i
      }
      const Mask ok = real_pairs(R2, m);
      V dw, dw_r;
      spline16(S, safe_r2(ok, R2), dw, dw_r, nullptr);
      const V s = maskz_mul(ok, r[6], dw_r);          // gw = s X_ij
      for (int b = 0; b < 3; ++b) {
        const V gwb = mul(s, XX[b]);
        for (int a = 0; a < 3; ++a)
          store(M[a * 3 + b] + l, fmadd(dx[a], gwb, load(M[a * 3 + b] + l)));
      }
      if constexpr (kVisc) {        // as viscosity_block16, with x_ij = -dx
        V r2 = zr, vr = zr;
        for (int a = 0; a < 3; ++a) {
          r2 = fmadd(dx[a], dx[a], r2);
          vr = fmadd(sub(r[7 + a], col(p, 7 + a, i)), dx[a], vr);
        }
        const Mask on = lt(vr, zr) & gt(r2, zr) & ok;
        const V mu = div(mul(hv, vr), add(r2, eps2));
        const V w = maskz_div(on, mul(mul(r[10], dw), inv_vref), sqrt(r2));   // dW/dR itself
        const V wm = mul(w, mu), wmm = mul(wm, mu);
        for (int a = 0; a < 3; ++a) {
          store(accA[a] + l, fnmadd(wm, dx[a], load(accA[a] + l)));
          store(accB[a] + l, fnmadd(wmm, dx[a], load(accB[a] + l)));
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
  static void pack_hourglass(const Packed& p, const float* x, const float* F, const float* X,
                             const float* V_, float h, int64_t i0, int64_t i1) {
    const float inv_vref = 1.f / volume_unit(h);
    for (int64_t i = i0; i < i1; ++i) {
      float v[16];
      for (int a = 0; a < 3; ++a) v[a] = x[i * 3 + a], v[12 + a] = X[i * 3 + a];
      for (int a = 0; a < 9; ++a) v[3 + a] = F[i * 9 + a];
      v[15] = V_[i] * inv_vref;
      pack_row(p, i, v, 16);
    }
  }

  // hg_ij = V_i V_j W(R) / R^2, from V_i V_j W in units of V_ref (S in units of 1/V_ref; vref
  // restores it): the same number from either end of the pair, so the hourglass pair forces stay
  // exactly antisymmetric.
  static V hourglass_weight(const Packed& p, const Spline16& S, V vref, int64_t i, const V* r,
                            Mask ok, V R2) {
    V dw, dw_r, w;
    const V R2s = safe_r2(ok, R2);
    spline16(S, R2s, dw, dw_r, &w);
    const V vv = mul(col(p, 15, i), r[15]);
    return mul(maskz_div(ok, mul(vv, w), R2s), vref);
  }

  static void hourglass_block16(const Packed& p, const int32_t* __restrict j, float h,
                                float* __restrict f, int64_t n, int64_t K, int64_t i0,
                                int64_t i1) {
    alignas(64) float acc[3][kBlock] = {};
    const float vref = volume_unit(h);
    const Spline16 S(h, vref);
    const V zr = zero(), two = set1(2.f), vr = set1(vref);
    for_each_group16(p, j, n, K, i0, i1, [&](int64_t k, int64_t i, int64_t l, int64_t m,
                                           const V* r) {
      V dx[3], Xij[3], r2 = zr, pd = zr, R2 = zr;
      for (int a = 0; a < 3; ++a) {
        dx[a] = sub(r[a], col(p, a, i));
        Xij[a] = sub(r[12 + a], col(p, 12 + a, i));
        r2 = fmadd(dx[a], dx[a], r2);
        R2 = fmadd(Xij[a], Xij[a], R2);
      }
      for (int a = 0; a < 3; ++a) {
        V pred = zr;
        for (int b = 0; b < 3; ++b)
          pred = fmadd(add(col(p, 3 + 3 * a + b, i), r[3 + 3 * a + b]), Xij[b], pred);
        pd = fmadd(pred, dx[a], pd);
      }
      const Mask real = real_pairs(R2, m);
      const Mask ok = gt(r2, zr) & real;
      const V hw = hourglass_weight(p, S, vr, i, r, real, R2);
      const V s = maskz_mul(ok, hw, sub(maskz_div(ok, pd, r2), two));
      for (int a = 0; a < 3; ++a) store(acc[a] + l, fmadd(s, dx[a], load(acc[a] + l)));
    });
    for (int64_t i = i0; i < i1; ++i)
      for (int a = 0; a < 3; ++a) f[i * 3 + a] = acc[a][i - i0];
  }

  // Rows of the further members of a multi-member hourglass pass: x (0-2), F (3-11), as
  // pack_hourglass's columns (X and V are the first member's, shared).
  static void pack_hourglass_xf(const Packed& q, const float* x, const float* F, int64_t i0,
                                int64_t i1) {
    for (int64_t i = i0; i < i1; ++i) {
      float v[16] = {};
      for (int a = 0; a < 3; ++a) v[a] = x[i * 3 + a];
      for (int a = 0; a < 9; ++a) v[3 + a] = F[i * 9 + a];
      pack_row(q, i, v, 16);
    }
  }

  // A block's energy-form hourglass sums, 3 and 9 per particle, from their accumulators to
  // (n, 3) and (n, 3, 3): the last step of every hourglass_energy loop below.
  static void write_hourglass_sums(const float (*acc)[kBlock], const float (*accP)[kBlock],
                                   float* s, float* Pi, int64_t i0, int64_t i1) {
    for (int64_t i = i0; i < i1; ++i) {
      for (int a = 0; a < 3; ++a) s[i * 3 + a] = acc[a][i - i0];
      for (int c = 0; c < 9; ++c) Pi[i * 9 + c] = accP[c][i - i0];
    }
  }

  // One pair's term in row a of a tangent of the hourglass sums: ds_a += wt and
  // dPi_a. += wt X_ij + hd dX_ij, wt the tangent of hg delta_a and hd = hg delta_a.
  static void add_hourglass_tangent(float (*acc)[kBlock], float (*accP)[kBlock], int64_t l, int a,
                                    V wt, V hd, const V* Xij, const V* dXij) {
    store(acc[a] + l, add(load(acc[a] + l), wt));
    for (int b = 0; b < 3; ++b) {
      float* o = accP[a * 3 + b] + l;
      store(o, fmadd(hd, dXij[b], fmadd(wt, Xij[b], load(o))));
    }
  }

  // The energy-form hourglass sums of NT <= 4 members (x, F) on one reference geometry (X, V) in
  // one pass: member 0 in rows p (pack_hourglass's), members 1.. in q[0..] (pack_hourglass_xf's).
  // The pair weight hg is formed once for all of them: the sums are linear in (x, F), so the
  // members are the tangent directions of a forward-mode derivative, or the members of a sweep
  // that share the reference. Each member's arithmetic is that of a pass of its own (NT = 1).
  template <int NT>
  static void hourglass_energy_block16(const Packed& p, const Packed* q,
                                       const int32_t* __restrict j, float h, float* const* s,
                                       float* const* Pi, int64_t n, int64_t K, int64_t i0,
                                       int64_t i1) {
    alignas(64) float acc[NT][3][kBlock] = {}, accP[NT][9][kBlock] = {};
    const float vref = volume_unit(h);
    const Spline16 S(h, vref);
    const V zr = zero(), half = set1(0.5f), vr = set1(vref);
    const int64_t Kb = block_slots(j, n, K, i0, i1);
    for (int64_t k = 0; k < Kb; ++k) {
      const int32_t* jk = j + k * n;
      for (int64_t i = i0; i < i1; i += W) {
        const int64_t m = i1 - i < W ? i1 - i : W, l = i - i0;
        V r[W], d[NT > 1 ? NT - 1 : 1][W];
        neighbour_cols(p.rows, jk + i, m, r);
        for (int u = 0; u + 1 < NT; ++u) neighbour_cols(q[u].rows, jk + i, m, d[u]);
        V Xij[3], R2 = zr;
        for (int b = 0; b < 3; ++b) {
          Xij[b] = sub(r[12 + b], col(p, 12 + b, i));
          R2 = fmadd(Xij[b], Xij[b], R2);
        }
        const V hw = hourglass_weight(p, S, vr, i, r, real_pairs(R2, m), R2);
        for (int t = 0; t < NT; ++t) {
          const Packed& pt = t == 0 ? p : q[t - 1];
          const V* rt = t == 0 ? r : d[t - 1];
          for (int a = 0; a < 3; ++a) {
            V pred = zr;
            for (int b = 0; b < 3; ++b)
              pred = fmadd(add(col(pt, 3 + 3 * a + b, i), rt[3 + 3 * a + b]), Xij[b], pred);
            const V dxa = sub(rt[a], col(pt, a, i));
            const V w = mul(hw, fmsub(half, pred, dxa));
            store(acc[t][a] + l, add(load(acc[t][a] + l), w));
            for (int b = 0; b < 3; ++b)
              store(accP[t][a * 3 + b] + l, fmadd(w, Xij[b], load(accP[t][a * 3 + b] + l)));
          }
        }
      }
    }
    for (int t = 0; t < NT; ++t) write_hourglass_sums(acc[t], accP[t], s[t], Pi[t], i0, i1);
  }

  // The primal numbers of a pair that both reference tangents of the hourglass sums start from,
  // on pack_hourglass's rows: X_ij = X_j - X_i, 1 / R^2 (0 off the real pairs), W / R^2, V_i,
  // V_i V_j, hg, slope = dW/dR / R - 2 W / R^2 (so that d(W / R^2) = slope X_ij.dX_ij / R^2),
  // F_i + F_j and the pair's error delta = 1/2 (F_i + F_j) X_ij - x_ij.
  struct HourglassPair16 {
    V Xij[3], inv_R2, wR, Vi, vv, hw, slope, Fs[9], dl[3];
    HourglassPair16(const Packed& p, const Spline16& S, V vr, int64_t i, int64_t m, const V* r) {
      const V zr = zero(), half = set1(0.5f);
      V R2 = zr;
      for (int b = 0; b < 3; ++b) {
        Xij[b] = sub(r[12 + b], col(p, 12 + b, i));
        R2 = fmadd(Xij[b], Xij[b], R2);
      }
      const Mask ok = real_pairs(R2, m);
      const V R2s = safe_r2(ok, R2);
      V dw, dw_r, w;
      spline16(S, R2s, dw, dw_r, &w);
      inv_R2 = maskz_div(ok, set1(1.f), R2s);
      wR = mul(w, inv_R2);
      Vi = col(p, 15, i), vv = mul(Vi, r[15]);
      hw = mul(mul(vv, wR), vr);
      slope = fnmadd(set1(2.f), wR, dw_r);
      for (int a = 0; a < 3; ++a) {
        V pred = zr;
        for (int b = 0; b < 3; ++b) {
          Fs[3 * a + b] = add(col(p, 3 + 3 * a + b, i), r[3 + 3 * a + b]);
          pred = fmadd(Fs[3 * a + b], Xij[b], pred);
        }
        dl[a] = fmsub(half, pred, sub(r[a], col(p, a, i)));
      }
    }
  };

  // The tangent of hourglass_energy_block16's sums in the reference geometry (X, V), for a
  // traced reference update: the derivative of what that loop computes, whose weight
  // hg = V_i V_j W(R) / R^2 is recomputed from X and V, so its tangent is formed here from theirs,
  //   dhg = (dV_i V_j + V_i dV_j) W / R^2 + V_i V_j (X_ij . dX_ij / R^2) (dW/dR / R - 2 W / R^2),
  // and no stored weight tangent is read. With delta = 1/2 (F_i + F_j) X_ij - x_ij and
  // ddelta = 1/2 (F_i + F_j) dX_ij (as the portable hourglass_energy_ref_jvp_block):
  //   ds_i = sum_j dhg delta + hg ddelta,
  //   dPi_i = sum_j (dhg delta + hg ddelta) (x) X_ij + hg delta (x) dX_ij.
  // Rows p: pack_hourglass's (x, F, X, V); rows q: pack_geo4's, NT <= 4 directions of (dX, dV)
  // in one 16-float row, so each pair's primal numbers are formed once for all NT.
  static void pack_geo4(const Packed& q, const float* const* dX, const float* const* dV,
                                 int nt, float h, int64_t i0, int64_t i1) {
    const float inv_vref = 1.f / volume_unit(h);
    for (int64_t i = i0; i < i1; ++i) {
      float r[16] = {};
      for (int t = 0; t < nt; ++t) {
        for (int a = 0; a < 3; ++a) r[4 * t + a] = dX[t][i * 3 + a];
        r[4 * t + 3] = dV[t][i] * inv_vref;
      }
      pack_row(q, i, r, 16);
    }
  }

  template <int NT>
  static void hourglass_energy_geo_jvp_block16(const Packed& p, const Packed& q,
                                               const int32_t* __restrict j, float h,
                                               float* const* ds, float* const* dPi, int64_t n,
                                               int64_t K, int64_t i0, int64_t i1) {
    alignas(64) float acc[NT][3][kBlock] = {}, accP[NT][9][kBlock] = {};
    const float vref = volume_unit(h);
    const Spline16 S(h, vref);
    const V zr = zero(), half = set1(0.5f), vr = set1(vref);
    const int64_t Kb = block_slots(j, n, K, i0, i1);
    for (int64_t k = 0; k < Kb; ++k) {
      const int32_t* jk = j + k * n;
      for (int64_t i = i0; i < i1; i += W) {
        const int64_t m = i1 - i < W ? i1 - i : W, l = i - i0;
        V r[W], dr[W];
        neighbour_cols(p.rows, jk + i, m, r);
        neighbour_cols(q.rows, jk + i, m, dr);
        const HourglassPair16 hp(p, S, vr, i, m, r);
        const V *Xij = hp.Xij, *Fs = hp.Fs, *dl = hp.dl;
        const V inv_R2 = hp.inv_R2, wR = hp.wR, Vi = hp.Vi, vv = hp.vv, hw = hp.hw,
                slope = hp.slope;
        for (int t = 0; t < NT; ++t) {
          V dXij[3], XdX = zr;
          for (int b = 0; b < 3; ++b) {
            dXij[b] = sub(dr[4 * t + b], col(q, 4 * t + b, i));
            XdX = fmadd(Xij[b], dXij[b], XdX);
          }
          const V dvv = fmadd(col(q, 4 * t + 3, i), r[15], mul(Vi, dr[4 * t + 3]));
          const V dhw = mul(vr, fmadd(dvv, wR, mul(mul(vv, mul(XdX, inv_R2)), slope)));
          for (int a = 0; a < 3; ++a) {
            V dpred = zr;
            for (int b = 0; b < 3; ++b) dpred = fmadd(Fs[3 * a + b], dXij[b], dpred);
            const V wt = fmadd(dhw, dl[a], mul(hw, mul(half, dpred)));
            const V hd = mul(hw, dl[a]);
            add_hourglass_tangent(acc[t], accP[t], l, a, wt, hd, Xij, dXij);
          }
        }
      }
    }
    for (int t = 0; t < NT; ++t) write_hourglass_sums(acc[t], accP[t], ds[t], dPi[t], i0, i1);
  }

  // The whole tangent of hourglass_energy_block16's sums for a traced reference update, in the
  // run's inputs (dx, dF) and in the reference geometry (dX, dV) at once: the sum of that loop on
  // (dx, dF) and of hourglass_energy_geo_jvp_block16, in one pass. With
  // ddelta = 1/2 [(dF_i + dF_j) X_ij + (F_i + F_j) dX_ij] - dx_ij,
  //   ds_i = sum_j dhg delta + hg ddelta,  dPi_i = sum_j (dhg delta + hg ddelta) (x) X_ij
  //                                              + hg delta (x) dX_ij.
  // Rows p: pack_hourglass's (x, F, X, V); rows q[t], one table per direction, pack_hourglass's
  // on the tangents (dx 0-2, dF 3-11, dX 12-14, dV 15): each pair's primal numbers (the spline,
  // hg, F_i + F_j, delta) are formed once for all NT, and a direction costs its own row's
  // transpose, where the two passes apart cost two primal transposes and splines besides.
  template <int NT>
  static void hourglass_energy_tangent_block16(const Packed& p, const Packed* q,
                                               const int32_t* __restrict j, float h,
                                               float* const* ds, float* const* dPi, int64_t n,
                                               int64_t K, int64_t i0, int64_t i1) {
    alignas(64) float acc[NT][3][kBlock] = {}, accP[NT][9][kBlock] = {};
    const float vref = volume_unit(h);
    const Spline16 S(h, vref);
    const V zr = zero(), half = set1(0.5f), vr = set1(vref);
    const int64_t Kb = block_slots(j, n, K, i0, i1);
    for (int64_t k = 0; k < Kb; ++k) {
      const int32_t* jk = j + k * n;
      for (int64_t i = i0; i < i1; i += W) {
        const int64_t m = i1 - i < W ? i1 - i : W, l = i - i0;
        V r[W], d[NT][W];
        neighbour_cols(p.rows, jk + i, m, r);
        for (int t = 0; t < NT; ++t) neighbour_cols(q[t].rows, jk + i, m, d[t]);
        const HourglassPair16 hp(p, S, vr, i, m, r);
        const V *Xij = hp.Xij, *Fs = hp.Fs, *dl = hp.dl;
        const V inv_R2 = hp.inv_R2, wR = hp.wR, Vi = hp.Vi, vv = hp.vv, hw = hp.hw,
                slope = hp.slope;
        for (int t = 0; t < NT; ++t) {
          const Packed& qt = q[t];
          const V* dt = d[t];
          V dXij[3], XdX = zr;
          for (int b = 0; b < 3; ++b) {
            dXij[b] = sub(dt[12 + b], col(qt, 12 + b, i));
            XdX = fmadd(Xij[b], dXij[b], XdX);
          }
          const V dvv = fmadd(col(qt, 15, i), r[15], mul(Vi, dt[15]));
          const V dhw = mul(vr, fmadd(dvv, wR, mul(mul(vv, mul(XdX, inv_R2)), slope)));
          for (int a = 0; a < 3; ++a) {
            V dpred = zr;
            for (int b = 0; b < 3; ++b)
              dpred = fmadd(Fs[3 * a + b], dXij[b],
                            fmadd(add(col(qt, 3 + 3 * a + b, i), dt[3 + 3 * a + b]), Xij[b],
                                  dpred));
            const V ddl = fmsub(half, dpred, sub(dt[a], col(qt, a, i)));
            const V wt = fmadd(dhw, dl[a], mul(hw, ddl));
            const V hd = mul(hw, dl[a]);
            add_hourglass_tangent(acc[t], accP[t], l, a, wt, hd, Xij, dXij);
          }
        }
      }
    }
    for (int t = 0; t < NT; ++t) write_hourglass_sums(acc[t], accP[t], ds[t], dPi[t], i0, i1);
  }

  // Row layout of the force loop: P L (0-8), X (9-11), V (12), as rows and columns. With
  // c_ij = L_j gw_ij and g_ij = L_i gw_ij the force is a sum of pair terms,
  //   f_i = V_i [P_i sum_j g_ij + sum_j P_j c_ij] = sum_j V_i V_j dW/dR / R (P_i L_i + P_j L_j) X_ij,
  // each formed here from numbers that are the same from either end of the pair (V_i V_j, R, the
  // sum P_i L_i + P_j L_j) and X_ij = -X_ji, so the pair's two terms are exactly opposite in
  // float32 too and a free body's momentum changes only by the rounding of the per-particle sums
  // (the stored c and g, rounded separately, do not have this property).
  static void pack_force(const Packed& p, const float* P, const float* L, const float* X,
                         const float* V_, float h, int64_t i0, int64_t i1) {
    const float inv_vref = 1.f / volume_unit(h);
    for (int64_t i = i0; i < i1; ++i) {
      float r[16] = {};
      const float *Pi = P + i * 9, *Li = L + i * 9;
      for (int a = 0; a < 3; ++a)
        for (int b = 0; b < 3; ++b) {
          float s = 0;
          for (int c = 0; c < 3; ++c) s += Pi[a * 3 + c] * Li[c * 3 + b];
          r[a * 3 + b] = s;
        }
      if (X) {                    // null: the rows of a further member (P L alone)
        for (int a = 0; a < 3; ++a) r[9 + a] = X[i * 3 + a];
        r[12] = V_[i] * inv_vref;
      }
      pack_row(p, i, r, 13);
    }
  }

  // A direction's rows of force_geo_jvp_block16: P dL + dP L (0-8, dP null: P dL), dX (9-11),
  // dV (12), as rows and columns.
  static void pack_force_tangent(const Packed& q, const float* P, const float* L, const float* dP,
                                 const float* dL, const float* dX, const float* dV, float h,
                                 int64_t i0, int64_t i1) {
    const float inv_vref = 1.f / volume_unit(h);
    for (int64_t i = i0; i < i1; ++i) {
      float r[16] = {};
      const float *Pi = P + i * 9, *dLi = dL + i * 9;
      for (int a = 0; a < 3; ++a)
        for (int b = 0; b < 3; ++b) {
          float s = 0;
          for (int c = 0; c < 3; ++c) s += Pi[a * 3 + c] * dLi[c * 3 + b];
          if (dP)
            for (int c = 0; c < 3; ++c) s += dP[i * 9 + a * 3 + c] * L[i * 9 + c * 3 + b];
          r[a * 3 + b] = s;
        }
      for (int a = 0; a < 3; ++a) r[9 + a] = dX[i * 3 + a];
      r[12] = dV[i] * inv_vref;
      pack_row(q, i, r, 13);
    }
  }

  // The internal force of NT <= 4 members P on one reference geometry (X, V, L) in one pass:
  // member 0 in rows p (pack_force's), members 1.. in q[0..] (their P L alone). The force is
  // linear in P, so the members are the tangent directions of a forward-mode derivative or the
  // members of a sweep that share the reference; the pair's weight V_i V_j dW/dR / R is formed
  // once for all, and each member's arithmetic is that of a pass of its own (NT = 1).
  template <int NT>
  static void force_block16(const Packed& p, const Packed* q, const int32_t* __restrict j,
                            float h, float* const* f, int64_t n, int64_t K, int64_t i0,
                            int64_t i1) {
    alignas(64) float acc[NT][3][kBlock] = {};
    const float vref = volume_unit(h);
    const Spline16 S(h, vref);          // V_i V_j dW/dR in units of V_ref, restored below
    const V zr = zero();
    const int64_t Kb = block_slots(j, n, K, i0, i1);
    for (int64_t k = 0; k < Kb; ++k) {
      const int32_t* jk = j + k * n;
      for (int64_t i = i0; i < i1; i += W) {
        const int64_t m = i1 - i < W ? i1 - i : W, l = i - i0;
        V r[W], d[NT > 1 ? NT - 1 : 1][W];
        neighbour_cols(p.rows, jk + i, m, r);
        for (int u = 0; u + 1 < NT; ++u) neighbour_cols(q[u].rows, jk + i, m, d[u]);
        V XX[3], R2 = zr;
        for (int a = 0; a < 3; ++a) {
          XX[a] = sub(col(p, 9 + a, i), r[9 + a]);      // X_i - X_j
          R2 = fmadd(XX[a], XX[a], R2);
        }
        const Mask ok = real_pairs(R2, m);
        V dw, dw_r;
        spline16(S, safe_r2(ok, R2), dw, dw_r, nullptr);
        const V w = maskz_mul(ok, mul(col(p, 12, i), r[12]), dw_r);
        for (int t = 0; t < NT; ++t) {
          const Packed& pt = t == 0 ? p : q[t - 1];
          const V* rt = t == 0 ? r : d[t - 1];
          for (int a = 0; a < 3; ++a) {
            V u = zr;
            for (int b = 0; b < 3; ++b)
              u = fmadd(add(col(pt, a * 3 + b, i), rt[a * 3 + b]), XX[b], u);
            store(acc[t][a] + l, fmadd(w, u, load(acc[t][a] + l)));
          }
        }
      }
    }
    for (int t = 0; t < NT; ++t)
      for (int64_t i = i0; i < i1; ++i)
        for (int a = 0; a < 3; ++a) f[t][i * 3 + a] = vref * acc[t][a][i - i0];
  }

  // The tangent of force_block16's sum in the reference geometry (X, V, L), for a traced
  // reference update: the derivative of what that loop computes from them, the weights'
  // tangents formed here and no stored weight tangent read. With w = V_i V_j dW/dR / R,
  // XX = X_i - X_j and f_i = sum_j w (P_i L_i + P_j L_j) XX:
  //   dw = (dV_i V_j + V_i dV_j) dW/dR / R + V_i V_j (d2W/dR2 - dW/dR / R) XX.dXX / R^2,
  //   df_i = sum_j dw (P_i L_i + P_j L_j) XX + w [(P_i dL_i + P_j dL_j) XX
  //                                              + (P_i L_i + P_j L_j) dXX].
  // With a tangent dP of the stress too (the force's tangent in P and in the geometry in one
  // pass), the first term's P_i dL_i + P_j dL_j becomes (P dL + dP L)_i + (P dL + dP L)_j: the
  // force is linear in P L, whose tangent that is, so the pass costs the same with it.
  // Rows p: pack_force's (P L, X, V); rows q[t], one table per direction, pack_force_tangent's:
  // P dL + dP L (0-8), dX (9-11), dV (12).
  template <int NT>
  static void force_geo_jvp_block16(const Packed& p, const Packed* q,
                                    const int32_t* __restrict j, float h, float* const* df,
                                    int64_t n, int64_t K, int64_t i0, int64_t i1) {
    alignas(64) float acc[NT][3][kBlock] = {};
    const float vref = volume_unit(h);
    const Spline16 S(h, vref);
    const V zr = zero(), one = set1(1.f);
    const int64_t Kb = block_slots(j, n, K, i0, i1);
    for (int64_t k = 0; k < Kb; ++k) {
      const int32_t* jk = j + k * n;
      for (int64_t i = i0; i < i1; i += W) {
        const int64_t m = i1 - i < W ? i1 - i : W, l = i - i0;
        V r[W], d[NT][W];
        neighbour_cols(p.rows, jk + i, m, r);
        for (int t = 0; t < NT; ++t) neighbour_cols(q[t].rows, jk + i, m, d[t]);
        V XX[3], R2 = zr;
        for (int a = 0; a < 3; ++a) {
          XX[a] = sub(col(p, 9 + a, i), r[9 + a]);      // X_i - X_j
          R2 = fmadd(XX[a], XX[a], R2);
        }
        const Mask ok = real_pairs(R2, m);
        const V R2s = safe_r2(ok, R2);
        V dw, dw_r, d2w;
        spline16(S, R2s, dw, dw_r, nullptr, &d2w);
        const V Vi = col(p, 12, i), vv = mul(Vi, r[12]);
        const V dwr_ok = maskz_mul(ok, one, dw_r);
        const V w = mul(vv, dwr_ok);
        const V g2 = mul(sub(d2w, dw_r), maskz_div(ok, one, R2s));
        V PL[9], u[3];
        for (int a = 0; a < 3; ++a) {
          u[a] = zr;
          for (int b = 0; b < 3; ++b) {
            PL[a * 3 + b] = add(col(p, a * 3 + b, i), r[a * 3 + b]);
            u[a] = fmadd(PL[a * 3 + b], XX[b], u[a]);
          }
        }
        for (int t = 0; t < NT; ++t) {
          const Packed& qt = q[t];
          const V* dt = d[t];
          V dXX[3], XdX = zr;
          for (int b = 0; b < 3; ++b) {
            dXX[b] = sub(col(qt, 9 + b, i), dt[9 + b]);
            XdX = fmadd(XX[b], dXX[b], XdX);
          }
          const V dvv = fmadd(col(qt, 12, i), r[12], mul(Vi, dt[12]));
          const V dwt = fmadd(dvv, dwr_ok, mul(vv, mul(g2, XdX)));
          for (int a = 0; a < 3; ++a) {
            V du = zr;
            for (int b = 0; b < 3; ++b)
              du = fmadd(add(col(qt, a * 3 + b, i), dt[a * 3 + b]), XX[b],
                         fmadd(PL[a * 3 + b], dXX[b], du));
            store(acc[t][a] + l, fmadd(dwt, u[a], fmadd(w, du, load(acc[t][a] + l))));
          }
        }
      }
    }
    for (int t = 0; t < NT; ++t)
      for (int64_t i = i0; i < i1; ++i)
        for (int a = 0; a < 3; ++a) df[t][i * 3 + a] = vref * acc[t][a][i - i0];
  }

  // Row layout of the viscosity loop: x (0-2), v (3-5), m (6), X (7-9).
  static void pack_viscosity(const Packed& p, const float* x, const float* v, const float* m,
                             const float* X, int64_t i0, int64_t i1) {
    for (int64_t i = i0; i < i1; ++i) {
      float r[10];
      for (int a = 0; a < 3; ++a)
        r[a] = x[i * 3 + a], r[3 + a] = v[i * 3 + a], r[7 + a] = X[i * 3 + a];
      r[6] = m[i];
      pack_row(p, i, r, 10);
    }
  }

  // The pair quantities both viscosity loops start from, on rows laid out as pack_viscosity's
  // (x 0-2, v 3-5, m 6, X 7-9): x_ij, v_ij, r^2 = |x_ij|^2, v_ij.x_ij, dW/dR recomputed from
  // X_ij, and the mask of the pairs that act (approaching, apart, real).
  static void viscosity_pair16(const Packed& p, const V* r, int64_t i, int64_t m,
                               const Spline16& S, V xij[3], V vij[3], V& r2, V& vr, V& dw,
                               Mask& on) {
    const V zr = zero();
    V R2 = zr;
    r2 = zr, vr = zr;
    for (int a = 0; a < 3; ++a) {
      xij[a] = sub(col(p, a, i), r[a]);
      vij[a] = sub(col(p, 3 + a, i), r[3 + a]);
      r2 = fmadd(xij[a], xij[a], r2);
      vr = fmadd(vij[a], xij[a], vr);
      const V Xa = sub(col(p, 7 + a, i), r[7 + a]);
      R2 = fmadd(Xa, Xa, R2);
    }
    const Mask real = real_pairs(R2, m);
    V dw_r;
    spline16(S, safe_r2(real, R2), dw, dw_r, nullptr);
    on = lt(vr, zr) & gt(r2, zr) & real;
  }

  // Rows q of the tangent loop in (x, v): two directions' (dx, dv) per 16-float row, direction
  // t of a pass in table t / 2 at columns 6 (t % 2) + (dx 0-2, dv 3-5).
  static void pack_xv2(const Packed& q, const float* const* dx, const float* const* dv, int nt,
                       int64_t i0, int64_t i1) {
    for (int64_t i = i0; i < i1; ++i) {
      float r[16] = {};
      for (int t = 0; t < nt; ++t)
        for (int a = 0; a < 3; ++a)
          r[6 * t + a] = dx[t][i * 3 + a], r[6 * t + 3 + a] = dv[t][i * 3 + a];
      pack_row(q, i, r, 16);
    }
  }

  // The tangents of grad_block16<true>'s sums in NT <= 4 directions (dx, dv) in one pass: dF
  // (kGrad) and (dA, dB), the formulas of native_pairs.cc's viscosity_jvp_block. Each pair's
  // primal numbers (X_ij, the spline, gw, x_ij, v_ij, mu, the mask) are formed once for all the
  // directions, so a direction costs its own rows' transpose and its arithmetic, not a pass.
  // Rows p: pack_grad's with the viscosity (x 0-2, X 3-5, V 6, v 7-9, m 10); rows q[0], q[1]:
  // pack_xv2's (directions 0-1, 2-3). With x_ij = x_i - x_j, e = x_ij / r and
  // P = r^2 + 0.01 h^2, mu = h v_ij.x_ij / P, c = m_j dW/dR:
  //   dF_i = sum_j -dx_ij (x) g_ij,
  //   dmu = (h dvr - 2 mu x_ij.dx_ij) / P,  de = (dx_ij - e (e.dx_ij)) / r,
  //   dA_i = sum_j c (dmu e + mu de),  dB_i = sum_j c (2 mu dmu e + mu^2 de)
  // over the pairs that act (approaching, apart, real).
  template <bool kGrad, int NT>
  static void grad_viscosity_jvp_block16(const Packed& p, const Packed* q,
                                         const int32_t* __restrict j, const float* __restrict L,
                                         float h, float* const* dF, float* const* dA,
                                         float* const* dB, int64_t n, int64_t K, int64_t i0,
                                         int64_t i1) {
    alignas(64) float M[kGrad ? NT : 1][9][kBlock] = {}, accA[NT][3][kBlock] = {},
                      accB[NT][3][kBlock] = {};
    const float vref = volume_unit(h);
    const Spline16 S(h, vref);
    const V zr = zero(), hv = set1(h), eps2 = set1(0.01f * h * h), two = set1(2.f),
            one = set1(1.f), inv_vref = set1(1.f / vref);
    const int64_t Kb = block_slots(j, n, K, i0, i1);
    for (int64_t k = 0; k < Kb; ++k) {
      const int32_t* jk = j + k * n;
      for (int64_t i = i0; i < i1; i += W) {
        const int64_t m = i1 - i < W ? i1 - i : W, l = i - i0;
        V r[W], d[NT > 2 ? 2 : 1][W];
        neighbour_cols(p.rows, jk + i, m, r);
        for (int u = 0; u < (NT > 2 ? 2 : 1); ++u) neighbour_cols(q[u].rows, jk + i, m, d[u]);
        V XX[3], xij[3], vij[3], R2 = zr, r2 = zr, vr = zr;
        for (int a = 0; a < 3; ++a) {
          XX[a] = sub(col(p, 3 + a, i), r[3 + a]);      // X_i - X_j
          R2 = fmadd(XX[a], XX[a], R2);
          xij[a] = sub(col(p, a, i), r[a]);
          vij[a] = sub(col(p, 7 + a, i), r[7 + a]);
          r2 = fmadd(xij[a], xij[a], r2);
          vr = fmadd(vij[a], xij[a], vr);
        }
        const Mask ok = real_pairs(R2, m);
        V dw, dw_r;
        spline16(S, safe_r2(ok, R2), dw, dw_r, nullptr);
        const V s = maskz_mul(ok, r[6], dw_r);         // gw = s X_ij
        const Mask on = lt(vr, zr) & gt(r2, zr) & ok;
        const V Pd = add(r2, eps2);
        const V mu = div(mul(hv, vr), Pd);
        const V inv_r = maskz_div(on, one, sqrt(r2));  // 0 off the pairs that act
        const V c = mul(mul(r[10], dw), inv_vref);     // m_j dW/dR
        const V cmu = mul(c, mu), cmumu = mul(cmu, mu);
        V e[3];
        for (int a = 0; a < 3; ++a) e[a] = mul(xij[a], inv_r);
        for (int t = 0; t < NT; ++t) {
          const Packed& qt = q[t / 2];
          const V* dr = d[t / 2];
          const int o = 6 * (t % 2);
          V dxij[3], dr2 = zr, dvr = zr, edx = zr;
          for (int a = 0; a < 3; ++a) {
            dxij[a] = sub(col(qt, o + a, i), dr[o + a]);
            const V dvij = sub(col(qt, o + 3 + a, i), dr[o + 3 + a]);
            dr2 = fmadd(xij[a], dxij[a], dr2);
            dvr = fmadd(dvij, xij[a], fmadd(vij[a], dxij[a], dvr));
            edx = fmadd(e[a], dxij[a], edx);
          }
          if constexpr (kGrad)
            for (int b = 0; b < 3; ++b) {
              const V gwb = mul(s, XX[b]);
              for (int a = 0; a < 3; ++a)
                store(M[t][a * 3 + b] + l, fnmadd(dxij[a], gwb, load(M[t][a * 3 + b] + l)));
            }
          const V dmu = div(fnmadd(mu, mul(two, dr2), mul(hv, dvr)), Pd);
          const V cdmu = mul(c, dmu), cdmu2 = mul(two, mul(cdmu, mu));
          for (int a = 0; a < 3; ++a) {
            const V de = mul(fnmadd(e[a], edx, dxij[a]), inv_r);
            store(accA[t][a] + l, add(load(accA[t][a] + l), fmadd(cdmu, e[a], mul(cmu, de))));
            store(accB[t][a] + l, add(load(accB[t][a] + l), fmadd(cdmu2, e[a], mul(cmumu, de))));
          }
        }
      }
    }
    for (int t = 0; t < NT; ++t)
      for (int64_t i = i0; i < i1; ++i) {
        const int64_t o = i - i0;
        if constexpr (kGrad) {
          const float* Li = L + i * 9;
          for (int a = 0; a < 3; ++a)
            for (int b = 0; b < 3; ++b) {
              float s = 0;
              for (int c = 0; c < 3; ++c) s += M[t][a * 3 + c][o] * Li[b * 3 + c];
              dF[t][i * 9 + a * 3 + b] = s;
            }
        }
        for (int a = 0; a < 3; ++a) dA[t][i * 3 + a] = accA[t][a][o], dB[t][i * 3 + a] = accB[t][a][o];
      }
  }

  // The tangent of grad_block16's sums (F and, with kVisc, the viscosity sums) in the reference
  // geometry (X, V, L), for a traced reference update: the derivative of what that loop
  // computes from X, V and L, the weights' tangents formed here and no stored weight tangent
  // read. With XX = X_i - X_j, R = |XX|, dR = XX.dXX / R, s = V_j dW/dR / R, gw = s XX and
  // M_i = sum_j (x_j - x_i) (x) gw (F_i = M_i L_i^T):
  //   ds = dV_j dW/dR / R + V_j (d2W/dR2 - dW/dR / R) XX.dXX / R^2,  dgw = ds XX + s dXX,
  //   dF_i = [sum_j (x_j - x_i) (x) dgw] L_i^T + M_i dL_i^T,
  //   dA_i = -sum_j [on] m_j d2W/dR2 dR mu (x_j - x_i) / r,  dB_i the same with mu^2
  // (the viscosity reads the reference slope dW/dR at the current direction: its tangent is
  // the slope's). Rows p: pack_grad's (x 0-2, X 3-5, V 6, and with kVisc v 7-9, m 10); rows q:
  // pack_geo4's, NT <= 4 directions of (dX, dV) in one row; dL: NT pointers to (n, 3, 3).
  template <bool kVisc, int NT>
  static void grad_viscosity_geo_jvp_block16(const Packed& p, const Packed& q,
                                             const int32_t* __restrict j,
                                             const float* __restrict L, const float* const* dL,
                                             float h, float* const* dF, float* const* dA,
                                             float* const* dB, int64_t n, int64_t K, int64_t i0,
                                             int64_t i1) {
    alignas(64) float M[9][kBlock] = {}, dM[NT][9][kBlock] = {},
                      accA[kVisc ? NT : 1][3][kBlock] = {}, accB[kVisc ? NT : 1][3][kBlock] = {};
    const float vref = volume_unit(h);
    const Spline16 S(h, vref);
    const V zr = zero(), hv = set1(h), eps2 = set1(0.01f * h * h), one = set1(1.f),
            inv_vref = set1(1.f / vref);
    const int64_t Kb = block_slots(j, n, K, i0, i1);
    for (int64_t k = 0; k < Kb; ++k) {
      const int32_t* jk = j + k * n;
      for (int64_t i = i0; i < i1; i += W) {
        const int64_t m = i1 - i < W ? i1 - i : W, l = i - i0;
        V r[W], dr[W];
        neighbour_cols(p.rows, jk + i, m, r);
        neighbour_cols(q.rows, jk + i, m, dr);
        V XX[3], dx[3], R2 = zr;
        for (int a = 0; a < 3; ++a) {
          XX[a] = sub(col(p, 3 + a, i), r[3 + a]);      // X_i - X_j
          R2 = fmadd(XX[a], XX[a], R2);
          dx[a] = sub(r[a], col(p, a, i));              // x_j - x_i
        }
        const Mask ok = real_pairs(R2, m);
        const V R2s = safe_r2(ok, R2);
        V dw, dw_r, d2w, inv_R;
        spline16(S, R2s, dw, dw_r, nullptr, &d2w, &inv_R);
        const V s = maskz_mul(ok, r[6], dw_r);          // gw = s XX
        const V inv_R2 = maskz_div(ok, one, R2s);       // 0 off the real pairs
        const V g2 = mul(sub(d2w, dw_r), inv_R2);       // d(dW/dR / R) = g2 XX.dXX
        for (int b = 0; b < 3; ++b) {
          const V gwb = mul(s, XX[b]);
          for (int a = 0; a < 3; ++a)
            store(M[a * 3 + b] + l, fmadd(dx[a], gwb, load(M[a * 3 + b] + l)));
        }
        V mu = zr, mu2 = zr, wv = zr;
        if constexpr (kVisc) {      // as grad_block16<true>, with x_ij = -dx
          V r2 = zr, vr = zr;
          for (int a = 0; a < 3; ++a) {
            r2 = fmadd(dx[a], dx[a], r2);
            vr = fmadd(sub(r[7 + a], col(p, 7 + a, i)), dx[a], vr);
          }
          const Mask on = lt(vr, zr) & gt(r2, zr) & ok;
          mu = div(mul(hv, vr), add(r2, eps2));
          mu2 = mul(mu, mu);
          // m_j d2W/dR2 / (r R): times XX.dXX it is the tangent of m_j dW/dR / r
          wv = mul(maskz_div(on, mul(mul(r[10], d2w), inv_vref), sqrt(r2)), inv_R);
        }
        const V dwr_ok = maskz_mul(ok, one, dw_r);
        for (int t = 0; t < NT; ++t) {
          V dXX[3], XdX = zr;
          for (int b = 0; b < 3; ++b) {
            dXX[b] = sub(col(q, 4 * t + b, i), dr[4 * t + b]);
            XdX = fmadd(XX[b], dXX[b], XdX);
          }
          const V ds = fmadd(dr[4 * t + 3], dwr_ok, mul(r[6], mul(g2, XdX)));
          for (int b = 0; b < 3; ++b) {
            const V dgwb = fmadd(ds, XX[b], mul(s, dXX[b]));
            for (int a = 0; a < 3; ++a)
              store(dM[t][a * 3 + b] + l, fmadd(dx[a], dgwb, load(dM[t][a * 3 + b] + l)));
          }
          if constexpr (kVisc) {
            const V dwm = mul(mul(wv, XdX), mu), dwmm = mul(mul(wv, XdX), mu2);
            for (int a = 0; a < 3; ++a) {
              store(accA[t][a] + l, fnmadd(dwm, dx[a], load(accA[t][a] + l)));
              store(accB[t][a] + l, fnmadd(dwmm, dx[a], load(accB[t][a] + l)));
            }
          }
        }
      }
    }
    for (int t = 0; t < NT; ++t)
      for (int64_t i = i0; i < i1; ++i) {
        const float *Li = L + i * 9, *dLi = dL[t] + i * 9;
        const int64_t o = i - i0;
        for (int a = 0; a < 3; ++a)
          for (int b = 0; b < 3; ++b) {
            float s = 0;
            for (int c = 0; c < 3; ++c)
              s += dM[t][a * 3 + c][o] * Li[b * 3 + c] + M[a * 3 + c][o] * dLi[b * 3 + c];
            dF[t][i * 9 + a * 3 + b] = s;
          }
        if constexpr (kVisc)
          for (int a = 0; a < 3; ++a)
            dA[t][i * 3 + a] = accA[t][a][o], dB[t][i * 3 + a] = accB[t][a][o];
      }
  }

  // The whole tangent of grad_block16's sums (F and, with kVisc, the viscosity sums) for a
  // traced reference update, in the run's inputs (dx, dv) and in the reference geometry
  // (dX, dV, dL) at once: the sum of grad_viscosity_jvp_block16 (without kVisc, F's own loop on
  // dx) and of grad_viscosity_geo_jvp_block16, in one pass. With the notation of those two, and
  // dc = m_j d2W/dR2 dR the tangent of c = m_j dW/dR in the geometry:
  //   dF_i = [sum_j (dx_j - dx_i) (x) gw + (x_j - x_i) (x) dgw] L_i^T + M_i dL_i^T,
  //   dA_i = sum_j (c dmu + dc mu) e + c mu de,  dB_i = sum_j (2 c mu dmu + dc mu^2) e + c mu^2 de
  // over the pairs that act. Rows p: pack_grad's (x, X, V, and with kVisc v, m); rows q[t], one
  // table per direction, pack_grad's on the tangents (dx 0-2, dX 3-5, dV 6, dv 7-9): each pair's
  // primal numbers (the spline and its slope, gw, mu, e, the mask) are formed once for all NT,
  // where the two passes apart form them twice and transpose the primal rows twice.
  template <bool kVisc, int NT>
  static void grad_viscosity_tangent_block16(const Packed& p, const Packed* q,
                                             const int32_t* __restrict j,
                                             const float* __restrict L, const float* const* dL,
                                             float h, float* const* dF, float* const* dA,
                                             float* const* dB, int64_t n, int64_t K, int64_t i0,
                                             int64_t i1) {
    alignas(64) float M[9][kBlock] = {}, dM[NT][9][kBlock] = {},
                      accA[kVisc ? NT : 1][3][kBlock] = {}, accB[kVisc ? NT : 1][3][kBlock] = {};
    const float vref = volume_unit(h);
    const Spline16 S(h, vref);
    const V zr = zero(), hv = set1(h), eps2 = set1(0.01f * h * h), one = set1(1.f),
            two = set1(2.f), inv_vref = set1(1.f / vref);
    const int64_t Kb = block_slots(j, n, K, i0, i1);
    for (int64_t k = 0; k < Kb; ++k) {
      const int32_t* jk = j + k * n;
      for (int64_t i = i0; i < i1; i += W) {
        const int64_t m = i1 - i < W ? i1 - i : W, l = i - i0;
        V r[W], d[NT][W];
        neighbour_cols(p.rows, jk + i, m, r);
        for (int t = 0; t < NT; ++t) neighbour_cols(q[t].rows, jk + i, m, d[t]);
        V XX[3], dx[3], gw[3], R2 = zr;
        for (int a = 0; a < 3; ++a) {
          XX[a] = sub(col(p, 3 + a, i), r[3 + a]);      // X_i - X_j
          R2 = fmadd(XX[a], XX[a], R2);
          dx[a] = sub(r[a], col(p, a, i));              // x_j - x_i
        }
        const Mask ok = real_pairs(R2, m);
        const V R2s = safe_r2(ok, R2);
        V dw, dw_r, d2w, inv_R;
        spline16(S, R2s, dw, dw_r, nullptr, &d2w, &inv_R);
        const V s = maskz_mul(ok, r[6], dw_r);          // gw = s XX
        const V g2 = mul(sub(d2w, dw_r), maskz_div(ok, one, R2s));   // d(dW/dR / R) = g2 XX.dXX
        const V dwr_ok = maskz_mul(ok, one, dw_r);
        for (int b = 0; b < 3; ++b) {
          gw[b] = mul(s, XX[b]);
          for (int a = 0; a < 3; ++a)
            store(M[a * 3 + b] + l, fmadd(dx[a], gw[b], load(M[a * 3 + b] + l)));
        }
        // the viscosity's primal numbers, with x_ij = -dx: e = dx / r (= -x_ij / r), 0 off the
        // pairs that act; c = m_j dW/dR, cd = m_j d2W/dR2 / R (dc = cd XX.dXX)
        V vx[3], e[3], Pd = one, mu = zr, inv_r = zr, c = zr, cd = zr, cmu = zr, cmumu = zr;
        if constexpr (kVisc) {
          V r2 = zr, vr = zr;
          for (int a = 0; a < 3; ++a) {
            vx[a] = sub(r[7 + a], col(p, 7 + a, i));    // v_j - v_i
            r2 = fmadd(dx[a], dx[a], r2);
            vr = fmadd(vx[a], dx[a], vr);
          }
          const Mask on = lt(vr, zr) & gt(r2, zr) & ok;
          Pd = add(r2, eps2);
          mu = div(mul(hv, vr), Pd);
          inv_r = maskz_div(on, one, sqrt(r2));
          c = mul(mul(r[10], dw), inv_vref);
          cd = mul(mul(mul(r[10], d2w), inv_vref), inv_R);
          cmu = mul(c, mu), cmumu = mul(cmu, mu);
          for (int a = 0; a < 3; ++a) e[a] = mul(dx[a], inv_r);
        }
        for (int t = 0; t < NT; ++t) {
          const Packed& qt = q[t];
          const V* dt = d[t];
          V ddx[3], dXX[3], XdX = zr;
          for (int b = 0; b < 3; ++b) {
            dXX[b] = sub(col(qt, 3 + b, i), dt[3 + b]);
            XdX = fmadd(XX[b], dXX[b], XdX);
            ddx[b] = sub(dt[b], col(qt, b, i));         // dx_j - dx_i
          }
          const V ds = fmadd(dt[6], dwr_ok, mul(r[6], mul(g2, XdX)));
          for (int b = 0; b < 3; ++b) {
            const V dgwb = fmadd(ds, XX[b], mul(s, dXX[b]));
            for (int a = 0; a < 3; ++a) {
              float* o = dM[t][a * 3 + b] + l;
              store(o, fmadd(ddx[a], gw[b], fmadd(dx[a], dgwb, load(o))));
            }
          }
          if constexpr (kVisc) {
            V dr2 = zr, dvr = zr, edx = zr;
            for (int a = 0; a < 3; ++a) {
              const V dvx = sub(dt[7 + a], col(qt, 7 + a, i));
              dr2 = fmadd(dx[a], ddx[a], dr2);
              dvr = fmadd(dvx, dx[a], fmadd(vx[a], ddx[a], dvr));
              edx = fmadd(e[a], ddx[a], edx);
            }
            const V dmu = div(fnmadd(mu, mul(two, dr2), mul(hv, dvr)), Pd);
            const V dc = mul(cd, XdX);
            const V kA = fmadd(c, dmu, mul(dc, mu));
            const V kB = fmadd(mul(two, mul(c, mu)), dmu, mul(dc, mul(mu, mu)));
            for (int a = 0; a < 3; ++a) {
              // the sums' e and de are those of x_ij = -dx: both enter with a minus
              const V de = mul(fnmadd(e[a], edx, ddx[a]), inv_r);
              store(accA[t][a] + l, sub(load(accA[t][a] + l), fmadd(kA, e[a], mul(cmu, de))));
              store(accB[t][a] + l, sub(load(accB[t][a] + l), fmadd(kB, e[a], mul(cmumu, de))));
            }
          }
        }
      }
    }
    for (int t = 0; t < NT; ++t)
      for (int64_t i = i0; i < i1; ++i) {
        const float *Li = L + i * 9, *dLi = dL[t] + i * 9;
        const int64_t o = i - i0;
        for (int a = 0; a < 3; ++a)
          for (int b = 0; b < 3; ++b) {
            float s = 0;
            for (int c = 0; c < 3; ++c)
              s += dM[t][a * 3 + c][o] * Li[b * 3 + c] + M[a * 3 + c][o] * dLi[b * 3 + c];
            dF[t][i * 9 + a * 3 + b] = s;
          }
        if constexpr (kVisc)
          for (int a = 0; a < 3; ++a)
            dA[t][i * 3 + a] = accA[t][a][o], dB[t][i * 3 + a] = accB[t][a][o];
      }
  }

  static void viscosity_block16(const Packed& p, const int32_t* __restrict j, float h,
                                float* __restrict A, float* __restrict B, int64_t n, int64_t K,
                                int64_t i0, int64_t i1) {
    alignas(64) float accA[3][kBlock] = {}, accB[3][kBlock] = {};
    const Spline16 S(h);
    const V hv = set1(h), eps2 = set1(0.01f * h * h);
    for_each_group16(p, j, n, K, i0, i1, [&](int64_t k, int64_t i, int64_t l, int64_t m,
                                           const V* r) {
      V xij[3], vij[3], r2, vr, dw;
      Mask on;
      viscosity_pair16(p, r, i, m, S, xij, vij, r2, vr, dw, on);
      const V mu = div(mul(hv, vr), add(r2, eps2));
      const V w = maskz_div(on, mul(r[6], dw), sqrt(r2));
      const V wm = mul(w, mu), wmm = mul(wm, mu);
      for (int a = 0; a < 3; ++a) {
        store(accA[a] + l, fmadd(wm, xij[a], load(accA[a] + l)));
        store(accB[a] + l, fmadd(wmm, xij[a], load(accB[a] + l)));
      }
    });
    for (int64_t i = i0; i < i1; ++i)
      for (int a = 0; a < 3; ++a) {
        A[i * 3 + a] = accA[a][i - i0];
        B[i * 3 + a] = accB[a][i - i0];
      }
  }
};

}  // namespace jsph::simd::JSPH_SIMD_NS
