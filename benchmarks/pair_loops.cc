// Interleaved A/B timing of the native pair loops (benchmarks/pair_loops.py compiles and runs it).
//
// It includes jsph/native/native_pairs.cc itself, so every implementation of each float32 3-D loop is
// the library's own: the portable one (one gather per neighbour value, stored pair weights) and
// the packed-row ones this CPU runs, AVX2 and AVX-512 (native_packed.h on native_simd.h, including
// the packing pass, the pair weights recomputed from X, V and L).
// Each repetition calls every variant once in turn, so the machine's drift (tens of percent
// from hour to hour here) hits all variants alike; the medians are compared.
//
//   pair_loops DIR REPS THREADS   reads DIR/<name>.bin (written by pair_loops.py), prints JSON
#include "../jsph/native/native_pairs.cc"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <ctime>
#include <fstream>
#include <functional>
#include <string>
#include <thread>
#include <vector>

namespace {

int64_t n = 0, K = 0;
int threads = 2;

template <class T>
std::vector<T> load(const std::string& dir, const std::string& name, int64_t count) {
  std::vector<T> v(count);
  std::ifstream f(dir + "/" + name + ".bin", std::ios::binary);
  f.read(reinterpret_cast<char*>(v.data()), count * sizeof(T));
  if (!f) {
    std::fprintf(stderr, "pair_loops: cannot read %s/%s.bin\n", dir.c_str(), name.c_str());
    std::exit(2);
  }
  return v;
}

// The blocks of [0, n) over `threads` threads, claimed dynamically as jsph::parallel_blocks does
// on XLA's pool. The workers are started once and wait (spinning, then yielding) for the next
// call, as a warm thread pool does: a thread started per call would cost the packed loops, which
// make two passes (pack, then compute), twice what it costs the portable ones.
class Workers {
 public:
  explicit Workers(int count) {
    for (int t = 0; t < count; ++t)
      pool_.emplace_back([this] {
        for (int64_t seen = 0;;) {
          int64_t g;
          while ((g = gen_.load(std::memory_order_acquire)) == seen) std::this_thread::yield();
          seen = g;
          if (stop_.load()) return;
          (*job_)();
          done_.fetch_add(1, std::memory_order_acq_rel);
        }
      });
  }
  ~Workers() {
    stop_.store(true);
    gen_.fetch_add(1, std::memory_order_acq_rel);
    for (auto& t : pool_) t.join();
  }
  void run(const std::function<void()>& job) {
    job_ = &job;
    done_.store(0);
    gen_.fetch_add(1, std::memory_order_acq_rel);
    job();
    while (done_.load(std::memory_order_acquire) < int(pool_.size())) std::this_thread::yield();
  }

 private:
  std::vector<std::thread> pool_;
  std::atomic<int64_t> gen_{0};
  std::atomic<int> done_{0};
  std::atomic<bool> stop_{false};
  const std::function<void()>* job_ = nullptr;
};
Workers* workers = nullptr;

template <class Body>
void blocks(Body&& body) {
  std::atomic<int64_t> next{0};
  const int64_t nb = (n + kBlock - 1) / kBlock;
  const std::function<void()> run = [&] {
    for (int64_t b; (b = next.fetch_add(1)) < nb;) body(b * kBlock, std::min(n, (b + 1) * kBlock));
  };
  workers->run(run);
}

double seconds() {
  return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch())
      .count();
}

// CPU time of the calling thread: with one thread (no workers) the whole call's work, and
// unlike the wall time blind to the time the thread waits for a core on a shared machine.
double thread_seconds() {
  timespec t;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t);
  return double(t.tv_sec) + 1e-9 * double(t.tv_nsec);
}

double max_rel_diff(const std::vector<float>& a, const std::vector<float>& b) {
  double d = 0, s = 0;
  for (size_t i = 0; i < a.size(); ++i) {
    d = std::max(d, double(std::fabs(a[i] - b[i])));
    s = std::max(s, double(std::fabs(b[i])));
  }
  return s > 0 ? d / s : d;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 4) {
    std::fprintf(stderr, "usage: pair_loops DIR REPS THREADS\n");
    return 2;
  }
  const std::string dir = argv[1];
  const int reps = std::atoi(argv[2]);
  threads = std::max(1, std::atoi(argv[3]));
  Workers pool(threads - 1);
  workers = &pool;
  {
    auto shape = load<int64_t>(dir, "shape", 2);
    n = shape[0];
    K = shape[1];
  }
  const auto x = load<float>(dir, "x", n * 3), v = load<float>(dir, "v", n * 3),
             m = load<float>(dir, "m", n), F = load<float>(dir, "F", n * 9),
             P = load<float>(dir, "P", n * 9), X = load<float>(dir, "X", n * 3),
             c = load<float>(dir, "c", K * n * 3), g = load<float>(dir, "g", K * n * 3),
             gsum = load<float>(dir, "gsum", n * 3),
             hg = load<float>(dir, "hg", K * n), dwdr = load<float>(dir, "dwdr", K * n),
             vol = load<float>(dir, "vol", n), hv = load<float>(dir, "h", 1),
             L_ = load<float>(dir, "L", n * 9);
  const auto j = load<int32_t>(dir, "j", K * n);
  const float h = hv[0];

  struct Variant {
    std::string term, impl;
    std::vector<float> out1, out2, out3;
    std::function<void(Variant&)> run;
    std::vector<double> t, cpu;
  };
  std::vector<Variant> vs;
  auto add = [&](const char* term, const char* impl, int64_t w1, int64_t w2,
                 std::function<void(Variant&)> fn, int64_t w3 = 1) {
    vs.push_back({term, impl, std::vector<float>(n * w1), std::vector<float>(n * w2),
                  std::vector<float>(n * w3), fn, {}, {}});
  };
  add("internal_force", "portable", 3, 1, [&](Variant& o) {
    blocks([&](int64_t a, int64_t b) {
      force_block<float, 3>(P.data(), j.data(), c.data(), gsum.data(), vol.data(), o.out1.data(),
                            n, K, a, b);
    });
  });
  add("hourglass", "portable", 3, 1, [&](Variant& o) {
    blocks([&](int64_t a, int64_t b) {
      hourglass_block<float, 3>(x.data(), F.data(), j.data(), X.data(), hg.data(), o.out1.data(),
                                n, K, a, b);
    });
  });
  add("hourglass_energy", "portable", 3, 9, [&](Variant& o) {
    blocks([&](int64_t a, int64_t b) {
      hourglass_energy_block<float, 3>(x.data(), F.data(), j.data(), X.data(), hg.data(),
                                       o.out1.data(), o.out2.data(), n, K, a, b);
    });
  });
  add("viscosity", "portable", 3, 3, [&](Variant& o) {
    blocks([&](int64_t a, int64_t b) {
      viscosity_block<float, 3>(x.data(), v.data(), m.data(), j.data(), dwdr.data(), h,
                                o.out1.data(), o.out2.data(), n, K, a, b);
    });
  });
  add("deformation_gradient", "portable", 9, 1, [&](Variant& o) {
    blocks([&](int64_t a, int64_t b) {
      grad_block<float, 3>(x.data(), j.data(), g.data(), o.out1.data(), n, K, a, b);
    });
  });
  add("grad_viscosity", "portable", 9, 3, [&](Variant& o) {     // the two loops back to back
    blocks([&](int64_t a, int64_t b) {
      grad_block<float, 3>(x.data(), j.data(), g.data(), o.out1.data(), n, K, a, b);
      viscosity_block<float, 3>(x.data(), v.data(), m.data(), j.data(), dwdr.data(), h,
                                o.out2.data(), o.out3.data(), n, K, a, b);
    });
  }, 3);
  // The packed variants this CPU runs (each ISA's own copy of native_packed.h).
  std::vector<std::string> packed;
  simd::Packed pk;
  if (!simd::packed(n, true, pk)) return 3;
  auto pack = [&](auto&& fill) {
    blocks([&](int64_t a, int64_t b) { fill(a, b); });
    simd::zero_tail(pk, n);
  };
  auto add_packed = [&](const char* impl, auto Lp) {
    using L = decltype(Lp);
    packed.push_back(impl);
    add("internal_force", impl, 3, 1, [&](Variant& o) {
      pack([&](int64_t a, int64_t b) {
        L::pack_force(pk, P.data(), L_.data(), X.data(), vol.data(), h, a, b);
      });
      float* f[1] = {o.out1.data()};
      blocks([&](int64_t a, int64_t b) { L::template force_block16<1>(pk, nullptr, j.data(), h, f, n, K, a, b); });
    });
    add("hourglass", impl, 3, 1, [&](Variant& o) {
      pack([&](int64_t a, int64_t b) {
        L::pack_hourglass(pk, x.data(), F.data(), X.data(), vol.data(), h, a, b);
      });
      blocks([&](int64_t a, int64_t b) {
        L::hourglass_block16(pk, j.data(), h, o.out1.data(), n, K, a, b);
      });
    });
    add("hourglass_energy", impl, 3, 9, [&](Variant& o) {
      pack([&](int64_t a, int64_t b) {
        L::pack_hourglass(pk, x.data(), F.data(), X.data(), vol.data(), h, a, b);
      });
      float *s_[1] = {o.out1.data()}, *Pi[1] = {o.out2.data()};
      blocks([&](int64_t a, int64_t b) {
        L::template hourglass_energy_block16<1>(pk, nullptr, j.data(), h, s_, Pi, n, K, a, b);
      });
    });
    add("viscosity", impl, 3, 3, [&](Variant& o) {
      pack([&](int64_t a, int64_t b) {
        L::pack_viscosity(pk, x.data(), v.data(), m.data(), X.data(), a, b);
      });
      blocks([&](int64_t a, int64_t b) {
        L::viscosity_block16(pk, j.data(), h, o.out1.data(), o.out2.data(), n, K, a, b);
      });
    });
    add("deformation_gradient", impl, 9, 1, [&](Variant& o) {
      pack([&](int64_t a, int64_t b) {
        L::pack_grad(pk, x.data(), X.data(), vol.data(), h, nullptr, nullptr, a, b);
      });
      blocks([&](int64_t a, int64_t b) {
        L::template grad_block16<false>(pk, j.data(), L_.data(), h, o.out1.data(), nullptr,
                                        nullptr, n, K, a, b);
      });
    });
    add("grad_viscosity", impl, 9, 3, [&](Variant& o) {
      pack([&](int64_t a, int64_t b) {
        L::pack_grad(pk, x.data(), X.data(), vol.data(), h, v.data(), m.data(), a, b);
      });
      blocks([&](int64_t a, int64_t b) {
        L::template grad_block16<true>(pk, j.data(), L_.data(), h, o.out1.data(), o.out2.data(),
                                       o.out3.data(), n, K, a, b);
      });
    }, 3);
  };
#if JSPH_SIMD_X86
  const simd::Isa best = simd::supported();
  if (best >= simd::Isa::kAvx2) add_packed("avx2", simd::avx2::Loops{});
  if (best >= simd::Isa::kAvx512) add_packed("avx512", simd::avx512::Loops{});
#endif
  for (auto& o : vs) o.run(o);                       // warm-up
  for (int r = 0; r < reps; ++r)
    for (auto& o : vs) {
      const double t0 = seconds(), c0 = thread_seconds();
      o.run(o);
      o.t.push_back(seconds() - t0);
      o.cpu.push_back(thread_seconds() - c0);
    }
  std::printf("{\"particles\": %lld, \"slots\": %lld, \"threads\": %d, \"reps\": %d, "
              "\"packed_available\": [",
              (long long)n, (long long)K, threads, reps);
  for (size_t q = 0; q < packed.size(); ++q)
    std::printf("%s\"%s\"", q ? ", " : "", packed[q].c_str());
  std::printf("], \"variants\": [");
  for (size_t q = 0; q < vs.size(); ++q) {
    auto& o = vs[q];
    std::vector<double> t = o.t;
    std::sort(t.begin(), t.end());
    std::vector<double> c = o.cpu;
    std::sort(c.begin(), c.end());
    double diff = 0;
    for (auto& p : vs)                               // against the portable loop of the term
      if (p.term == o.term && p.impl == "portable")
        diff = std::max({max_rel_diff(o.out1, p.out1), max_rel_diff(o.out2, p.out2),
                         max_rel_diff(o.out3, p.out3)});
    std::printf("%s{\"term\": \"%s\", \"impl\": \"%s\", \"median_ms\": %.4f, \"min_ms\": %.4f, "
                "\"p90_ms\": %.4f, \"median_thread_cpu_ms\": %.4f, \"min_thread_cpu_ms\": %.4f, "
                "\"max_rel_diff_vs_portable\": %.3g}",
                q ? ", " : "", o.term.c_str(), o.impl.c_str(), 1e3 * t[t.size() / 2], 1e3 * t[0],
                1e3 * t[t.size() * 9 / 10], 1e3 * c[c.size() / 2], 1e3 * c[0], diff);
  }
  std::printf("]}\n");
  return 0;
}
