// FMA throughput of 256-bit (ymm) against 512-bit (zmm) registers on this CPU: 16 independent chains
// of 5e7 FMAs each per width, lanes per second printed. Where a zmm FMA is not faster per lane than a
// ymm one (one 512-bit FMA unit, two 256-bit ones), 16-lane registers buy no arithmetic.
//
//     g++ -O2 -march=native -o /tmp/simd_width bench/simd_width.cpp && /tmp/simd_width
#include <immintrin.h>

#include <chrono>
#include <cstdio>

template <class V, class F> double seconds(F fma, V x) {
    V acc[16];
    for (auto& a : acc) a = x;
    const auto t0 = std::chrono::steady_clock::now();
    for (long it = 0; it < 50000000; ++it)
        for (auto& a : acc) a = fma(a, x, x);
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    volatile float sink = ((float*)&acc[0])[0];
    (void)sink;
    return s;
}

int main() {
    const double fmas = 16 * 5e7;
    const double y = seconds<__m256>([](__m256 a, __m256 b, __m256 c) { return _mm256_fmadd_ps(a, b, c); }, _mm256_set1_ps(0.999f));
    const double z = seconds<__m512>([](__m512 a, __m512 b, __m512 c) { return _mm512_fmadd_ps(a, b, c); }, _mm512_set1_ps(0.999f));
    std::printf("%.0e FMAs: ymm %.3f s (%.1f G lane-FMAs/s), zmm %.3f s (%.1f G lane-FMAs/s)\n", fmas, y, fmas * 8 / y / 1e9,
                z, fmas * 16 / z / 1e9);
}
