// Direct 'same' 2-D convolution, NHWC input, HWIO kernel, float32, AVX-512, on XLA's
// intra-op thread pool (the caller's thread alone where the pool has one thread).
//
// Used by dtrack.conv for convolutions with at most 16 input and output maps, which XLA:CPU
// hands to Eigen's generic kernel at a third to a half of this kernel's rate (see
// dtrack/native.py and docs/performance.md). Output row by row in blocks of XB pixels, each
// pixel's output maps in registers (one 16-lane vector), every tap and input map broadcast and
// multiplied into all of them. For at most 8 output maps, lanes 2*co + p hold input map
// 2c + p, so that the 16 lanes stay busy; the two halves are summed at the end. The forward
// and weight-gradient kernels read their input as two arrays concatenated along the maps (a
// cell's [x, h]), copied into the padded rows that the kernels read anyway.
#include <immintrin.h>

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstring>
#include <memory>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// Runs fn(0) .. fn(n - 1), spread over `pool`'s threads when the work is worth it. The caller
// takes chunks too, and only waits for chunks other threads are running: XLA may run a
// scheduled task late, in the caller's thread, or never in parallel, so none is waited for
// before it starts. A helper that starts after every chunk is taken touches only `state`.
// Each chunk writes its own outputs, so the results do not depend on the thread count.
template <typename F>
void ParallelFor(ffi::ThreadPool& pool, int64_t n, double flops, const F& fn) {
  constexpr double kMinFlopsPerThread = 4e6;  // below this, scheduling costs more than it saves
  const int64_t threads = std::min<int64_t>(
      {pool.num_threads(), n, static_cast<int64_t>(flops / kMinFlopsPerThread)});
  if (threads <= 1) {
    for (int64_t i = 0; i < n; ++i) fn(i);
    return;
  }
  struct State {
    std::atomic<int64_t> next{0}, done{0};
  };
  auto state = std::make_shared<State>();
  const F* f = &fn;
  auto work = [state, n, f]() {
    for (int64_t i; (i = state->next.fetch_add(1)) < n;) {
      (*f)(i);
      state->done.fetch_add(1, std::memory_order_release);
    }
  };
  for (int64_t t = 1; t < threads; ++t) pool.Schedule([work] { work(); });
  work();
  while (state->done.load(std::memory_order_acquire) < n) std::this_thread::yield();
}

// A convolution's input: two arrays of the same (N, H, W), with ca and cb maps, read as their
// concatenation along the maps, so that the caller need not write it out (cb may be 0).
struct Input {
  const float* a;
  int64_t ca;
  const float* b;
  int64_t cb;
  int64_t maps() const { return ca + cb; }
};

// Rows r0 .. r1 - 1 of image n of x, (H, W, C) zero-padded by p on every side, with Cp >= C
// maps (extra maps zero): rows r0 .. r1 - 1 of the (H + 2p, W + 2p, Cp) padded image, into xp.
void PadRows(const Input& x, int64_t n, int64_t H, int64_t W, int64_t Cp, int64_t p,
             int64_t r0, int64_t r1, std::vector<float>& xp) {
  const int64_t Wp = W + 2 * p;
  const float* xa = x.a + n * H * W * x.ca;
  const float* xb = x.b + n * H * W * x.cb;
  xp.assign((r1 - r0) * Wp * Cp, 0.f);
  for (int64_t r = std::max(r0, p); r < std::min(r1, H + p); ++r)
    for (int64_t j = 0; j < W; ++j) {
      float* o = &xp[((r - r0) * Wp + j + p) * Cp];
      const int64_t q = (r - p) * W + j;
      std::memcpy(o, xa + q * x.ca, x.ca * sizeof(float));
      if (x.cb) std::memcpy(o + x.ca, xb + q * x.cb, x.cb * sizeof(float));
    }
}

// The forward kernels' split: chunks of kRows output rows of one image, each padding (into a
// per-thread buffer) the input rows it reads; `rows(n, i0, i1, padded rows i0 .. i1 + 2p - 1)`.
template <typename Rows>
void ForEachRowChunk(ffi::ThreadPool& pool, const Input& x, int64_t N, int64_t H, int64_t W,
                     int64_t Cp, int64_t p, double flops, const Rows& rows) {
  constexpr int64_t kRows = 8;
  const int64_t blocks = (H + kRows - 1) / kRows;
  ParallelFor(pool, N * blocks, flops, [&](int64_t c) {
    const int64_t n = c / blocks, i0 = c % blocks * kRows, i1 = std::min(H, i0 + kRows);
    thread_local std::vector<float> xp;
    PadRows(x, n, H, W, Cp, p, i0, i1 + 2 * p, xp);
    rows(n, i0, i1, xp.data());
  });
}

// The weight gradients' split: `units` (taps, or rows of taps) in one contiguous range per
// thread, each thread padding every image itself (so that the image it sweeps stays in its
// cache) and calling `sweep(n, padded image n, u0, u1)` for the images in order, so that each
// unit's sum runs over the images in the same order whatever the thread count.
template <typename Sweep>
void ForEachImageOverUnits(ffi::ThreadPool& pool, const Input& x, int64_t N, int64_t H,
                           int64_t W, int64_t Cp, int64_t p, int64_t units,
                           double flops, const Sweep& sweep) {
  const int64_t ranges = std::min<int64_t>(units, std::max<int64_t>(1, pool.num_threads()));
  ParallelFor(pool, ranges, flops, [&](int64_t r) {
    thread_local std::vector<float> xp;
    for (int64_t n = 0; n < N; ++n) {
      PadRows(x, n, H, W, Cp, p, 0, H + 2 * p, xp);
      sweep(n, xp.data(), r * units / ranges, (r + 1) * units / ranges);
    }
  });
}

// Up to 16 output maps: weights padded to 16 per (tap, input map). kC is the number of input
// maps where it is compiled in (ConvolveMaps), else 0 and Cin is. `offsets[t]` is tap t's
// offset in the padded image. (The loops are written so that GCC keeps `acc` in registers:
// with the taps as two nested loops it spilled the accumulators on every iteration.)
template <int XB, int kC>
inline void Block16(const float* __restrict xp, int64_t Cin, const float* __restrict w,
                    const int64_t* __restrict offsets, int64_t taps, float* __restrict out,
                    int64_t Co, __mmask16 mask) {
  const int64_t Ci = kC ? kC : Cin;
  __m512 acc[XB];
#pragma GCC unroll 16
  for (int j = 0; j < XB; ++j) acc[j] = _mm512_setzero_ps();
  for (int64_t t = 0; t < taps; ++t) {
    const float* __restrict xb = xp + offsets[t];
    const float* __restrict wt = w + t * Ci * 16;
    for (int64_t ci = 0; ci < Ci; ++ci) {
      const __m512 wv = _mm512_loadu_ps(wt + ci * 16);
#pragma GCC unroll 16
      for (int j = 0; j < XB; ++j)
        acc[j] = _mm512_fmadd_ps(_mm512_set1_ps(xb[j * Ci + ci]), wv, acc[j]);
    }
  }
#pragma GCC unroll 16
  for (int j = 0; j < XB; ++j) _mm512_mask_storeu_ps(out + j * Co, mask, acc[j]);
}

// Up to 8 output maps: lanes 2*co + p accumulate input map 2c + p (Ci even here).
template <int XB, int kC>
inline void Block8(const float* __restrict xp, int64_t Cin, const float* __restrict w,
                   const int64_t* __restrict offsets, int64_t taps, float* __restrict out,
                   int64_t Co) {
  const int64_t Ci = kC ? kC : Cin, pairs = Ci / 2;
  __m512 acc[XB];
#pragma GCC unroll 16
  for (int j = 0; j < XB; ++j) acc[j] = _mm512_setzero_ps();
  for (int64_t t = 0; t < taps; ++t) {
    const float* __restrict xb = xp + offsets[t];
    const float* __restrict wt = w + t * pairs * 16;
    for (int64_t c = 0; c < pairs; ++c) {
      const __m512 wv = _mm512_loadu_ps(wt + c * 16);
#pragma GCC unroll 16
      for (int j = 0; j < XB; ++j) {
        double two;  // input maps 2c and 2c + 1 of pixel j, broadcast as a pair
        std::memcpy(&two, xb + j * Ci + 2 * c, sizeof(double));
        acc[j] = _mm512_fmadd_ps(_mm512_castpd_ps(_mm512_set1_pd(two)), wv, acc[j]);
      }
    }
  }
  const __m512i even = _mm512_set_epi32(0, 0, 0, 0, 0, 0, 0, 0, 14, 12, 10, 8, 6, 4, 2, 0);
  const __m512i odd = _mm512_set_epi32(0, 0, 0, 0, 0, 0, 0, 0, 15, 13, 11, 9, 7, 5, 3, 1);
  const __mmask16 mask = static_cast<__mmask16>((1u << Co) - 1);
#pragma GCC unroll 16
  for (int j = 0; j < XB; ++j) {
    const __m512 sum = _mm512_add_ps(_mm512_permutexvar_ps(even, acc[j]),
                                     _mm512_permutexvar_ps(odd, acc[j]));
    _mm512_mask_storeu_ps(out + j * Co, mask, sum);
  }
}

// The last r <= R pixels of a row as one block of r: taken one pixel at a time, each multiply
// would wait on the one before it (a 45-pixel row leaves 3 after blocks of 14, 9 after blocks
// of 12). Each pixel's sums run in the same order whatever the block.
template <bool kPairs, int kC, int R>
inline void Tail(int64_t r, const float* xp, int64_t Cp, const float* w, const int64_t* offsets,
                 int64_t taps, float* out, int64_t Co, __mmask16 mask) {
  if constexpr (R > 0) {
    if (r != R) return Tail<kPairs, kC, R - 1>(r, xp, Cp, w, offsets, taps, out, Co, mask);
    if constexpr (kPairs)
      Block8<R, kC>(xp, Cp, w, offsets, taps, out, Co);
    else
      Block16<R, kC>(xp, Cp, w, offsets, taps, out, Co, mask);
  }
}

template <bool kPairs, int kC>
void Convolve(ffi::ThreadPool& pool, const Input& x, const float* w, float* y, int64_t N,
              int64_t H, int64_t W, int64_t Co, int64_t k, int64_t d) {
  const int64_t Ci = x.maps();
  constexpr int XB = kPairs ? 12 : 14;
  const int64_t Cp = kPairs ? (Ci + 1) / 2 * 2 : Ci;  // input maps as stored, padded
  // Weights rearranged once per call: (tap, ci, 16) or (tap, ci / 2, 2 * co + ci % 2).
  std::vector<float> wr(k * k * Cp * (kPairs ? 8 : 16), 0.f);
  for (int64_t t = 0; t < k * k; ++t)
    for (int64_t ci = 0; ci < Ci; ++ci)
      for (int64_t co = 0; co < Co; ++co) {
        const float v = w[(t * Ci + ci) * Co + co];
        if (kPairs)
          wr[(t * (Cp / 2) + ci / 2) * 16 + 2 * co + ci % 2] = v;
        else
          wr[(t * Cp + ci) * 16 + co] = v;
      }
  const __mmask16 mask = static_cast<__mmask16>((1u << Co) - 1);
  const int64_t p = d * (k / 2), Wp = W + 2 * p;
  std::vector<int64_t> offsets(k * k);
  for (int64_t a = 0; a < k; ++a)
    for (int64_t b = 0; b < k; ++b) offsets[a * k + b] = (a * d * Wp + b * d) * Cp;
  ForEachRowChunk(pool, x, N, H, W, Cp, p, 2.0 * N * H * W * Ci * Co * k * k,
                  [&](int64_t n, int64_t i0, int64_t i1, const float* xp) {
    for (int64_t i = i0; i < i1; ++i) {
      float* yr = y + (n * H + i) * W * Co;
      const float* xr = xp + (i - i0) * Wp * Cp;
      int64_t j = 0;
      for (; j + XB <= W; j += XB) {
        if (kPairs)
          Block8<XB, kC>(xr + j * Cp, Cp, wr.data(), offsets.data(), k * k, yr + j * Co, Co);
        else
          Block16<XB, kC>(xr + j * Cp, Cp, wr.data(), offsets.data(), k * k, yr + j * Co, Co, mask);
      }
      if (j < W)
        Tail<kPairs, kC, XB - 1>(W - j, xr + j * Cp, Cp, wr.data(), offsets.data(), k * k,
                                 yr + j * Co, Co, mask);
    }
  });
}

// Convolve with the input map counts of the tracker cells compiled in, so that the pixels of a
// block sit at constant offsets from one pointer (with the count a variable, GCC runs out of
// registers for their addresses, and the forward is slower).
template <bool kPairs>
void ConvolveMaps(ffi::ThreadPool& pool, const Input& x, const float* w, float* y, int64_t N,
                  int64_t H, int64_t W, int64_t Co, int64_t k, int64_t d) {
  switch (kPairs ? (x.maps() + 1) / 2 * 2 : x.maps()) {  // the maps as Convolve stores them
    case 8: return Convolve<kPairs, 8>(pool, x, w, y, N, H, W, Co, k, d);
    case 10: return Convolve<kPairs, 10>(pool, x, w, y, N, H, W, Co, k, d);
    case 16: return Convolve<kPairs, 16>(pool, x, w, y, N, H, W, Co, k, d);
    case 18: return Convolve<kPairs, 18>(pool, x, w, y, N, H, W, Co, k, d);
    default: return Convolve<kPairs, 0>(pool, x, w, y, N, H, W, Co, k, d);
  }
}

// Whether xa and xb share their leading dims (..., H, W); then N is their product before H.
bool SameLeading(ffi::Span<const int64_t> xa, ffi::Span<const int64_t> xb, int64_t& N) {
  if (xa.size() < 3 || xb.size() != xa.size()) return false;
  N = 1;
  for (size_t i = 0; i + 1 < xa.size(); ++i) {
    if (xa[i] != xb[i]) return false;
    if (i + 3 < xa.size()) N *= xa[i];
  }
  return true;
}

// y = conv([xa, xb], w): the input is the concatenation of xa and xb along the maps.
ffi::Error ConvSame(ffi::Buffer<ffi::F32> xa, ffi::Buffer<ffi::F32> xb, ffi::Buffer<ffi::F32> w,
                    ffi::ResultBuffer<ffi::F32> y, int64_t dilation, ffi::ThreadPool pool) {
  const auto ad = xa.dimensions();
  const auto wd = w.dimensions();
  int64_t N = 1;
  const size_t r = ad.size();
  if (!SameLeading(ad, xb.dimensions(), N) || wd.size() != 4 || wd[0] != wd[1] ||
      wd[0] % 2 == 0 || wd[2] != ad[r - 1] + xb.dimensions()[r - 1] || wd[3] < 1 ||
      wd[3] > 16 || wd[2] > 64 || dilation < 1)
    return ffi::Error::InvalidArgument(
        "dtrack conv: xa (..., H, W, C_a), xb (..., H, W, C_b) and w (k, k, C_a + C_b, C_out), "
        "k odd, C_a + C_b at most 64 and C_out at most 16, dilation >= 1");
  const Input x{xa.typed_data(), ad[r - 1], xb.typed_data(), xb.dimensions()[r - 1]};
  const int64_t H = ad[r - 3], W = ad[r - 2], Co = wd[3];
  if (Co <= 8)
    ConvolveMaps<true>(pool, x, w.typed_data(), y->typed_data(), N, H, W, Co, wd[0], dilation);
  else
    ConvolveMaps<false>(pool, x, w.typed_data(), y->typed_data(), N, H, W, Co, wd[0], dilation);
  return ffi::Error::Success();
}

// ---- weight gradient: dw[a, b, ci, co] = sum_{n,y,x} xpad[n, y + a d, x + b d, ci] g[n, y, x, co]
// For one tap and a block of CB input maps, one sweep over the pixels keeps CB x NV vectors
// of 16 output maps in registers: per pixel NV loads of g and CB broadcasts of x.
template <int NV, int CB>
inline void WGradRow(const float* __restrict xj, int64_t Ci, const float* __restrict gr,
                     int64_t W, int64_t Co, __mmask16 last, __m512* __restrict accp) {
  __m512 acc[CB][NV];
#pragma GCC unroll 64
  for (int c = 0; c < CB; ++c)
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) acc[c][v] = accp[c * NV + v];
  for (int64_t j = 0; j < W; ++j) {
    __m512 gv[NV];
#pragma GCC unroll 4
    for (int v = 0; v < NV - 1; ++v) gv[v] = _mm512_loadu_ps(gr + j * Co + v * 16);
    gv[NV - 1] = _mm512_maskz_loadu_ps(last, gr + j * Co + (NV - 1) * 16);
#pragma GCC unroll 64
    for (int c = 0; c < CB; ++c) {
      const __m512 xv = _mm512_set1_ps(xj[j * Ci + c]);
#pragma GCC unroll 4
      for (int v = 0; v < NV; ++v) acc[c][v] = _mm512_fmadd_ps(xv, gv[v], acc[c][v]);
    }
  }
#pragma GCC unroll 64
  for (int c = 0; c < CB; ++c)
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) accp[c * NV + v] = acc[c][v];
}

template <int NV, int CB>
void WGradBlock(const float* xp, int64_t Wp, int64_t Ci, int64_t ci0, const float* g,
                int64_t H, int64_t W, int64_t Co, int64_t off, __mmask16 last, float* dwt) {
  alignas(64) __m512 acc[CB * NV];
  for (int c = 0; c < CB * NV; ++c) acc[c] = _mm512_setzero_ps();
  for (int64_t i = 0; i < H; ++i)
    WGradRow<NV, CB>(xp + i * Wp * Ci + off + ci0, Ci, g + i * W * Co, W, Co, last, acc);
  for (int c = 0; c < CB; ++c) {
    float* o = dwt + (ci0 + c) * Co;
    for (int v = 0; v < NV - 1; ++v)
      _mm512_storeu_ps(o + v * 16, _mm512_add_ps(_mm512_loadu_ps(o + v * 16), acc[c * NV + v]));
    _mm512_mask_storeu_ps(o + (NV - 1) * 16, last,
                          _mm512_add_ps(_mm512_maskz_loadu_ps(last, o + (NV - 1) * 16),
                                        acc[c * NV + NV - 1]));
  }
}

// Zero `dw`, then for every image (in order) and tap call `sweep(image padded to Cp maps,
// g of the image, offset of the tap in the padded image, dw of the tap)`, the taps split over
// the threads (ForEachImageOverUnits).
template <typename Sweep>
void ForEachImageAndTap(ffi::ThreadPool& pool, const Input& x, const float* g, float* dw,
                        int64_t N, int64_t H, int64_t W, int64_t Cp, int64_t Co, int64_t k,
                        int64_t d, const Sweep& sweep) {
  const int64_t Ci = x.maps();
  const int64_t p = d * (k / 2), Wp = W + 2 * p, taps = k * k;
  std::fill(dw, dw + taps * Ci * Co, 0.f);
  ForEachImageOverUnits(pool, x, N, H, W, Cp, p, taps, 2.0 * N * H * W * Ci * Co * taps,
                        [&](int64_t n, const float* xp, int64_t t0, int64_t t1) {
    for (int64_t t = t0; t < t1; ++t)
      sweep(xp, g + n * H * W * Co, (t / k * d * Wp + t % k * d) * Cp, dw + t * Ci * Co);
  });
}

template <int NV, int CB>
void WGrad(ffi::ThreadPool& pool, const Input& x, const float* g, float* dw, int64_t N,
           int64_t H, int64_t W, int64_t Co, int64_t k, int64_t d) {
  const int64_t Ci = x.maps();
  const __mmask16 last = static_cast<__mmask16>((1u << (Co - (NV - 1) * 16)) - 1);
  const int64_t Wp = W + 2 * d * (k / 2);
  ForEachImageAndTap(pool, x, g, dw, N, H, W, Ci, Co, k, d,
                     [&](const float* xp, const float* gn, int64_t off, float* dwt) {
    int64_t ci0 = 0;
    for (; Ci - ci0 >= CB; ci0 += CB)
      WGradBlock<NV, CB>(xp, Wp, Ci, ci0, gn, H, W, Co, off, last, dwt);
    for (; Ci - ci0 >= 8; ci0 += 8)
      WGradBlock<NV, 8>(xp, Wp, Ci, ci0, gn, H, W, Co, off, last, dwt);
    for (; Ci - ci0 >= 2; ci0 += 2)
      WGradBlock<NV, 2>(xp, Wp, Ci, ci0, gn, H, W, Co, off, last, dwt);
    for (; ci0 < Ci; ++ci0)
      WGradBlock<NV, 1>(xp, Wp, Ci, ci0, gn, H, W, Co, off, last, dwt);
  });
}

// For at most 8 output maps: lanes 2*co + p of pair c accumulate x[2c + p] g[co], so that the
// 16 lanes stay busy (g's 8 maps duplicated into lane pairs, x's two maps broadcast as a pair).
template <int CP>
inline void WGradRow8(const float* __restrict xj, int64_t Cp, const float* __restrict gr,
                      int64_t W, int64_t Co, __mmask16 gmask, __m512* __restrict accp) {
  const __m512i dup = _mm512_set_epi32(7, 7, 6, 6, 5, 5, 4, 4, 3, 3, 2, 2, 1, 1, 0, 0);
  __m512 acc[CP];
#pragma GCC unroll 16
  for (int c = 0; c < CP; ++c) acc[c] = accp[c];
  for (int64_t j = 0; j < W; ++j) {
    const __m512 gv = _mm512_permutexvar_ps(dup, _mm512_maskz_loadu_ps(gmask, gr + j * Co));
#pragma GCC unroll 16
    for (int c = 0; c < CP; ++c) {
      double two;
      std::memcpy(&two, xj + j * Cp + 2 * c, sizeof(double));
      acc[c] = _mm512_fmadd_ps(_mm512_castpd_ps(_mm512_set1_pd(two)), gv, acc[c]);
    }
  }
#pragma GCC unroll 16
  for (int c = 0; c < CP; ++c) accp[c] = acc[c];
}

template <int CP>
void WGradBlock8(const float* xp, int64_t Wp, int64_t Cp, int64_t Ci, int64_t c0,
                 const float* g, int64_t H, int64_t W, int64_t Co, int64_t off, float* dwt) {
  const __mmask16 gmask = static_cast<__mmask16>((1u << Co) - 1);
  alignas(64) __m512 acc[CP];
  for (int c = 0; c < CP; ++c) acc[c] = _mm512_setzero_ps();
  for (int64_t i = 0; i < H; ++i)
    WGradRow8<CP>(xp + i * Wp * Cp + off + 2 * c0, Cp, g + i * W * Co, W, Co, gmask, acc);
  alignas(64) float lanes[16];
  for (int c = 0; c < CP; ++c) {
    _mm512_store_ps(lanes, acc[c]);
    for (int q = 0; q < 2; ++q) {
      const int64_t ci = 2 * (c0 + c) + q;
      if (ci >= Ci) continue;  // the zero map that pads an odd count
      for (int64_t co = 0; co < Co; ++co) dwt[ci * Co + co] += lanes[2 * co + q];
    }
  }
}

void WGrad8(ffi::ThreadPool& pool, const Input& x, const float* g, float* dw, int64_t N,
            int64_t H, int64_t W, int64_t Co, int64_t k, int64_t d) {
  const int64_t Ci = x.maps();
  const int64_t Wp = W + 2 * d * (k / 2), Cp = (Ci + 1) / 2 * 2, pairs = Cp / 2;
  ForEachImageAndTap(pool, x, g, dw, N, H, W, Cp, Co, k, d,
                     [&](const float* xd, const float* gn, int64_t off, float* dwt) {
    int64_t c0 = 0;
    for (; pairs - c0 >= 8; c0 += 8)
      WGradBlock8<8>(xd, Wp, Cp, Ci, c0, gn, H, W, Co, off, dwt);
    switch (pairs - c0) {  // the last 1-7 pairs in one sweep
      case 7: WGradBlock8<7>(xd, Wp, Cp, Ci, c0, gn, H, W, Co, off, dwt); break;
      case 6: WGradBlock8<6>(xd, Wp, Cp, Ci, c0, gn, H, W, Co, off, dwt); break;
      case 5: WGradBlock8<5>(xd, Wp, Cp, Ci, c0, gn, H, W, Co, off, dwt); break;
      case 4: WGradBlock8<4>(xd, Wp, Cp, Ci, c0, gn, H, W, Co, off, dwt); break;
      case 3: WGradBlock8<3>(xd, Wp, Cp, Ci, c0, gn, H, W, Co, off, dwt); break;
      case 2: WGradBlock8<2>(xd, Wp, Cp, Ci, c0, gn, H, W, Co, off, dwt); break;
      case 1: WGradBlock8<1>(xd, Wp, Cp, Ci, c0, gn, H, W, Co, off, dwt); break;
      default: break;
    }
  });
}

// dw of conv([xa, xb], w) for the output cotangent g.
ffi::Error WeightGradient(ffi::Buffer<ffi::F32> xa, ffi::Buffer<ffi::F32> xb,
                          ffi::Buffer<ffi::F32> g, ffi::ResultBuffer<ffi::F32> dw, int64_t k,
                          int64_t dilation, ffi::ThreadPool pool) {
  const auto ad = xa.dimensions();
  const auto gd = g.dimensions();
  const size_t r = ad.size();
  int64_t N = 1, Ng = 1;
  const bool ok = SameLeading(ad, xb.dimensions(), N) && SameLeading(ad, gd, Ng) && k >= 1 &&
                  k % 2 == 1 && dilation >= 1 && gd[r - 1] >= 1 && gd[r - 1] <= 32;
  if (!ok)
    return ffi::Error::InvalidArgument(
        "dtrack weight gradient: xa (..., H, W, C_a), xb (..., H, W, C_b) and g (..., H, W, "
        "C_out) with the same leading dims, C_out at most 32, k odd, dilation >= 1");
  const Input x{xa.typed_data(), ad[r - 1], xb.typed_data(), xb.dimensions()[r - 1]};
  const int64_t H = ad[r - 3], W = ad[r - 2], Co = gd[r - 1];
  if (Co <= 8)
    WGrad8(pool, x, g.typed_data(), dw->typed_data(), N, H, W, Co, k, dilation);
  else if (Co <= 16)
    WGrad<1, 16>(pool, x, g.typed_data(), dw->typed_data(), N, H, W, Co, k, dilation);
  else
    WGrad<2, 12>(pool, x, g.typed_data(), dw->typed_data(), N, H, W, Co, k, dilation);
  return ffi::Error::Success();
}

// ---- one output map (the occupancy decoder): y[n, i, j] = sum_{a,b,c} xpad[n, i + a d,
// j + b d, c] w[a, b, c], for C dividing 16. A padded row of x is W * C consecutive floats, and
// flat index q of the output row reads flat index q + b d C of padded row i + a d with weight
// w[a, b, q % C]: so the row is swept in 16-lane vectors, one tiled weight vector per tap,
// and each run of C lanes is summed into one output pixel at the end (a butterfly of lane
// permutations, then the first lane of each run stored).
constexpr int kOneMapVectors = 8;  // accumulators per sweep

// Every lane of each run of C lanes (C a power of two) replaced by the run's sum.
inline __m512 RunSums(__m512 v, int64_t C) {
  const __m512i lane = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
  for (int s = 1; s < C; s *= 2)
    v = _mm512_add_ps(v, _mm512_permutexvar_ps(_mm512_xor_si512(lane, _mm512_set1_epi32(s)), v));
  return v;
}

template <int NV>
inline void OneMapBlock(const float* __restrict xr, const float* __restrict wt,
                        const int64_t* __restrict offsets, int64_t taps, int64_t left,
                        int64_t C, __mmask16 heads, float* __restrict out) {
  __m512 acc[NV];
#pragma GCC unroll 8
  for (int v = 0; v < NV; ++v) acc[v] = _mm512_setzero_ps();
  const __mmask16 tail = static_cast<__mmask16>((1u << (left - 16 * (NV - 1))) - 1);
  for (int64_t t = 0; t < taps; ++t) {
    const __m512 wv = _mm512_loadu_ps(wt + t * 16);
    const float* __restrict xb = xr + offsets[t];
#pragma GCC unroll 8
    for (int v = 0; v < NV - 1; ++v)
      acc[v] = _mm512_fmadd_ps(_mm512_loadu_ps(xb + 16 * v), wv, acc[v]);
    acc[NV - 1] = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(tail, xb + 16 * (NV - 1)), wv,
                                  acc[NV - 1]);
  }
  // (compressed in a register, then stored: a compressing store to memory is slow on Zen 4)
  const int64_t per = 16 / C;  // output pixels per vector
  const __mmask16 first = static_cast<__mmask16>((1u << per) - 1);
#pragma GCC unroll 8
  for (int v = 0; v < NV - 1; ++v)
    _mm512_mask_storeu_ps(out + v * per, first,
                          _mm512_maskz_compress_ps(heads, RunSums(acc[v], C)));
  const int64_t last = (left - 16 * (NV - 1)) / C;
  _mm512_mask_storeu_ps(out + (NV - 1) * per, static_cast<__mmask16>((1u << last) - 1),
                        _mm512_maskz_compress_ps(heads, RunSums(acc[NV - 1], C)));
}

// The last `left` < 16 kOneMapVectors floats of a row, r <= R vectors, as one block (as Tail).
template <int R>
inline void OneMapTail(int64_t r, const float* xr, const float* wt, const int64_t* offsets,
                       int64_t taps, int64_t left, int64_t C, __mmask16 heads, float* out) {
  if constexpr (R > 0) {
    if (r != R) return OneMapTail<R - 1>(r, xr, wt, offsets, taps, left, C, heads, out);
    OneMapBlock<R>(xr, wt, offsets, taps, left, C, heads, out);
  }
}

void OneMap(ffi::ThreadPool& pool, const float* x, const float* w, float* y, int64_t N,
            int64_t H, int64_t W, int64_t C, int64_t k, int64_t d) {
  const int64_t p = d * (k / 2), Wp = W + 2 * p, taps = k * k, row = Wp * C, len = W * C;
  std::vector<float> wt(taps * 16);  // tap t's weights tiled over the 16 lanes
  for (int64_t t = 0; t < taps; ++t)
    for (int l = 0; l < 16; ++l) wt[t * 16 + l] = w[t * C + l % C];
  std::vector<int64_t> offsets(taps);
  for (int64_t t = 0; t < taps; ++t) offsets[t] = (t / k) * d * row + (t % k) * d * C;
  __mmask16 heads = 0;  // the first lane of every run of C
  for (int l = 0; l < 16; l += C) heads |= static_cast<__mmask16>(1u << l);
  ForEachRowChunk(pool, Input{x, C, nullptr, 0}, N, H, W, C, p, 2.0 * N * H * W * C * taps,
                  [&](int64_t n, int64_t i0, int64_t i1, const float* xp) {
    for (int64_t i = i0; i < i1; ++i) {
      const float* xr = xp + (i - i0) * row;
      float* yr = y + (n * H + i) * W;
      int64_t q = 0;
      for (; len - q >= 16 * kOneMapVectors; q += 16 * kOneMapVectors)
        OneMapBlock<kOneMapVectors>(xr + q, wt.data(), offsets.data(), taps,
                                    16 * kOneMapVectors, C, heads, yr + q / C);
      if (q < len)
        OneMapTail<kOneMapVectors>((len - q + 15) / 16, xr + q, wt.data(), offsets.data(),
                                   taps, len - q, C, heads, yr + q / C);
    }
  });
}

// dw[a, b, c] = sum_{n,i,j} xpad[n, i + a d, j + b d, c] g[n, i, j]: per image and row of taps,
// one sweep of each row with g expanded to C lanes per pixel, the K taps of the row in K
// accumulators (lane l holds map l % C), folded at the end.
template <int K>
void OneMapGradientRows(const float* __restrict xp, const float* __restrict ge, int64_t row,
                        int64_t len, int64_t H, int64_t shift, int64_t drow, float* lanes) {
  __m512 acc[K];
#pragma GCC unroll 16
  for (int b = 0; b < K; ++b) acc[b] = _mm512_setzero_ps();
  for (int64_t i = 0; i < H; ++i) {
    const float* __restrict xr = xp + i * row + drow;
    const float* __restrict gr = ge + i * len;
    int64_t q = 0;
    for (; q + 16 <= len; q += 16) {
      const __m512 gv = _mm512_loadu_ps(gr + q);
#pragma GCC unroll 16
      for (int b = 0; b < K; ++b)
        acc[b] = _mm512_fmadd_ps(_mm512_loadu_ps(xr + q + b * shift), gv, acc[b]);
    }
    if (q < len) {
      const __mmask16 m = static_cast<__mmask16>((1u << (len - q)) - 1);
      const __m512 gv = _mm512_maskz_loadu_ps(m, gr + q);
#pragma GCC unroll 16
      for (int b = 0; b < K; ++b)
        acc[b] = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(m, xr + q + b * shift), gv, acc[b]);
    }
  }
#pragma GCC unroll 16
  for (int b = 0; b < K; ++b) _mm512_storeu_ps(lanes + 16 * b, acc[b]);
}

using OneMapRows = void (*)(const float*, const float*, int64_t, int64_t, int64_t, int64_t,
                           int64_t, float*);
constexpr OneMapRows kOneMapRows[] = {OneMapGradientRows<1>, OneMapGradientRows<3>,
                                      OneMapGradientRows<5>, OneMapGradientRows<7>,
                                      OneMapGradientRows<9>, OneMapGradientRows<11>};  // by k / 2

void OneMapWeightGradient(ffi::ThreadPool& pool, const float* x, const float* g, float* dw,
                          int64_t N, int64_t H, int64_t W, int64_t C, int64_t k, int64_t d) {
  const int64_t p = d * (k / 2), Wp = W + 2 * p, row = Wp * C, len = W * C;
  const OneMapRows sweep_rows = kOneMapRows[k / 2];  // k odd and at most 11 (OneMapGradient)
  std::fill(dw, dw + k * k * C, 0.f);
  ForEachImageOverUnits(pool, Input{x, C, nullptr, 0}, N, H, W, C, p, k,
                        2.0 * N * H * W * C * k * k,
                        [&](int64_t n, const float* xp, int64_t a0, int64_t a1) {
    thread_local std::vector<float> ge, lanes;
    ge.resize(H * len);
    lanes.resize(16 * k);
    const float* gn = g + n * H * W;
    for (int64_t q = 0; q < H * W; ++q)
      std::fill(ge.begin() + q * C, ge.begin() + (q + 1) * C, gn[q]);
    for (int64_t a = a0; a < a1; ++a) {
      sweep_rows(xp, ge.data(), row, len, H, d * C, a * d * row, lanes.data());
      for (int64_t b = 0; b < k; ++b)
        for (int l = 0; l < 16; ++l) dw[(a * k + b) * C + l % C] += lanes[16 * b + l];
    }
  });
}

ffi::Error ConvOneMap(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> w,
                      ffi::ResultBuffer<ffi::F32> y, int64_t dilation, ffi::ThreadPool pool) {
  const auto xd = x.dimensions();
  const auto wd = w.dimensions();
  const size_t r = xd.size();
  if (r < 3 || wd.size() != 3 || wd[0] != wd[1] || wd[0] % 2 == 0 || wd[2] != xd[r - 1] ||
      16 % wd[2] != 0 || dilation < 1)
    return ffi::Error::InvalidArgument(
        "dtrack one-map conv: x (..., H, W, C) and w (k, k, C), k odd, C dividing 16, "
        "dilation >= 1");
  int64_t N = 1;
  for (size_t i = 0; i + 3 < r; ++i) N *= xd[i];
  OneMap(pool, x.typed_data(), w.typed_data(), y->typed_data(), N, xd[r - 3], xd[r - 2],
         wd[2], wd[0], dilation);
  return ffi::Error::Success();
}

ffi::Error OneMapGradient(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> g,
                          ffi::ResultBuffer<ffi::F32> dw, int64_t k, int64_t dilation,
                          ffi::ThreadPool pool) {
  const auto xd = x.dimensions();
  const auto gd = g.dimensions();
  const size_t r = xd.size();
  bool ok = r >= 3 && gd.size() == r - 1 && k >= 1 && k % 2 == 1 && k <= 11 && dilation >= 1 &&
            16 % xd[r - 1] == 0;
  for (size_t i = 0; ok && i + 1 < r; ++i) ok = xd[i] == gd[i];
  if (!ok)
    return ffi::Error::InvalidArgument(
        "dtrack one-map weight gradient: x (..., H, W, C) and g (..., H, W), C dividing 16, "
        "k odd and at most 11, dilation >= 1");
  int64_t N = 1;
  for (size_t i = 0; i + 3 < r; ++i) N *= xd[i];
  OneMapWeightGradient(pool, x.typed_data(), g.typed_data(), dw->typed_data(), N, xd[r - 3],
                       xd[r - 2], xd[r - 1], k, dilation);
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(DtrackConvSame, ConvSame,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("dilation")
                                  .Ctx<ffi::ThreadPool>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(DtrackConvWeightGradient, WeightGradient,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("k")
                                  .Attr<int64_t>("dilation")
                                  .Ctx<ffi::ThreadPool>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(DtrackConvOneMap, ConvOneMap,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("dilation")
                                  .Ctx<ffi::ThreadPool>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(DtrackConvOneMapGradient, OneMapGradient,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("k")
                                  .Attr<int64_t>("dilation")
                                  .Ctx<ffi::ThreadPool>());
