// Direct 'same' 2-D convolution, NHWC input, HWIO kernel, float32, AVX-512, on XLA's
// intra-op thread pool (the caller's thread alone where the pool has one thread).
//
// Used by dtrack.conv for convolutions with at most 16 input and output maps, which XLA:CPU
// hands to Eigen's generic kernel at a third to a half of this kernel's rate (see
// dtrack/native.py and docs/performance.md), and with the fused cell for up to 32 maps out and
// 32 in. Output row by row in blocks of XB pixels, each pixel's output maps in registers (one
// or two 16-lane vectors), every tap and input map broadcast and multiplied into all of them.
// For at most 8 output maps, lanes 2*co + p hold input map 2c + p, so that the 16 lanes stay
// busy; the two halves are summed at the end. The forward and weight-gradient kernels read
// their input as two arrays concatenated along the maps (a cell's [x, h]), copied into the
// padded rows that the kernels read anyway. At the end of the file, the fused GRU cell's
// elementwise stages (dtrack.cell), forward and backward.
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

// Up to 16 NV output maps: weights padded to 16 NV per (tap, input map), each pixel's maps in
// NV vectors, so that one broadcast of an input map feeds NV multiplies. kC is the number of
// input maps where it is compiled in (ConvolveMaps), else 0 and Cin is. `offsets[t]` is tap
// t's offset in the padded image. (The loops are written so that GCC keeps `acc` in registers:
// with the taps as two nested loops it spilled the accumulators on every iteration.)
template <int XB, int kC, int NV>
inline void Block16(const float* __restrict xp, int64_t Cin, const float* __restrict w,
                    const int64_t* __restrict offsets, int64_t taps, float* __restrict out,
                    int64_t Co, __mmask16 mask) {
  const int64_t Ci = kC ? kC : Cin;
  __m512 acc[XB][NV];
#pragma GCC unroll 16
  for (int j = 0; j < XB; ++j)
#pragma GCC unroll 2
    for (int v = 0; v < NV; ++v) acc[j][v] = _mm512_setzero_ps();
  for (int64_t t = 0; t < taps; ++t) {
    const float* __restrict xb = xp + offsets[t];
    const float* __restrict wt = w + t * Ci * 16 * NV;
    for (int64_t ci = 0; ci < Ci; ++ci) {
      __m512 wv[NV];
#pragma GCC unroll 2
      for (int v = 0; v < NV; ++v) wv[v] = _mm512_loadu_ps(wt + (ci * NV + v) * 16);
#pragma GCC unroll 16
      for (int j = 0; j < XB; ++j) {
        const __m512 xv = _mm512_set1_ps(xb[j * Ci + ci]);
#pragma GCC unroll 2
        for (int v = 0; v < NV; ++v) acc[j][v] = _mm512_fmadd_ps(xv, wv[v], acc[j][v]);
      }
    }
  }
#pragma GCC unroll 16
  for (int j = 0; j < XB; ++j) {
#pragma GCC unroll 2
    for (int v = 0; v < NV - 1; ++v) _mm512_storeu_ps(out + j * Co + v * 16, acc[j][v]);
    _mm512_mask_storeu_ps(out + j * Co + (NV - 1) * 16, mask, acc[j][NV - 1]);
  }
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
template <bool kPairs, int kC, int NV, int R>
inline void Tail(int64_t r, const float* xp, int64_t Cp, const float* w, const int64_t* offsets,
                 int64_t taps, float* out, int64_t Co, __mmask16 mask) {
  if constexpr (R > 0) {
    if (r != R) return Tail<kPairs, kC, NV, R - 1>(r, xp, Cp, w, offsets, taps, out, Co, mask);
    if constexpr (kPairs)
      Block8<R, kC>(xp, Cp, w, offsets, taps, out, Co);
    else
      Block16<R, kC, NV>(xp, Cp, w, offsets, taps, out, Co, mask);
  }
}

template <bool kPairs, int kC, int NV>
void Convolve(ffi::ThreadPool& pool, const Input& x, const float* w, float* y, int64_t N,
              int64_t H, int64_t W, int64_t Co, int64_t k, int64_t d) {
  const int64_t Ci = x.maps();
  constexpr int XB = 14 - 2 * kPairs;
  const int64_t Cp = kPairs ? (Ci + 1) / 2 * 2 : Ci;  // input maps as stored, padded
  // Weights rearranged once per call: (tap, ci, 16) or (tap, ci / 2, 2 * co + ci % 2).
  std::vector<float> wr(k * k * Cp * (kPairs ? 8 : 16 * NV), 0.f);
  for (int64_t t = 0; t < k * k; ++t)
    for (int64_t ci = 0; ci < Ci; ++ci)
      for (int64_t co = 0; co < Co; ++co) {
        const float v = w[(t * Ci + ci) * Co + co];
        if (kPairs)
          wr[(t * (Cp / 2) + ci / 2) * 16 + 2 * co + ci % 2] = v;
        else
          wr[(t * Cp + ci) * 16 * NV + co] = v;
      }
  const __mmask16 mask = static_cast<__mmask16>((1u << (Co - 16 * (NV - 1))) - 1);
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
          Block16<XB, kC, NV>(xr + j * Cp, Cp, wr.data(), offsets.data(), k * k, yr + j * Co, Co, mask);
      }
      if (j < W)
        Tail<kPairs, kC, NV, XB - 1>(W - j, xr + j * Cp, Cp, wr.data(), offsets.data(), k * k,
                                 yr + j * Co, Co, mask);
    }
  });
}

// Convolve with the input map counts of the tracker cells compiled in, so that the pixels of a
// block sit at constant offsets from one pointer (with the count a variable, GCC runs out of
// registers for their addresses, and the forward is slower).
template <bool kPairs, int NV>
void ConvolveMaps(ffi::ThreadPool& pool, const Input& x, const float* w, float* y, int64_t N,
                  int64_t H, int64_t W, int64_t Co, int64_t k, int64_t d) {
  switch (kPairs ? (x.maps() + 1) / 2 * 2 : x.maps()) {  // the maps as Convolve stores them
    case 8: return Convolve<kPairs, 8, NV>(pool, x, w, y, N, H, W, Co, k, d);
    case 10: return Convolve<kPairs, 10, NV>(pool, x, w, y, N, H, W, Co, k, d);
    case 16: return Convolve<kPairs, 16, NV>(pool, x, w, y, N, H, W, Co, k, d);
    case 18: return Convolve<kPairs, 18, NV>(pool, x, w, y, N, H, W, Co, k, d);
    case 32: return Convolve<kPairs, 32, NV>(pool, x, w, y, N, H, W, Co, k, d);
    default: return Convolve<kPairs, 0, NV>(pool, x, w, y, N, H, W, Co, k, d);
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
      wd[3] > 32 || wd[2] > 64 || dilation < 1)
    return ffi::Error::InvalidArgument(
        "dtrack conv: xa (..., H, W, C_a), xb (..., H, W, C_b) and w (k, k, C_a + C_b, C_out), "
        "k odd, C_a + C_b at most 64 and C_out at most 16, dilation >= 1");
  const Input x{xa.typed_data(), ad[r - 1], xb.typed_data(), xb.dimensions()[r - 1]};
  const int64_t H = ad[r - 3], W = ad[r - 2], Co = wd[3];
  if (Co <= 8)
    ConvolveMaps<true, 1>(pool, x, w.typed_data(), y->typed_data(), N, H, W, Co, wd[0], dilation);
  else if (Co <= 16)
    ConvolveMaps<false, 1>(pool, x, w.typed_data(), y->typed_data(), N, H, W, Co, wd[0], dilation);
  else
    ConvolveMaps<false, 2>(pool, x, w.typed_data(), y->typed_data(), N, H, W, Co, wd[0], dilation);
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

// ---- the GRU cell's backward elementwise stages (dtrack.cell), between its two input-gradient
// convolutions: each reads whole arrays once, where XLA:CPU fuses slices of the scan's stacked
// residuals and of the convolutions' outputs into several unvectorised loops. The arithmetic is
// jax.numpy's, operation for operation (no contraction into FMAs), so either computes the same
// bits. g = [f, r] (2C maps), dn the cotangent of the new state h'.
#pragma GCC push_options
#pragma GCC optimize("fp-contract=off")

// dpc = dn (1 - f) (1 - cand^2): the candidate's pre-activation cotangent.
template <int kC>
void GruStageA(const float* __restrict dn, const float* __restrict g,
               const float* __restrict cand, float* __restrict dpc, int64_t P, int64_t Cr) {
  const int64_t C = kC ? kC : Cr;
  for (int64_t p = 0; p < P; ++p) {
    const float* gp = g + p * 2 * C;
    for (int64_t c = 0; c < C; ++c) {
      const int64_t i = p * C + c;
      dpc[i] = (dn[i] * (1.0f - gp[c])) * (1.0f - cand[i] * cand[i]);
    }
  }
}

// dpg = [dn (h - cand), drh h] g (1 - g), drh = dxr[..., Cx:]: the gates' pre-activation cotangent.
template <int kC>
void GruStageB(const float* __restrict dn, const float* __restrict g, const float* __restrict h,
               const float* __restrict cand, const float* __restrict dxr, float* __restrict dpg,
               int64_t P, int64_t Cc, int64_t Cx) {
  const int64_t C = kC ? kC : Cc;
  const int64_t Cr = Cx + C;
  for (int64_t p = 0; p < P; ++p) {
    const float* gp = g + p * 2 * C;
    const float* drh = dxr + p * Cr + Cx;
    float* out = dpg + p * 2 * C;
    for (int64_t c = 0; c < C; ++c) {
      const int64_t i = p * C + c;
      out[c] = ((dn[i] * (h[i] - cand[i])) * gp[c]) * (1.0f - gp[c]);
    }
    for (int64_t c = 0; c < C; ++c) {
      const int64_t i = p * C + c;
      out[C + c] = ((drh[c] * h[i]) * gp[C + c]) * (1.0f - gp[C + c]);
    }
  }
}

// dh = dn f + drh r + dxh[..., Cx:] and dx = dxr[..., :Cx] + dxh[..., :Cx] (Cx may be 0).
template <int kC>
void GruStageC(const float* __restrict dn, const float* __restrict g, const float* __restrict dxr,
               const float* __restrict dxh, float* __restrict dh, float* __restrict dx,
               int64_t P, int64_t Cc, int64_t Cx) {
  const int64_t C = kC ? kC : Cc;
  const int64_t Cr = Cx + C;
  for (int64_t p = 0; p < P; ++p) {
    const float* gp = g + p * 2 * C;
    const float* a = dxr + p * Cr;
    const float* b = dxh + p * Cr;
    for (int64_t c = 0; c < C; ++c) {
      const int64_t i = p * C + c;
      dh[i] = (dn[i] * gp[c] + a[Cx + c] * gp[C + c]) + b[Cx + c];
    }
    for (int64_t c = 0; c < Cx; ++c) dx[p * Cx + c] = a[c] + b[c];
  }
}

#pragma GCC pop_options

int64_t Pixels(ffi::Span<const int64_t> d) {
  int64_t n = 1;
  for (size_t i = 0; i + 1 < d.size(); ++i) n *= d[i];
  return n;
}

ffi::Error GruBackwardA(ffi::Buffer<ffi::F32> dn, ffi::Buffer<ffi::F32> g,
                        ffi::Buffer<ffi::F32> cand, ffi::ResultBuffer<ffi::F32> dpc) {
  const auto d = dn.dimensions();
  const int64_t C = d.back(), P = Pixels(d);
  if (g.element_count() != 2 * P * C || cand.element_count() != P * C)
    return ffi::Error::InvalidArgument("dtrack gru stage A: dn, cand (..., C), g (..., 2C)");
  const auto run = [&](auto stage) {
    stage(dn.typed_data(), g.typed_data(), cand.typed_data(), dpc->typed_data(), P, C);
  };
  if (C == 16) run(GruStageA<16>); else if (C == 8) run(GruStageA<8>); else run(GruStageA<0>);
  return ffi::Error::Success();
}

ffi::Error GruBackwardB(ffi::Buffer<ffi::F32> dn, ffi::Buffer<ffi::F32> g,
                        ffi::Buffer<ffi::F32> h, ffi::Buffer<ffi::F32> cand,
                        ffi::Buffer<ffi::F32> dxr, ffi::ResultBuffer<ffi::F32> dpg) {
  const auto d = dn.dimensions();
  const int64_t C = d.back(), P = Pixels(d), Cr = dxr.dimensions().back();
  if (g.element_count() != 2 * P * C || h.element_count() != P * C ||
      cand.element_count() != P * C || Cr < C || dxr.element_count() != P * Cr)
    return ffi::Error::InvalidArgument(
        "dtrack gru stage B: dn, h, cand (..., C), g (..., 2C), dxr (..., Cx + C)");
  const auto run = [&](auto stage) {
    stage(dn.typed_data(), g.typed_data(), h.typed_data(), cand.typed_data(), dxr.typed_data(),
          dpg->typed_data(), P, C, Cr - C);
  };
  if (C == 16) run(GruStageB<16>); else if (C == 8) run(GruStageB<8>); else run(GruStageB<0>);
  return ffi::Error::Success();
}

ffi::Error GruBackwardC(ffi::Buffer<ffi::F32> dn, ffi::Buffer<ffi::F32> g,
                        ffi::Buffer<ffi::F32> dxr, ffi::Buffer<ffi::F32> dxh,
                        ffi::ResultBuffer<ffi::F32> dh, ffi::ResultBuffer<ffi::F32> dx) {
  const auto d = dn.dimensions();
  const int64_t C = d.back(), P = Pixels(d), Cr = dxr.dimensions().back();
  if (g.element_count() != 2 * P * C || Cr < C || dxr.element_count() != P * Cr ||
      dxh.element_count() != P * Cr || dx->element_count() != P * (Cr - C))
    return ffi::Error::InvalidArgument(
        "dtrack gru stage C: dn (..., C), g (..., 2C), dxr and dxh (..., Cx + C)");
  const auto run = [&](auto stage) {
    stage(dn.typed_data(), g.typed_data(), dxr.typed_data(), dxh.typed_data(), dh->typed_data(),
          dx->typed_data(), P, C, Cr - C);
  };
  if (C == 16) run(GruStageC<16>); else if (C == 8) run(GruStageC<8>); else run(GruStageC<0>);
  return ffi::Error::Success();
}

// ---- the GRU cell's forward elementwise stages: g = sigmoid(pre_g + b_g), r h; then
// cand = tanh(pre_c + b_c), h' = f h + (1 - f) cand. The bias repeats with the period of its
// own size (one per map, per pixel, or one for every element). No contraction into FMAs here
// either: the FMAs are the explicit ones, so the bits follow from the source as written and
// not from how the compiler pairs a multiply with an add.
#pragma GCC push_options
#pragma GCC optimize("fp-contract=off")

inline __m512 Exp(__m512 x) {  // Cephes expf: range reduction by ln 2, degree-5 polynomial
  // Clamped with x as the second operand: min and max return that one where either is NaN, so
  // a NaN stays NaN (through sigmoid and tanh too), as in jax.numpy.
  x = _mm512_max_ps(_mm512_set1_ps(-87.33654f), _mm512_min_ps(_mm512_set1_ps(88.37626f), x));
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(x, _mm512_set1_ps(1.44269504088896341f)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), x);
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.12194440e-4f), r);
  __m512 p = _mm512_set1_ps(1.9875691500E-4f);
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.3981999507E-3f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(8.3334519073E-3f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(4.1665795894E-2f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.6666665459E-1f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(5.0000001201E-1f));
  p = _mm512_fmadd_ps(p, _mm512_mul_ps(r, r), _mm512_add_ps(r, _mm512_set1_ps(1.0f)));
  return _mm512_scalef_ps(p, n);
}

inline __m512 Sigmoid(__m512 x) {
  const __m512 one = _mm512_set1_ps(1.0f);
  return _mm512_div_ps(one, _mm512_add_ps(one, Exp(_mm512_sub_ps(_mm512_setzero_ps(), x))));
}

inline __m512 Tanh(__m512 x) {  // Cephes tanhf: odd polynomial below 0.625, else via exp(2|x|)
  const __m512 a = _mm512_abs_ps(x), z = _mm512_mul_ps(x, x);
  __m512 p = _mm512_set1_ps(-5.70498872745E-3f);
  p = _mm512_fmadd_ps(p, z, _mm512_set1_ps(2.06390887954E-2f));
  p = _mm512_fmadd_ps(p, z, _mm512_set1_ps(-5.37397155531E-2f));
  p = _mm512_fmadd_ps(p, z, _mm512_set1_ps(1.33314422036E-1f));
  p = _mm512_fmadd_ps(p, z, _mm512_set1_ps(-3.33332819422E-1f));
  const __m512 small = _mm512_fmadd_ps(_mm512_mul_ps(p, z), x, x);
  const __m512 e = Exp(_mm512_add_ps(a, a));
  __m512 big = _mm512_sub_ps(_mm512_set1_ps(1.0f),
                             _mm512_div_ps(_mm512_set1_ps(2.0f), _mm512_add_ps(e, _mm512_set1_ps(1.0f))));
  big = _mm512_castsi512_ps(_mm512_or_si512(  // the sign of x
      _mm512_castps_si512(big),
      _mm512_and_si512(_mm512_castps_si512(x), _mm512_set1_epi32(0x80000000))));
  return _mm512_mask_blend_ps(_mm512_cmp_ps_mask(a, _mm512_set1_ps(0.625f), _CMP_LT_OQ), big, small);
}

// Applies fn to n floats in 16-lane vectors, the last one masked.
template <typename F>
inline void Lanes(int64_t n, const F& fn) {
  for (int64_t c = 0; c < n; c += 16) {
    const __mmask16 m = n - c >= 16 ? 0xFFFF : static_cast<__mmask16>((1u << (n - c)) - 1);
    fn(c, m);
  }
}

ffi::Error GruForwardGates(ffi::Buffer<ffi::F32> pre, ffi::Buffer<ffi::F32> bias,
                           ffi::Buffer<ffi::F32> h, ffi::ResultBuffer<ffi::F32> g,
                           ffi::ResultBuffer<ffi::F32> rh) {
  const int64_t C = h.dimensions().back(), P = Pixels(h.dimensions());
  const int64_t period = bias.element_count();
  if (pre.element_count() != 2 * P * C || period < 2 * C || period % (2 * C) != 0 ||
      (2 * P * C) % period != 0)
    return ffi::Error::InvalidArgument(
        "dtrack gru gates: pre (..., 2C), h (..., C), bias a whole number of pixels of 2C");
  const float* b = bias.typed_data();
  const int64_t bp = period / (2 * C);
  for (int64_t p = 0; p < P; ++p) {
    const float* x = pre.typed_data() + p * 2 * C;
    const float* bb = b + (p % bp) * 2 * C;
    float* gp = g->typed_data() + p * 2 * C;
    Lanes(2 * C, [&](int64_t c, __mmask16 m) {
      const __m512 v = _mm512_add_ps(_mm512_maskz_loadu_ps(m, x + c), _mm512_maskz_loadu_ps(m, bb + c));
      _mm512_mask_storeu_ps(gp + c, m, Sigmoid(v));
    });
    const float* hp = h.typed_data() + p * C;
    float* out = rh->typed_data() + p * C;
    Lanes(C, [&](int64_t c, __mmask16 m) {
      _mm512_mask_storeu_ps(out + c, m, _mm512_mul_ps(_mm512_maskz_loadu_ps(m, gp + C + c),
                                                      _mm512_maskz_loadu_ps(m, hp + c)));
    });
  }
  return ffi::Error::Success();
}

ffi::Error GruForwardCand(ffi::Buffer<ffi::F32> pre, ffi::Buffer<ffi::F32> bias,
                          ffi::Buffer<ffi::F32> g, ffi::Buffer<ffi::F32> h,
                          ffi::ResultBuffer<ffi::F32> hn, ffi::ResultBuffer<ffi::F32> cand) {
  const int64_t C = h.dimensions().back(), P = Pixels(h.dimensions());
  const int64_t period = bias.element_count();
  if (pre.element_count() != P * C || g.element_count() != 2 * P * C || period < C ||
      period % C != 0 || (P * C) % period != 0)
    return ffi::Error::InvalidArgument(
        "dtrack gru candidate: pre, h (..., C), g (..., 2C), bias a whole number of pixels of C");
  const float* b = bias.typed_data();
  const int64_t bp = period / C;
  const __m512 one = _mm512_set1_ps(1.0f);
  for (int64_t p = 0; p < P; ++p) {
    const float* x = pre.typed_data() + p * C;
    const float* bb = b + (p % bp) * C;
    const float* f = g.typed_data() + p * 2 * C;
    const float* hp = h.typed_data() + p * C;
    float* cp = cand->typed_data() + p * C;
    float* op = hn->typed_data() + p * C;
    Lanes(C, [&](int64_t c, __mmask16 m) {
      const __m512 t = Tanh(_mm512_add_ps(_mm512_maskz_loadu_ps(m, x + c),
                                          _mm512_maskz_loadu_ps(m, bb + c)));
      const __m512 fv = _mm512_maskz_loadu_ps(m, f + c);
      _mm512_mask_storeu_ps(cp + c, m, t);
      _mm512_mask_storeu_ps(op + c, m, _mm512_add_ps(_mm512_mul_ps(fv, _mm512_maskz_loadu_ps(m, hp + c)),
                                                     _mm512_mul_ps(_mm512_sub_ps(one, fv), t)));
    });
  }
  return ffi::Error::Success();
}
#pragma GCC pop_options

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(DtrackGruForwardGates, GruForwardGates,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(DtrackGruForwardCand, GruForwardCand,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(DtrackGruBackwardA, GruBackwardA,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(DtrackGruBackwardB, GruBackwardB,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(DtrackGruBackwardC, GruBackwardC,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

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
