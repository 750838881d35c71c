// The batch layout of jsph's batched tangent ops (native_pairs.cc, native_material.cc): the
// leading vmap axes an "expand_dims" call gets, the strides of each argument over them, and the
// schedule of directions kDir at a time over XLA's thread pool.
#pragma once

#include <algorithm>
#include <cstdint>
#include <initializer_list>
#include <type_traits>

#include "native_common.h"
#include "xla/ffi/api/ffi.h"

namespace jsph {

namespace ffi = xla::ffi;

// Tangent directions per pass of the batched tangent loops (their accumulators' leading size).
constexpr int kDir = 4;

// The tangent ops are called with vmap_method "expand_dims" (jsph/native/ffi.py): under vmap
// every argument gets the leading batch axes, of size 1 where it is not batched, and the outputs
// have them in full. The tangent directions of one primal (a vmap of jvp, or of jacfwd, over
// directions: the last batch axis, where no primal argument is batched) are computed in one pass
// over the pairs; other batch axes (sweep members) are separate groups of blocks of one parallel
// loop.
struct TangentBatch {
  static constexpr int kMaxAxes = 6;
  int L = 0;                        // batch axes
  int64_t shape[kMaxAxes] = {};     // their sizes (the outputs')
  int64_t size = 1;                 // their product

  // Strides (elements) of an argument of base rank `base` over the batch axes (0 where size 1).
  ffi::Error strides(ffi::AnyBuffer::Dimensions d, int base, int64_t* st) const {
    if (int(d.size()) != L + base)
      return ffi::Error::InvalidArgument("jsph: a tangent op's arguments have other batch axes");
    int64_t acc = 1;
    for (size_t r = L; r < d.size(); ++r) acc *= d[r];
    for (int a = L - 1; a >= 0; --a) {
      if (d[a] != 1 && d[a] != shape[a])
        return ffi::Error::InvalidArgument("jsph: a tangent op's batch axes do not broadcast");
      st[a] = d[a] == 1 ? 0 : acc;
      acc *= d[a];
    }
    return ffi::Error::Success();
  }
  int64_t offset(int64_t b, const int64_t* st) const {
    int64_t off = 0;
    for (int a = L - 1; a >= 0; --a) off += (b % shape[a]) * st[a], b /= shape[a];
    return off;
  }
};

// The batch layout of a batched tangent op's call (vmap_method "expand_dims", see TangentBatch):
// the batch axes from the first output (base rank `out_base`) and the strides of each argument
// (its dimensions and base rank). The directions are the last batch axis where every argument
// marked `shared` (the primal data the pass reads once for all directions) has stride 0 along
// it; otherwise every batch index is its own group of one direction.
struct TangentArg {
  ffi::AnyBuffer::Dimensions dims;
  int base;
  int64_t* st;
  bool shared;
};
inline ffi::Error tangent_layout(ffi::AnyBuffer::Dimensions od, int out_base,
                                 std::initializer_list<TangentArg> args, TangentBatch& tb,
                                 int64_t& nd, int64_t& groups) {
  tb.L = int(od.size()) - out_base;
  if (tb.L < 0 || tb.L > TangentBatch::kMaxAxes)
    return ffi::Error::InvalidArgument("jsph: bad ranks of a tangent op");
  for (int a = 0; a < tb.L; ++a) tb.shape[a] = od[a], tb.size *= od[a];
  bool shared = tb.L > 0;
  for (const auto& arg : args) {
    if (auto e = tb.strides(arg.dims, arg.base, arg.st); e.failure()) return e;
    if (arg.shared && tb.L > 0 && arg.st[tb.L - 1] != 0) shared = false;
  }
  nd = shared ? tb.shape[tb.L - 1] : 1;
  groups = tb.size / nd;
  return ffi::Error::Success();
}

// One parallel loop over every (group, chunk of up to kDir directions, block of particles) of a
// batched tangent op: body(first, nt, i0, i1), `first` the flat batch index of the chunk's first
// direction and nt its number of directions.
template <class Body>
void direction_chunks(ffi::ThreadPool& pool, int64_t groups, int64_t nd, int64_t n,
                      Body&& body) {
  const int64_t chunks = (nd + kDir - 1) / kDir, nb = (n + kBlock - 1) / kBlock;
  parallel_blocks(pool, groups * chunks * nb * kBlock, [&](int64_t t0, int64_t) {
    const int64_t task = t0 / kBlock, b = task % nb, c = (task / nb) % chunks,
                  grp = task / (nb * chunks);
    const int64_t first = grp * nd + c * kDir;
    body(first, int(std::min<int64_t>(kDir, nd - c * kDir)), b * kBlock,
         std::min(n, (b + 1) * kBlock));
  });
}

// f(std::integral_constant<int, nt>) for a direction count 1 <= nt <= kDir.
template <class F>
void by_count(int nt, F&& f) {
  switch (nt) {
    case 1: f(std::integral_constant<int, 1>{}); break;
    case 2: f(std::integral_constant<int, 2>{}); break;
    case 3: f(std::integral_constant<int, 3>{}); break;
    default: f(std::integral_constant<int, 4>{}); break;
  }
}

}  // namespace jsph
