// Helpers shared by jsph's native CPU loops (native_pairs.cc, native_material.cc): the block
// scheduler on XLA's intra-op thread pool and the run-time dimension dispatch.
#pragma once

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <memory>
#include <thread>
#include <type_traits>

#include "xla/ffi/api/ffi.h"

namespace jsph {

namespace ffi = xla::ffi;

constexpr int64_t kBlock = 256;   // particles per task: accumulators stay in L1

// Run body(i0, i1) over [0, n) in blocks on XLA's thread pool. The caller claims blocks too and
// then waits only for blocks other threads have already claimed (and are running), so it cannot
// deadlock when every pool thread is itself inside such a call. Tasks that start late find no
// block left and return without touching `body`.
template <class Body>
void parallel_blocks(ffi::ThreadPool& pool, int64_t n, Body&& body) {
  const int64_t nb = (n + kBlock - 1) / kBlock;
  const int64_t nt = std::min<int64_t>(pool.num_threads(), nb);
  if (nt <= 1) {
    for (int64_t b = 0; b < nb; ++b) body(b * kBlock, std::min(n, (b + 1) * kBlock));
    return;
  }
  struct Shared {
    std::atomic<int64_t> next{0}, done{0};
  };
  auto sh = std::make_shared<Shared>();
  auto* bp = &body;
  auto run = [sh, bp, nb, n]() {
    for (int64_t b; (b = sh->next.fetch_add(1)) < nb;) {
      (*bp)(b * kBlock, std::min(n, (b + 1) * kBlock));
      sh->done.fetch_add(1, std::memory_order_release);
    }
  };
  for (int64_t t = 1; t < nt; ++t) pool.Schedule(decltype(run)(run));
  run();
  while (sh->done.load(std::memory_order_acquire) < nb) std::this_thread::yield();
}

// f(std::integral_constant<int, D>) for the run-time dimension D (2 or 3), so each loop is
// compiled with D known and its small vector loops unrolled.
template <class F>
void by_dim(int D, F&& f) {
  if (D == 3) f(std::integral_constant<int, 3>{});
  else f(std::integral_constant<int, 2>{});
}

}  // namespace jsph
