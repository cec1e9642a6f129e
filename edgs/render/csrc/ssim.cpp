// Fused SSIM (11x11 Gaussian window, sigma 1.5, zero "same" padding, C1 = 0.01^2, C2 = 0.03^2):
// forward mean SSIM plus the three per-pixel partial derivatives of the SSIM map, and a backward
// that filters them (the window is symmetric, so the adjoint of the filter is the filter itself).
// Separable filtering: a horizontal pass into scratch rows, then a vertical pass.
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace edgs_ssim {

constexpr int R = 5;   // window radius
constexpr int TAPS = 2 * R + 1;

template <typename T> inline void window(T g[TAPS]) {
    double w[TAPS], s = 0;
    for (int k = 0; k < TAPS; ++k) {
        double d = k - R;
        w[k] = std::exp(-d * d / (2 * 1.5 * 1.5));
        s += w[k];
    }
    for (int k = 0; k < TAPS; ++k) g[k] = (T)(w[k] / s);
}

// out[x] = sum_k g[k] in[x + k - R] with zeros outside [0, W).
template <typename T> inline void hfilter(const T* in, int W, const T g[TAPS], T* padded, T* out) {
    for (int i = 0; i < R; ++i) padded[i] = padded[W + R + i] = 0;
    for (int x = 0; x < W; ++x) padded[x + R] = in[x];
#pragma omp simd
    for (int x = 0; x < W; ++x) {
        T s = 0;
        for (int k = 0; k < TAPS; ++k) s += g[k] * padded[x + k];
        out[x] = s;
    }
}

// vertical filter of row y of plane `src` (H x W) into out: per block of VB columns, the taps whose rows
// lie inside the plane accumulate in registers in tap order (the same sum, operation for operation, as
// adding each tap's row to out in turn) and the block is stored once.
constexpr int VB = 32;

template <typename T, int N> inline void vfilter_block(const T* src, int W, int y, int k0, int k1, const T g[TAPS],
                                                     int x0, T* out) {
    T acc[N];
    for (int i = 0; i < N; ++i) acc[i] = 0;
    for (int k = k0; k < k1; ++k) {
        const T* row = src + (int64_t)(y + k - R) * W + x0;
        const T gk = g[k];
#pragma omp simd
        for (int i = 0; i < N; ++i) acc[i] += gk * row[i];
    }
    for (int i = 0; i < N; ++i) out[x0 + i] = acc[i];
}

template <typename T> inline void vfilter(const T* src, int H, int W, int y, const T g[TAPS], T* out) {
    const int k0 = std::max(0, R - y), k1 = std::min(TAPS, H + R - y);
    int x0 = 0;
    for (; x0 + VB <= W; x0 += VB) vfilter_block<T, VB>(src, W, y, k0, k1, g, x0, out);
    if (x0 == W) return;
    for (int x = x0; x < W; ++x) out[x] = 0;  // the last columns as adding tap rows to out
    for (int k = k0; k < k1; ++k) {
        const T* row = src + (int64_t)(y + k - R) * W;
        const T gk = g[k];
#pragma omp simd
        for (int x = x0; x < W; ++x) out[x] += gk * row[x];
    }
}

// partials: [3, P, H, W] = d map / d mu1, d map / d E[x^2], d map / d E[xy]; returns sum of the map.
template <typename T>
double ssim_fwd(int P, int H, int W, const T* img1, const T* img2, T* partials, T* scratch, int nthreads) {
    T g[TAPS];
    window(g);
    const int64_t HW = (int64_t)H * W, n = (int64_t)P * HW;
    const int64_t rows = (int64_t)P * H;
    // horizontal pass of x, y, x^2, y^2, xy -> scratch [5, P, H, W]
#pragma omp parallel num_threads(nthreads)
    {
        std::vector<T> padded(W + 2 * R), prod(W);
#pragma omp for schedule(dynamic, 8)
        for (int64_t r = 0; r < rows; ++r) {
            const T* x = img1 + r * W;
            const T* y = img2 + r * W;
            hfilter(x, W, g, padded.data(), scratch + 0 * n + r * W);
            hfilter(y, W, g, padded.data(), scratch + 1 * n + r * W);
            for (int i = 0; i < W; ++i) prod[i] = x[i] * x[i];
            hfilter(prod.data(), W, g, padded.data(), scratch + 2 * n + r * W);
            for (int i = 0; i < W; ++i) prod[i] = y[i] * y[i];
            hfilter(prod.data(), W, g, padded.data(), scratch + 3 * n + r * W);
            for (int i = 0; i < W; ++i) prod[i] = x[i] * y[i];
            hfilter(prod.data(), W, g, padded.data(), scratch + 4 * n + r * W);
        }
    }
    std::vector<double> row_sums(rows, 0.0);
    const T C1 = (T)(0.01 * 0.01), C2 = (T)(0.03 * 0.03);
#pragma omp parallel num_threads(nthreads)
    {
        std::vector<T> f(5 * (size_t)W);
#pragma omp for schedule(dynamic, 8)
        for (int64_t r = 0; r < rows; ++r) {
            const int64_t plane = r / H;
            const int y = (int)(r % H);
            for (int m = 0; m < 5; ++m) vfilter(scratch + m * n + plane * HW, H, W, y, g, f.data() + m * W);
            T* d_mu = partials + 0 * n + r * W;
            T* d_e11 = partials + 1 * n + r * W;
            T* d_e12 = partials + 2 * n + r * W;
            double s = 0;
#pragma omp simd reduction(+ : s)
            for (int x = 0; x < W; ++x) {
                const T mu1 = f[x], mu2 = f[W + x], e11 = f[2 * W + x], e22 = f[3 * W + x], e12 = f[4 * W + x];
                const T A = 2 * mu1 * mu2 + C1;
                const T B = 2 * (e12 - mu1 * mu2) + C2;
                const T Cd = mu1 * mu1 + mu2 * mu2 + C1;
                const T Dd = (e11 - mu1 * mu1) + (e22 - mu2 * mu2) + C2;
                const T inv = 1 / (Cd * Dd);
                const T map = A * B * inv;
                s += map;
                d_mu[x] = (2 * mu2 * B - 2 * mu2 * A) * inv - map * (2 * mu1 / Cd - 2 * mu1 / Dd);
                d_e11[x] = -map / Dd;
                d_e12[x] = 2 * A * inv;
            }
            row_sums[r] = s;
        }
    }
    double total = 0;
    for (int64_t r = 0; r < rows; ++r) total += row_sums[r];
    return total;
}

// grad_img1 = scale * (G*d_mu + 2 x G*d_e11 + y G*d_e12)
template <typename T>
void ssim_bwd(int P, int H, int W, const T* img1, const T* img2, const T* partials, T scale, T* scratch, T* grad,
              int nthreads) {
    T g[TAPS];
    window(g);
    const int64_t HW = (int64_t)H * W, n = (int64_t)P * HW;
    const int64_t rows = (int64_t)P * H;
#pragma omp parallel num_threads(nthreads)
    {
        std::vector<T> padded(W + 2 * R);
#pragma omp for schedule(dynamic, 8)
        for (int64_t r = 0; r < rows; ++r)
            for (int m = 0; m < 3; ++m) hfilter(partials + m * n + r * W, W, g, padded.data(), scratch + m * n + r * W);
    }
#pragma omp parallel num_threads(nthreads)
    {
        std::vector<T> f(3 * (size_t)W);
#pragma omp for schedule(dynamic, 8)
        for (int64_t r = 0; r < rows; ++r) {
            const int64_t plane = r / H;
            const int y = (int)(r % H);
            for (int m = 0; m < 3; ++m) vfilter(scratch + m * n + plane * HW, H, W, y, g, f.data() + m * W);
            const T* x = img1 + r * W;
            const T* yv = img2 + r * W;
            T* out = grad + r * W;
#pragma omp simd
            for (int i = 0; i < W; ++i) out[i] = scale * (f[i] + 2 * x[i] * f[W + i] + yv[i] * f[2 * W + i]);
        }
    }
}

// The gradient of (1 - lambda) L1 + lambda D-SSIM on channels-last images, as autograd forms it: out[b, y, x, c]
// = ssim_grad[b*C + c, y, x] + l1_coef * sgn(img1 - img2) at that pixel (planes [P = B*C, H, W] in, out
// [B, H, W, C]). l1_coef * sgn is exact (0 or +-l1_coef), so the one rounding is the sum's, as in autograd's add.
template <typename T>
void l1_grad_add_hwc(int P, int C, int H, int W, const T* img1, const T* img2, const T* ssim_grad, T l1_coef,
                     T* out, int nthreads) {
    const int64_t HW = (int64_t)H * W;
    const int64_t rows = (int64_t)P * H;
#pragma omp parallel for schedule(dynamic, 8) num_threads(nthreads)
    for (int64_t r = 0; r < rows; ++r) {
        const int64_t plane = r / H, y = r % H, b = plane / C, c = plane % C;
        const T* x = img1 + r * W;
        const T* t = img2 + r * W;
        const T* g = ssim_grad + r * W;
        T* o = out + (b * HW + y * W) * C + c;
        for (int i = 0; i < W; ++i) {
            const T d = x[i] - t[i];
            const T sgn = d > 0 ? (T)1 : (d < 0 ? (T)-1 : (d == d ? (T)0 : d));  // torch.sgn, NaN kept
            o[(int64_t)i * C] = g[i] + l1_coef * sgn;
        }
    }
}

}  // namespace edgs_ssim

#define EDGS_SSIM_EXPORT(T, SUF)                                                                                  \
    extern "C" double edgs_ssim_fwd_##SUF(int P, int H, int W, const T* img1, const T* img2, T* partials,       \
                                          T* scratch, int nthreads) {                                            \
        return edgs_ssim::ssim_fwd<T>(P, H, W, img1, img2, partials, scratch, nthreads);                         \
    }                                                                                                             \
    extern "C" void edgs_ssim_bwd_##SUF(int P, int H, int W, const T* img1, const T* img2, const T* partials,   \
                                        T scale, T* scratch, T* grad, int nthreads) {                            \
        edgs_ssim::ssim_bwd<T>(P, H, W, img1, img2, partials, scale, scratch, grad, nthreads);                   \
    }                                                                                                             \
    extern "C" void edgs_l1_grad_add_hwc_##SUF(int P, int C, int H, int W, const T* img1, const T* img2,         \
                                               const T* ssim_grad, T l1_coef, T* out, int nthreads) {            \
        edgs_ssim::l1_grad_add_hwc<T>(P, C, H, W, img1, img2, ssim_grad, l1_coef, out, nthreads);               \
    }

EDGS_SSIM_EXPORT(float, f32)
EDGS_SSIM_EXPORT(double, f64)
