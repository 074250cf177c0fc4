// Direct 'same' 2-D convolution, NHWC input, HWIO kernel, float32, AVX-512, one thread.
//
// Used by dtrack.conv for convolutions with at most 16 input and output maps, which XLA:CPU
// hands to Eigen's generic kernel at a third to a half of this kernel's rate (see
// dtrack/native.py and docs/performance.md). Output row by row in blocks of XB pixels, each
// pixel's output maps in registers (one 16-lane vector), every tap and input map broadcast and
// multiplied into all of them. For at most 8 output maps, lanes 2*co + p hold input map
// 2c + p, so that the 16 lanes stay busy; the two halves are summed at the end.
#include <immintrin.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// x (H, W, C) -> zero-padded (H + 2p, W + 2p, Cp), Cp >= C (extra maps zero).
void PadImage(const float* x, int64_t H, int64_t W, int64_t C, int64_t Cp, int64_t p,
              std::vector<float>& xp) {
  const int64_t Wp = W + 2 * p;
  xp.assign((H + 2 * p) * Wp * Cp, 0.f);
  for (int64_t i = 0; i < H; ++i)
    for (int64_t j = 0; j < W; ++j)
      std::memcpy(&xp[((i + p) * Wp + j + p) * Cp], x + (i * W + j) * C, C * sizeof(float));
}

// Up to 16 output maps: weights padded to 16 per (tap, input map). `offsets[t]` is tap t's
// offset in the padded image. (The loops are written so that GCC keeps `acc` in registers:
// with the taps as two nested loops it spilled the accumulators on every iteration.)
template <int XB>
inline void Block16(const float* __restrict xp, int64_t Ci, const float* __restrict w,
                    const int64_t* __restrict offsets, int64_t taps, float* __restrict out,
                    int64_t Co, __mmask16 mask) {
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
template <int XB>
inline void Block8(const float* __restrict xp, int64_t Ci, const float* __restrict w,
                   const int64_t* __restrict offsets, int64_t taps, float* __restrict out,
                   int64_t Co) {
  const int64_t pairs = Ci / 2;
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

template <bool kPairs>
void Convolve(const float* x, const float* w, float* y, int64_t N, int64_t H, int64_t W,
              int64_t Ci, int64_t Co, int64_t k, int64_t d) {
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
  std::vector<float> xp;
  for (int64_t n = 0; n < N; ++n) {
    PadImage(x + n * H * W * Ci, H, W, Ci, Cp, p, xp);
    for (int64_t i = 0; i < H; ++i) {
      float* yr = y + (n * H + i) * W * Co;
      const float* xr = xp.data() + i * Wp * Cp;
      int64_t j = 0;
      for (; j + XB <= W; j += XB) {
        if (kPairs)
          Block8<XB>(xr + j * Cp, Cp, wr.data(), offsets.data(), k * k, yr + j * Co, Co);
        else
          Block16<XB>(xr + j * Cp, Cp, wr.data(), offsets.data(), k * k, yr + j * Co, Co, mask);
      }
      for (; j < W; ++j) {
        if (kPairs)
          Block8<1>(xr + j * Cp, Cp, wr.data(), offsets.data(), k * k, yr + j * Co, Co);
        else
          Block16<1>(xr + j * Cp, Cp, wr.data(), offsets.data(), k * k, yr + j * Co, Co, mask);
      }
    }
  }
}

ffi::Error ConvSame(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> w,
                    ffi::ResultBuffer<ffi::F32> y, int64_t dilation) {
  const auto xd = x.dimensions();
  const auto wd = w.dimensions();
  if (xd.size() < 3 || wd.size() != 4 || wd[0] != wd[1] || wd[0] % 2 == 0 ||
      wd[2] != xd[xd.size() - 1] || wd[3] < 1 || wd[3] > 16 || wd[2] > 16 || dilation < 1)
    return ffi::Error::InvalidArgument(
        "dtrack conv: x (..., H, W, C_in) and w (k, k, C_in, C_out), k odd, C_in and C_out "
        "at most 16, dilation >= 1");
  int64_t N = 1;
  for (size_t i = 0; i + 3 < xd.size(); ++i) N *= xd[i];
  const int64_t H = xd[xd.size() - 3], W = xd[xd.size() - 2], Ci = wd[2], Co = wd[3];
  if (Co <= 8)
    Convolve<true>(x.typed_data(), w.typed_data(), y->typed_data(), N, H, W, Ci, Co, wd[0],
                   dilation);
  else
    Convolve<false>(x.typed_data(), w.typed_data(), y->typed_data(), N, H, W, Ci, Co, wd[0],
                    dilation);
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

// Zero `dw`, then for every image (padded to Cp maps) and tap call
// `sweep(padded image, g of the image, offset of the tap in the padded image, dw of the tap)`.
template <typename Sweep>
void ForEachImageAndTap(const float* x, const float* g, float* dw, int64_t N, int64_t H,
                        int64_t W, int64_t Ci, int64_t Cp, int64_t Co, int64_t k, int64_t d,
                        Sweep sweep) {
  const int64_t p = d * (k / 2), Wp = W + 2 * p;
  std::fill(dw, dw + k * k * Ci * Co, 0.f);
  std::vector<float> xp;
  for (int64_t n = 0; n < N; ++n) {
    PadImage(x + n * H * W * Ci, H, W, Ci, Cp, p, xp);
    const float* gn = g + n * H * W * Co;
    for (int64_t a = 0; a < k; ++a)
      for (int64_t b = 0; b < k; ++b)
        sweep(xp.data(), gn, (a * d * Wp + b * d) * Cp, dw + (a * k + b) * Ci * Co);
  }
}

template <int NV, int CB>
void WGrad(const float* x, const float* g, float* dw, int64_t N, int64_t H, int64_t W,
           int64_t Ci, int64_t Co, int64_t k, int64_t d) {
  const __mmask16 last = static_cast<__mmask16>((1u << (Co - (NV - 1) * 16)) - 1);
  const int64_t Wp = W + 2 * d * (k / 2);
  ForEachImageAndTap(x, g, dw, N, H, W, Ci, Ci, Co, k, d,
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

void WGrad8(const float* x, const float* g, float* dw, int64_t N, int64_t H, int64_t W,
            int64_t Ci, int64_t Co, int64_t k, int64_t d) {
  const int64_t Wp = W + 2 * d * (k / 2), Cp = (Ci + 1) / 2 * 2, pairs = Cp / 2;
  ForEachImageAndTap(x, g, dw, N, H, W, Ci, Cp, Co, k, d,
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

ffi::Error WeightGradient(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> g,
                          ffi::ResultBuffer<ffi::F32> dw, int64_t k, int64_t dilation) {
  const auto xd = x.dimensions();
  const auto gd = g.dimensions();
  const size_t r = xd.size();
  bool ok = r >= 3 && gd.size() == r && k >= 1 && k % 2 == 1 && dilation >= 1 &&
            gd[r - 1] >= 1 && gd[r - 1] <= 32;
  for (size_t i = 0; ok && i + 1 < r; ++i) ok = xd[i] == gd[i];
  if (!ok)
    return ffi::Error::InvalidArgument(
        "dtrack weight gradient: x (..., H, W, C_in) and g (..., H, W, C_out) with the same "
        "leading dims, C_out at most 32, k odd, dilation >= 1");
  int64_t N = 1;
  for (size_t i = 0; i + 3 < r; ++i) N *= xd[i];
  const int64_t H = xd[r - 3], W = xd[r - 2], Ci = xd[r - 1], Co = gd[r - 1];
  if (Co <= 8)
    WGrad8(x.typed_data(), g.typed_data(), dw->typed_data(), N, H, W, Ci, Co, k, dilation);
  else if (Co <= 16)
    WGrad<1, 16>(x.typed_data(), g.typed_data(), dw->typed_data(), N, H, W, Ci, Co, k,
                 dilation);
  else
    WGrad<2, 12>(x.typed_data(), g.typed_data(), dw->typed_data(), N, H, W, Ci, Co, k,
                 dilation);
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(DtrackConvSame, ConvSame,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("dilation"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(DtrackConvWeightGradient, WeightGradient,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("k")
                                  .Attr<int64_t>("dilation"));
