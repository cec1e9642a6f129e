// AVX-512 versions of the float compositing loops of raster.cpp (included from there, after the
// portable helpers it uses, before the backward's lane sums). AVX-512 VL on 256-bit registers: the
// per-lane tests (span [x0, x1), alpha >= 1/255, sigma >= 0, pixel still open) are __mmask8 k-masks and
// the state updates masked moves / FMAs instead of 0/1 float masks multiplied in. 8 lanes, not 16: this
// CPU has one 512-bit FMA unit (two 256-bit ones), so a zmm register does no more arithmetic per cycle
// and most row spans are <= 8 pixels (docs/performance.md, "Faster step, part 2"). The math per pixel
// is the portable loops' (same operations in the same order, same exp polynomial), so the results
// agree with them to float rounding (bit for bit where gcc contracts the portable code the same way,
// as on the development machine).
//
// Forward: the tile is composited half row (8 pixels) by half row over chunks of entries: a chunk's
// row spans and row quadratics are prepared once, then each open half row keeps its transmittance,
// last index and colour sums in registers while the chunk's entries that cross it are blended in depth
// order (the same per-pixel sequence as entry by entry), four half rows side by side; a half row whose
// pixels have all finished is dropped, and the tile stops when none is left.
// Backward: entry by entry as the portable loop (a row <= 8 pixels is one vector from its first pixel),
// the entry's lane sums in registers, the records of the entries ahead prefetched.
// Enabled where the compiler targets AVX-512 F, VL and BW (-march=native on such a CPU) unless
// EDGS_PORTABLE_COMPOSITING is defined (the build's portable variant, used by the tests).
#pragma once

#if defined(__AVX512F__) && defined(__AVX512VL__) && defined(__AVX512BW__) && defined(__BMI2__) && \
    !defined(EDGS_PORTABLE_COMPOSITING)
#define EDGS_COMPOSITING_AVX512 1
#include <immintrin.h>

namespace edgs {

// lane_sum of raster.cpp for float in registers: the same pairwise tree (v[j] + v[j + 8], then + 4, then
// (q0 + q2) + (q1 + q3)), so the same sum bit for bit.
inline float lane_sum(const float* v) {
    const __m256 h = _mm256_add_ps(_mm256_loadu_ps(v), _mm256_loadu_ps(v + 8));
    const __m128 q = _mm_add_ps(_mm256_castps256_ps128(h), _mm256_extractf128_ps(h, 1));
    const __m128 t = _mm_add_ps(q, _mm_movehl_ps(q, q));
    return _mm_cvtss_f32(_mm_add_ss(t, _mm_shuffle_ps(t, t, 1)));
}

namespace avx512 {

inline __m256 splat(float x) { return _mm256_set1_ps(x); }

// exp_vec(float) of raster.cpp on 8 lanes: the same clamp, range reduction and polynomial.
inline __m256 exp8(__m256 x) {
    x = _mm256_max_ps(x, splat(-80.0f));  // NaN -> -80, as the portable select
    const __m256 round = splat(12582912.0f);
    const __m256 n = _mm256_sub_ps(_mm256_fmadd_ps(x, splat(1.44269504088896341f), round), round);
    __m256 r = _mm256_fnmadd_ps(n, splat(0.693359375f), x);
    r = _mm256_fmadd_ps(n, splat(2.12194440e-4f), r);
    __m256 p = splat(1.9875691500e-4f);
    p = _mm256_fmadd_ps(p, r, splat(1.3981999507e-3f));
    p = _mm256_fmadd_ps(p, r, splat(8.3334519073e-3f));
    p = _mm256_fmadd_ps(p, r, splat(4.1665795894e-2f));
    p = _mm256_fmadd_ps(p, r, splat(1.6666665459e-1f));
    p = _mm256_fmadd_ps(p, r, splat(5.0000001201e-1f));
    p = _mm256_add_ps(_mm256_fmadd_ps(_mm256_mul_ps(p, r), r, r), splat(1.0f));
    const __m256i bits = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvttps_epi32(n), _mm256_set1_epi32(127)), 23);
    return _mm256_mul_ps(p, _mm256_castsi256_ps(bits));
}

inline __m256 negate(__m256 x) { return _mm256_xor_ps(x, splat(-0.0f)); }

// Lanes [lo, hi) of a row (0 <= lo < hi <= 16).
inline __mmask16 span_mask(int lo, int hi) { return (__mmask16)(((1u << hi) - 1u) & ~((1u << lo) - 1u)); }

// Pixel centres x + 0.5 of the 8 columns (or rows) from pixel x0 (as lane_x of raster.cpp).
inline __m256 lane_centres(int x0) {
    const __m256i j = _mm256_set_epi32(7, 6, 5, 4, 3, 2, 1, 0);
    return _mm256_add_ps(_mm256_cvtepi32_ps(_mm256_add_epi32(_mm256_set1_epi32(x0), j)), splat(0.5f));
}

// sigma = 0.5 a dx^2 + b dx dy + 0.5 c dy^2 along a row is qa + dy qb + cdy, qa and qb per lane
// (8 columns with centres lane_x).
inline void row_quadratic(float mx, float ca, float cb, __m256 lane_x, float* qa, float* qb) {
    const __m256 dx = _mm256_sub_ps(splat(mx), lane_x);
    _mm256_store_ps(qa, _mm256_mul_ps(_mm256_mul_ps(splat(0.5f * ca), dx), dx));
    _mm256_store_ps(qb, _mm256_mul_ps(splat(cb), dx));
}

// tile_row_spans of raster.cpp as lane masks: spans[r] = the lanes [x0 - tx0, x1 - tx0) of tile row r
// (the same bounds in float, 8 rows per register); returns the rows with a nonempty span.
inline uint32_t row_span_masks(const Splat<float>& sp, const TileBox& tb, int bx0, int bx1, int by0, int by1,
                               uint16_t* spans) {
    if (!(sp.ca > 0)) {  // degenerate conic: the scalar version's whole box
        int x0[TILE], x1[TILE];
        tile_row_spans(sp.mx, sp.my, sp.ca, sp.cb, sp.cc, sp.limit, tb.ty0, bx0, bx1, by0, by1, x0, x1);
        uint32_t rows = 0;
        for (int r = 0; r < TILE; ++r) {
            spans[r] = x1[r] > x0[r] ? span_mask(x0[r] - tb.tx0, x1[r] - tb.tx0) : 0;
            rows |= (spans[r] != 0 ? 1u : 0u) << r;
        }
        return rows;
    }
    // In float (the portable version works in double): the spans keep a pixel of margin on each side
    // beyond the ellipse of sigma <= limit, which itself lies outside alpha >= 1/255 by limit's margin,
    // so float rounding (~1e-4 pixel here) cannot drop a pixel that passes the alpha test.
    const float a = sp.ca, b = sp.cb, c = sp.cc;
    const __m256 k1 = splat(b * b - a * c), k2 = splat(2 * a * (float)sp.limit), inv_a = splat(1 / a);
    const __m256 base = splat(sp.mx - 0.5f), minus_b = splat(-b), zero = _mm256_setzero_ps();
    const __m256 box0 = splat((float)bx0), box1 = splat((float)bx1);
    const int r0 = std::max(by0 - tb.ty0, 0), r1 = std::min(by1 - tb.ty0, TILE);
    const uint32_t in_box = r1 > r0 ? ((1u << r1) - 1u) & ~((1u << r0) - 1u) : 0u;
    uint32_t rows = 0;
    for (int q = 0; q < TILE / 8; ++q) {  // rows 8q .. 8q + 7
        const __mmask8 in_rows = (__mmask8)(in_box >> (8 * q));
        if (!in_rows) {
            _mm_store_si128((__m128i*)(spans + 8 * q), _mm_setzero_si128());
            continue;
        }
        const __m256 y = _mm256_sub_ps(splat(sp.my), lane_centres(tb.ty0 + 8 * q));
        const __m256 disc = _mm256_fmadd_ps(_mm256_mul_ps(k1, y), y, k2);
        const __mmask8 real = _mm256_cmp_ps_mask(disc, zero, _CMP_GE_OQ);
        const __m256 sq = _mm256_sqrt_ps(_mm256_max_ps(disc, zero));
        const __m256 lo = _mm256_sub_ps(_mm256_floor_ps(_mm256_fnmadd_ps(_mm256_fmadd_ps(minus_b, y, sq), inv_a, base)), splat(1.0f));
        const __m256 hi = _mm256_add_ps(_mm256_floor_ps(_mm256_fnmadd_ps(_mm256_fmsub_ps(minus_b, y, sq), inv_a, base)), splat(2.0f));
        const __m256 l = _mm256_max_ps(box0, _mm256_mask_mov_ps(splat(1e9f), real, lo));
        const __m256 u = _mm256_min_ps(box1, _mm256_mask_mov_ps(splat(-1e9f), real, hi));
        const __mmask8 nonempty = _mm256_cmp_ps_mask(u, l, _CMP_GT_OQ) & in_rows;
        const __m256i tx0 = _mm256_set1_epi32(tb.tx0), ones = _mm256_set1_epi32(1);
        const __m256i lo_lane = _mm256_sub_epi32(_mm256_cvttps_epi32(l), tx0), hi_lane = _mm256_sub_epi32(_mm256_cvttps_epi32(u), tx0);
        const __m256i masks = _mm256_maskz_andnot_epi32(nonempty, _mm256_sub_epi32(_mm256_sllv_epi32(ones, lo_lane), ones),
                                                        _mm256_sub_epi32(_mm256_sllv_epi32(ones, hi_lane), ones));
        _mm_store_si128((__m128i*)(spans + 8 * q), _mm256_cvtepi32_epi16(masks));
        rows |= (uint32_t)nonempty << (8 * q);
    }
    return rows;
}

constexpr int FWD_CHUNK = 32;  // entries prepared at once by the forward
constexpr int HALF_ROWS = 2 * TILE;  // a tile row is two half rows of 8 pixels (one register each)

// One chunk of a tile's entries as the forward's half-row passes read them.
template <int D> struct FwdChunk {
    alignas(64) float qa[FWD_CHUNK][TILE], qb[FWD_CHUNK][TILE];
    alignas(32) uint8_t span[FWD_CHUNK][HALF_ROWS];  // per entry: its lanes in each half row (0: not crossed)
    float my[FWD_CHUNK], cc[FWD_CHUNK], op[FWD_CHUNK], col[FWD_CHUNK][D];
    int32_t k1[FWD_CHUNK];
    uint32_t entries[HALF_ROWS];  // per half row: bit n = chunk entry n crosses it (depth order = bit order)
};

// entries[hr] from the per-entry half-row masks halves[0..FWD_CHUNK) (a 32 x 32 bit transpose: the sign
// bits of the masks shifted left by 31 - hr).
inline void transpose_halves(const uint32_t* halves, uint32_t* entries) {
    __m256i m[4];
    for (int q = 0; q < 4; ++q) m[q] = _mm256_load_si256((const __m256i*)(halves + 8 * q));
    for (int hr = HALF_ROWS - 1; hr >= 0; --hr) {
        uint32_t word = 0;
        for (int q = 0; q < 4; ++q) {
            word |= (uint32_t)_mm256_movemask_ps(_mm256_castsi256_ps(m[q])) << (8 * q);
            m[q] = _mm256_slli_epi32(m[q], 1);
        }
        entries[hr] = word;
    }
}

// The half rows (bit 2 r + h: tile row r, lanes 8 h ..) that the pixel box [bx0, bx1) x [by0, by1) touches.
inline uint32_t box_halves(const TileBox& tb, int bx0, int bx1, int by0, int by1) {
    const uint32_t halves = (bx0 - tb.tx0 < 8 ? 1u : 0u) | (bx1 - tb.tx0 > 8 ? 2u : 0u);
    const int r0 = by0 - tb.ty0, r1 = by1 - tb.ty0;
    const uint32_t rows = ((1u << r1) - 1u) & ~((1u << r0) - 1u);  // 0 <= r0 < r1 <= 16
    return (uint32_t)_pdep_u32(rows, 0x55555555u) * halves;
}

// Prepares tile entries [i0, i1) (tile_list positions; `start` = the tile's first) for the open half rows.
template <int D>
inline void fwd_prepare(const RasterArgs<float>& a, const TileBox& tb, int64_t start, int64_t i0, int64_t i1,
                        int64_t end, uint32_t halves_open, FwdChunk<D>& ch) {
    for (int64_t i = i1; i < std::min(end, i1 + FWD_CHUNK); ++i)  // the next chunk's records, ahead of time
        _mm_prefetch((const char*)&a.splats[a.tile_list[i]], _MM_HINT_T0);
    alignas(32) uint32_t halves_of[FWD_CHUNK] = {};
    const __m256 lane_x0 = lane_centres(tb.tx0), lane_x1 = lane_centres(tb.tx0 + 8);
    int n = 0;
    for (int64_t i = i0; i < i1; ++i) {
        const Splat<float>& sp = a.splats[a.tile_list[i]];
        int bx0, bx1, by0, by1;
        if (!splat_box(sp, tb.tx0, tb.tx1, tb.ty0, tb.ty1, bx0, bx1, by0, by1)) continue;
        if (!(box_halves(tb, bx0, bx1, by0, by1) & halves_open)) continue;  // every pixel it covers has finished
        alignas(32) uint16_t spans[TILE];
        if (!row_span_masks(sp, tb, bx0, bx1, by0, by1, spans)) continue;
        // byte hr of spans is the lane mask of half row hr (little endian: row hr / 2, half hr % 2)
        const __m256i span_bytes = _mm256_load_si256((const __m256i*)spans);
        const uint32_t halves = (uint32_t)_mm256_test_epi8_mask(span_bytes, span_bytes) & halves_open;
        if (!halves) continue;
        halves_of[n] = halves;
        _mm256_store_si256((__m256i*)ch.span[n], span_bytes);
        row_quadratic(sp.mx, sp.ca, sp.cb, lane_x0, ch.qa[n], ch.qb[n]);
        row_quadratic(sp.mx, sp.ca, sp.cb, lane_x1, ch.qa[n] + 8, ch.qb[n] + 8);
        ch.my[n] = sp.my;
        ch.cc[n] = sp.cc;
        ch.op[n] = sp.op;
        for (int d = 0; d < D; ++d) ch.col[n][d] = sp.col[d];
        ch.k1[n] = (int32_t)(i - start + 1);
        ++n;
    }
    transpose_halves(halves_of, ch.entries);
}

// The state of one half row while a chunk is blended into it: transmittance (< 0 once finished), last
// index, colour sums.
template <int D> struct HalfRow {
    __m256 t;
    __m256i last;
    __m256 acc[D];
};

// Blends chunk entry n into the state h of half row hr (the per-pixel step of fwd_row in raster.cpp).
template <int D>
inline void fwd_blend(const FwdChunk<D>& ch, int hr, int n, float y_centre, HalfRow<D>& h) {
    const __m256 zero = _mm256_setzero_ps(), one = splat(1.0f);
    const int lane0 = 8 * (hr & 1);
    const float dy = ch.my[n] - y_centre;
    const float cdy = 0.5f * ch.cc[n] * dy * dy;
    const __m256 sigma =
        _mm256_add_ps(_mm256_fmadd_ps(splat(dy), _mm256_load_ps(ch.qb[n] + lane0), _mm256_load_ps(ch.qa[n] + lane0)),
                      splat(cdy));
    const __m256 alpha = _mm256_min_ps(_mm256_mul_ps(splat(ch.op[n]), exp8(negate(sigma))), splat(0.999f));
    __mmask8 ok = _mm256_mask_cmp_ps_mask(ch.span[n][hr], h.t, zero, _CMP_GT_OQ);
    ok = _mm256_mask_cmp_ps_mask(ok, sigma, zero, _CMP_GE_OQ);
    ok = _mm256_mask_cmp_ps_mask(ok, alpha, splat((float)ALPHA_MIN), _CMP_GE_OQ);
    const __m256 next = _mm256_mul_ps(h.t, _mm256_sub_ps(one, alpha));
    const __mmask8 fin = _mm256_mask_cmp_ps_mask(ok, next, splat(1e-4f), _CMP_LE_OQ);
    const __mmask8 use = (__mmask8)(ok & ~fin);
    const __m256 w = _mm256_mul_ps(alpha, h.t);
    for (int d = 0; d < D; ++d) h.acc[d] = _mm256_mask3_fmadd_ps(w, splat(ch.col[n][d]), h.acc[d], use);
    h.t = _mm256_mask_mov_ps(_mm256_mask_mov_ps(h.t, fin, negate(h.t)), use, next);
    h.last = _mm256_mask_mov_epi32(h.last, use, _mm256_set1_epi32(ch.k1[n]));
}

// Blends the chunk into the G half rows hrs[0..G) side by side (each half row's entries in depth order;
// G independent chains hide the latency of one), their state at trans / last / acc + 8 hr. Clears the
// bits of the half rows whose pixels have all finished in halves_open.
template <int D, int G>
inline void fwd_half_rows(const FwdChunk<D>& ch, const int* hrs, int ty0, float* trans, int32_t* last, float* acc,
                          uint32_t& halves_open) {
    HalfRow<D> h[G];
    float y_centre[G];
    uint32_t left[G];  // the entries still to blend, one bit each
    bool all_left = true;
#pragma GCC unroll 4
    for (int g = 0; g < G; ++g) {
        const int o = 8 * hrs[g];
        h[g].t = _mm256_load_ps(trans + o);
        h[g].last = _mm256_load_si256((const __m256i*)(last + o));
        for (int d = 0; d < D; ++d) h[g].acc[d] = _mm256_load_ps(acc + d * TILE_PIX + o);
        y_centre[g] = (float)(ty0 + hrs[g] / 2) + 0.5f;
        left[g] = ch.entries[hrs[g]];
    }
    while (all_left) {
#pragma GCC unroll 4
        for (int g = 0; g < G; ++g) {
            fwd_blend<D>(ch, hrs[g], __builtin_ctz(left[g]), y_centre[g], h[g]);
            left[g] &= left[g] - 1;
            all_left = all_left && left[g] != 0;
        }
    }
#pragma GCC unroll 4
    for (int g = 0; g < G; ++g) {
        for (; left[g]; left[g] &= left[g] - 1) fwd_blend<D>(ch, hrs[g], __builtin_ctz(left[g]), y_centre[g], h[g]);
        const int o = 8 * hrs[g];
        _mm256_store_ps(trans + o, h[g].t);
        _mm256_store_si256((__m256i*)(last + o), h[g].last);
        for (int d = 0; d < D; ++d) _mm256_store_ps(acc + d * TILE_PIX + o, h[g].acc[d]);
        if (!_mm256_cmp_ps_mask(h[g].t, _mm256_setzero_ps(), _CMP_GT_OQ)) halves_open &= ~(1u << hrs[g]);
    }
}

// Forward of one tile (entries [start, end) of tile_list; the next tile's end at next_end) into trans / last /
// acc (initialised by the caller as the portable kernel does).
template <int D>
void fwd_tile(const RasterArgs<float>& a, const TileBox& tb, int64_t start, int64_t end, int64_t next_end,
              float* trans, int32_t* last, float* acc) {
    FwdChunk<D> ch;
    uint32_t halves_open = 0;
    for (int hr = 0; hr < HALF_ROWS; ++hr)
        if (_mm256_cmp_ps_mask(_mm256_load_ps(trans + 8 * hr), _mm256_setzero_ps(), _CMP_GT_OQ)) halves_open |= 1u << hr;
    for (int i = 0; i < FWD_CHUNK && start + i < end; ++i)
        _mm_prefetch((const char*)&a.splats[a.tile_list[start + i]], _MM_HINT_T0);
    for (int64_t i = end; i < std::min(end + FWD_CHUNK, next_end); ++i)  // the next tile's first (likely next)
        _mm_prefetch((const char*)&a.splats[a.tile_list[i]], _MM_HINT_T1);
    for (int64_t i0 = start; i0 < end && halves_open; i0 += FWD_CHUNK) {
        fwd_prepare<D>(a, tb, start, i0, std::min(end, i0 + FWD_CHUNK), end, halves_open, ch);
        int active[HALF_ROWS], n_active = 0;
        for (int hr = 0; hr < HALF_ROWS; ++hr)
            if (ch.entries[hr]) active[n_active++] = hr;  // (closed half rows have no entries)
        int g = 0;
        for (; g + 4 <= n_active; g += 4) fwd_half_rows<D, 4>(ch, active + g, tb.ty0, trans, last, acc, halves_open);
        switch (n_active - g) {
            case 3: fwd_half_rows<D, 3>(ch, active + g, tb.ty0, trans, last, acc, halves_open); break;
            case 2: fwd_half_rows<D, 2>(ch, active + g, tb.ty0, trans, last, acc, halves_open); break;
            case 1: fwd_half_rows<D, 1>(ch, active + g, tb.ty0, trans, last, acc, halves_open); break;
            default: break;
        }
    }
}

// An entry's lane sums over its rows in a tile (LaneSums of raster.cpp without absgrad) in registers:
// columns 0-7 in [0], 8-15 in [1].
template <int D> struct BwdSums {
    __m256 u[2], u_dy[2], u_dy2[2], col[D][2];
};

// Adds a row vector's terms (8 lanes from tile column b) to the sums of its columns: per column the same
// additions in the same order as the portable loop's per-column sums. w and u are the vector's lanes; the
// colour terms w dC[d] take dC from the row's pixels (dC_row = dC + row start).
template <int D>
inline void bwd_add_sums(int b, __m256 w, __m256 u, float dy, float dy2, const float* dC_row, BwdSums<D>& S) {
    const __m256 vdy = splat(dy), vdy2 = splat(dy2);
    if (b == 0 || b == 8) {  // the vector is one half
        const int h = b / 8;
        S.u[h] = _mm256_add_ps(S.u[h], u);
        S.u_dy[h] = _mm256_fmadd_ps(u, vdy, S.u_dy[h]);
        S.u_dy2[h] = _mm256_fmadd_ps(u, vdy2, S.u_dy2[h]);
        for (int d = 0; d < D; ++d) S.col[d][h] = _mm256_fmadd_ps(w, _mm256_load_ps(dC_row + d * TILE_PIX + b), S.col[d][h]);
        return;
    }
    // rotate lane i to column (b + i) mod 8: columns b..7 of half 0, then 0..b-1 of half 1
    const __m256i rotate = _mm256_and_si256(_mm256_sub_epi32(_mm256_set_epi32(7, 6, 5, 4, 3, 2, 1, 0), _mm256_set1_epi32(b)),
                                            _mm256_set1_epi32(7));
    const __m256 ru = _mm256_permutexvar_ps(rotate, u), rw = _mm256_permutexvar_ps(rotate, w);
    const __mmask8 in_half[2] = {(__mmask8)(0xFFu << b), (__mmask8)~(0xFFu << b)};
    for (int h = 0; h < 2; ++h) {
        const __mmask8 m = in_half[h];
        S.u[h] = _mm256_mask_add_ps(S.u[h], m, S.u[h], ru);
        S.u_dy[h] = _mm256_mask3_fmadd_ps(ru, vdy, S.u_dy[h], m);
        S.u_dy2[h] = _mm256_mask3_fmadd_ps(ru, vdy2, S.u_dy2[h], m);
        for (int d = 0; d < D; ++d)
            S.col[d][h] = _mm256_mask3_fmadd_ps(rw, _mm256_load_ps(dC_row + d * TILE_PIX + 8 * h), S.col[d][h], m);
    }
}

// Backward of one row vector: 8 lanes from tile column b of the row starting at pixel index r (as bwd_row
// of raster.cpp without absgrad), masked to `span`; adds to the entry's lane sums S.
template <int D>
inline void bwd_vector(int r, int b, __mmask8 span, float dy, float cdy, float dy2, float op, int32_t k,
                       const float* qa, const float* qb, const float* col, float* trans, const float* tail,
                       const int32_t* last, const float* dC, float* behind, BwdSums<D>& S) {
    const __m256 zero = _mm256_setzero_ps(), one = splat(1.0f);
    const __m256 alpha_min = splat((float)ALPHA_MIN), alpha_max = splat(0.999f);
    const int p = r + b;
    __mmask8 ok = _mm256_mask_cmpgt_epi32_mask(span, _mm256_loadu_si256((const __m256i*)(last + p)), _mm256_set1_epi32(k));
    if (!ok) return;  // every pixel of the vector stopped before this entry
    const __m256 sigma = _mm256_add_ps(_mm256_fmadd_ps(splat(dy), _mm256_loadu_ps(qb + b), _mm256_loadu_ps(qa + b)), splat(cdy));
    const __m256 ex = exp8(negate(sigma));
    const __m256 vis = _mm256_mul_ps(splat(op), ex);
    const __m256 alpha = _mm256_min_ps(vis, alpha_max);
    ok = _mm256_mask_cmp_ps_mask(ok, sigma, zero, _CMP_GE_OQ);
    ok = _mm256_mask_cmp_ps_mask(ok, alpha, alpha_min, _CMP_GE_OQ);
    const __m256 ra = _mm256_div_ps(one, _mm256_sub_ps(one, alpha));
    const __m256 t_front = _mm256_mul_ps(_mm256_loadu_ps(trans + p), ra);
    const __m256 w = _mm256_maskz_mul_ps(ok, alpha, t_front);
    const __m256 tl = _mm256_loadu_ps(tail + p);
    __m256 v_alpha;
    for (int d = 0; d < D; ++d) {
        const __m256 dc = _mm256_loadu_ps(dC + d * TILE_PIX + p);
        const __m256 bh = _mm256_loadu_ps(behind + d * TILE_PIX + p);
        const __m256 c = splat(col[d]);
        const __m256 term = _mm256_fmsub_ps(c, t_front, _mm256_mul_ps(bh, ra));
        // tail ra + sum_d term_d dC_d, contracted as gcc contracts the portable loop
        v_alpha = d == 0 ? _mm256_fmadd_ps(tl, ra, _mm256_mul_ps(term, dc)) : _mm256_fmadd_ps(term, dc, v_alpha);
        _mm256_mask_storeu_ps(behind + d * TILE_PIX + p, ok, _mm256_fmadd_ps(c, w, bh));
    }
    _mm256_mask_storeu_ps(trans + p, ok, t_front);
    const __mmask8 grad = _mm256_mask_cmp_ps_mask(ok, vis, alpha_max, _CMP_LE_OQ);
    const __m256 u = _mm256_maskz_mul_ps(grad, ex, v_alpha);
    bwd_add_sums<D>(b, w, u, dy, dy2, dC + r, S);
}

// Backward of one entry (tile_list position k from the tile's first) over its rows in a tile (bwd_row of
// raster.cpp without absgrad): a row of at most 8 pixels is one vector from its first pixel (at most
// column 8), a wider one two; rows whose pixels all stopped before k (row_max_last) are skipped. Updates
// trans and behind and leaves the entry's lane sums in L (col, u, u_dy, u_dy2); false if no row is left.
template <int D>
inline bool bwd_entry(const Splat<float>& sp, const TileBox& tb, int bx0, int bx1, int by0, int by1, int32_t k,
                      const int* row_max_last, float* trans, const float* tail, const int32_t* last, const float* dC,
                      float* behind, LaneSums<float, D>& L) {
    alignas(32) uint16_t spans[TILE];
    uint32_t rows = row_span_masks(sp, tb, bx0, bx1, by0, by1, spans);
    for (uint32_t left = rows; left; left &= left - 1) {
        const int r = __builtin_ctz(left);
        if (k >= row_max_last[r]) rows &= ~(1u << r);
    }
    if (!rows) return false;
    alignas(32) float qa[TILE], qb[TILE];
    row_quadratic(sp.mx, sp.ca, sp.cb, lane_centres(tb.tx0), qa, qb);
    row_quadratic(sp.mx, sp.ca, sp.cb, lane_centres(tb.tx0 + 8), qa + 8, qb + 8);
    BwdSums<D> S;
    for (int h = 0; h < 2; ++h) {
        S.u[h] = S.u_dy[h] = S.u_dy2[h] = _mm256_setzero_ps();
        for (int d = 0; d < D; ++d) S.col[d][h] = _mm256_setzero_ps();
    }
    for (; rows; rows &= rows - 1) {
        const int ry = __builtin_ctz(rows);
        const uint32_t span = spans[ry];
        const int lo = __builtin_ctz(span), hi = 32 - __builtin_clz(span);
        const float dy = sp.my - ((float)(tb.ty0 + ry) + 0.5f);
        const float cdy = 0.5f * sp.cc * dy * dy, dy2 = dy * dy;
        const int b = hi - lo <= 8 ? std::min(lo, TILE - 8) : 0;
        bwd_vector<D>(ry * TILE, b, (__mmask8)(span >> b), dy, cdy, dy2, sp.op, k, qa, qb, sp.col, trans, tail, last,
                      dC, behind, S);
        if (hi - lo > 8)
            bwd_vector<D>(ry * TILE, 8, (__mmask8)(span >> 8), dy, cdy, dy2, sp.op, k, qa, qb, sp.col, trans, tail,
                          last, dC, behind, S);
    }
    for (int h = 0; h < 2; ++h) {
        _mm256_store_ps(L.u + 8 * h, S.u[h]);
        _mm256_store_ps(L.u_dy + 8 * h, S.u_dy[h]);
        _mm256_store_ps(L.u_dy2 + 8 * h, S.u_dy2[h]);
        for (int d = 0; d < D; ++d) _mm256_store_ps(L.col + d * TILE + 8 * h, S.col[d][h]);
    }
    return true;
}

}  // namespace avx512
}  // namespace edgs
#endif
