// Float projection + SH for 8 Gaussians at once (AVX2 256-bit lanes, one Gaussian per lane), forward and
// backward: the shared maths of project.h instantiated for the lane type V, with project_one's early
// returns turned into a visibility mask and the backward's branches into selects (V's hooks min_of, max_of,
// sqrt_of, ceil_of, select, add_where, where, where_else below). Invisible lanes compute garbage
// (-fno-trapping-math) that selects drop and no store writes. AoS rows move in and out through 8x8
// transposes.
// Built where the compiler targets AVX2 + FMA unless EDGS_SCALAR_PROJECTION is defined (the scalar path).
#pragma once
#include <vector>

#include "project.h"

#if defined(__AVX2__) && defined(__FMA__) && !defined(EDGS_SCALAR_PROJECTION)
#define EDGS_PROJECTION_LANES 1
#include <immintrin.h>

namespace edgs {
namespace lanes {

constexpr int L = 8;  // Gaussians per block

// A lane mask: all bits set where true (a comparison result).
struct Mask {
    __m256 m;
    Mask operator&(Mask o) const { return {_mm256_and_ps(m, o.m)}; }
    Mask operator|(Mask o) const { return {_mm256_or_ps(m, o.m)}; }
    Mask operator!() const { return {_mm256_xor_ps(m, _mm256_castsi256_ps(_mm256_set1_epi32(-1)))}; }
    int bits() const { return _mm256_movemask_ps(m); }
};

// 8 floats, one per Gaussian, with the scalar operators (GCC vector arithmetic: the same roundings and
// FMA contractions as the scalar code's expressions).
struct V {
    __m256 v;
    V() = default;
    V(__m256 x) : v(x) {}
    V(float s) : v(_mm256_set1_ps(s)) {}
    V& operator+=(V o) { v = v + o.v; return *this; }
    V& operator-=(V o) { v = v - o.v; return *this; }
    V operator-() const { return {-v}; }
};
inline V operator+(V a, V b) { return {a.v + b.v}; }
inline V operator-(V a, V b) { return {a.v - b.v}; }
inline V operator*(V a, V b) { return {a.v * b.v}; }
inline V operator/(V a, V b) { return {a.v / b.v}; }
inline Mask operator<(V a, V b) { return {_mm256_cmp_ps(a.v, b.v, _CMP_LT_OQ)}; }
inline Mask operator<=(V a, V b) { return {_mm256_cmp_ps(a.v, b.v, _CMP_LE_OQ)}; }
inline Mask operator>(V a, V b) { return {_mm256_cmp_ps(a.v, b.v, _CMP_GT_OQ)}; }
inline Mask operator>=(V a, V b) { return {_mm256_cmp_ps(a.v, b.v, _CMP_GE_OQ)}; }
// project.h's hooks for V. std::min(a, b) = b < a ? b : a and std::max(a, b) = a < b ? b : a, NaN and
// signed zeros included.
EDGS_INLINE V min_of(V a, V b) { return {_mm256_min_ps(b.v, a.v)}; }
EDGS_INLINE V max_of(V a, V b) { return {_mm256_max_ps(b.v, a.v)}; }
EDGS_INLINE V sqrt_of(V a) { return {_mm256_sqrt_ps(a.v)}; }
EDGS_INLINE V ceil_of(V a) { return {_mm256_round_ps(a.v, _MM_FROUND_TO_POS_INF | _MM_FROUND_NO_EXC)}; }
EDGS_INLINE V select(Mask m, V a, V b) { return {_mm256_blendv_ps(b.v, a.v, m.m)}; }
template <typename F> EDGS_INLINE void add_where(Mask m, V& acc, F term_fn) { acc = select(m, acc + term_fn(), acc); }
template <typename F> EDGS_INLINE void where(Mask m, F body) { body(m); }
template <typename F, typename G> EDGS_INLINE void where_else(Mask m, F then_body, G else_body) {
    then_body(m);
    else_body(!m);
}

}  // namespace lanes

template <> struct LaneTypes<lanes::V> {
    using Mask = lanes::Mask;
    using Radius = lanes::V;  // float radii (the integer cast comes at the store)
};

namespace lanes {

inline __m256i first_n(int n) { return _mm256_cmpgt_epi32(_mm256_set1_epi32(n), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7)); }

inline void transpose8(__m256 r[8]) {
    __m256 t[8], s[8];
    for (int i = 0; i < 4; ++i) {
        t[2 * i] = _mm256_unpacklo_ps(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm256_unpackhi_ps(r[2 * i], r[2 * i + 1]);
    }
    for (int h = 0; h < 2; ++h) {  // rows 0-3, then 4-7
        s[4 * h + 0] = _mm256_shuffle_ps(t[4 * h], t[4 * h + 2], _MM_SHUFFLE(1, 0, 1, 0));
        s[4 * h + 1] = _mm256_shuffle_ps(t[4 * h], t[4 * h + 2], _MM_SHUFFLE(3, 2, 3, 2));
        s[4 * h + 2] = _mm256_shuffle_ps(t[4 * h + 1], t[4 * h + 3], _MM_SHUFFLE(1, 0, 1, 0));
        s[4 * h + 3] = _mm256_shuffle_ps(t[4 * h + 1], t[4 * h + 3], _MM_SHUFFLE(3, 2, 3, 2));
    }
    for (int i = 0; i < 4; ++i) {
        r[i] = _mm256_permute2f128_ps(s[i], s[4 + i], 0x20);
        r[4 + i] = _mm256_permute2f128_ps(s[i], s[4 + i], 0x31);
    }
}

// out[j] (lane l) = rows[l][j] for j < len: 8 rows of `len` floats into len lane vectors.
inline void load_rows(const float* const rows[L], int len, V* out) {
    for (int j0 = 0; j0 < len; j0 += 8) {
        __m256 r[8];
        const int n = std::min(8, len - j0);
        const __m256i m = first_n(n);
        for (int l = 0; l < L; ++l) r[l] = n == 8 ? _mm256_loadu_ps(rows[l] + j0) : _mm256_maskload_ps(rows[l] + j0, m);
        transpose8(r);
        // register moves (a loop to n would become a memcpy of 8-byte words)
        for (int j = 0; j < 8; ++j)
            if (j < n) out[j0 + j].v = r[j];
    }
}

// rows[l][j] = in[j] (lane l) for j < len: the inverse of load_rows.
inline void store_rows(float* const rows[L], int len, const V* in) {
    for (int j0 = 0; j0 < len; j0 += 8) {
        __m256 r[8];
        const int n = std::min(8, len - j0);
        const __m256i m = first_n(n);
        for (int j = 0; j < 8; ++j) r[j] = j < n ? in[j0 + j].v : _mm256_setzero_ps();
        transpose8(r);
        for (int l = 0; l < L; ++l) {
            if (n == 8) _mm256_storeu_ps(rows[l] + j0, r[l]);
            else _mm256_maskstore_ps(rows[l] + j0, m, r[l]);
        }
    }
}

// Row pointers of the block of 8 Gaussians (or entries) starting at `first`, rows of `stride` floats.
template <typename P> inline void row_ptrs(P* base, int64_t first, int64_t stride, P* rows[L]) {
    for (int l = 0; l < L; ++l) rows[l] = base + (first + l) * stride;
}

inline void load_block(const float* base, int64_t first, int n, V* out) {
    const float* rows[L];
    row_ptrs(base, first, n, rows);
    load_rows(rows, n, out);
}

inline void store_block(float* base, int64_t first, int n, const V* in) {
    float* rows[L];
    row_ptrs(base, first, n, rows);
    store_rows(rows, n, in);
}

// The per-Gaussian inputs of a block.
struct GaussiansV {
    V mean[3], quat[4], scale[3], opacity;
    void load(const ProjectArgs<float>& a, int64_t g0) {
        load_block(a.means, g0, 3, mean);
        load_block(a.quats, g0, 4, quat);
        load_block(a.scales, g0, 3, scale);
        opacity = _mm256_loadu_ps(a.opacities + g0);
    }
};

using ProjectedV = Projected<V>;  // Projected<float> of 8 Gaussians; `visible` is project_one's result as a mask

// extent_sigmas per visible lane, with the scalar libm log (0 elsewhere).
inline V extend_of(V opac_eff, Mask visible) {
    alignas(32) float o[L], e[L];
    _mm256_store_ps(o, opac_eff.v);
    const int bits = visible.bits();
    for (int l = 0; l < L; ++l) e[l] = (bits >> l & 1) ? extent_sigmas(o[l]) : 0.0f;
    return _mm256_load_ps(e);
}

// project_one with its early returns as the mask o.visible.
inline void project_lanes(const Camera<float>& cam, const GaussiansV& gs, float eps2d, float near_plane,
                          float far_plane, float radius_clip, bool antialiased, ProjectedV& o) {
    o.visible = gs.opacity >= V((float)ALPHA_MIN);
    world_to_camera(cam, gs.mean, o.p);
    V z = o.p[2];
    o.visible = o.visible & (z >= near_plane) & (z <= far_plane);
    if (!o.visible.bits()) return;
    covariance_in_camera(cam, gs.quat, gs.scale, o);
    screen_covariance(cam, eps2d, o);
    o.visible = o.visible & (o.det > 0.0f);
    opacity_and_conic(gs.opacity, antialiased, o);
    o.visible = o.visible & (o.opac_eff >= (float)ALPHA_MIN);
    V extent = extend_of(o.opac_eff, o.visible);
    o.rx = radius_of(extent, o.S[0][0]);
    o.ry = radius_of(extent, o.S[1][1]);
    o.visible = o.visible & !within_clip(o.rx, o.ry, radius_clip);
    o.visible = o.visible & !off_screen(cam, o.mean2d, o.rx, o.ry);
}

// The SH coefficients of a block in lane space: index 3 k + ch (band k, channel ch), k < nb; band 0 (and
// every band without ShRest) from `sh` (camera c's with a camera stride), bands 1.. from ShRest.
struct ShRowsV {
    int len_a = 0, len_b = 0;  // lane-space entries from sh, from ShRest (at index len_a)
    const float* src_a[L];
    const float* src_b[L];
    void point(const ProjectArgs<float>& a, int c, int64_t g0) {
        len_a = a.rest.coef ? 3 : 3 * a.nb;
        len_b = a.rest.coef ? 3 * (a.nb - 1) : 0;
        row_ptrs(a.sh + c * a.sh_cam_stride, g0, (int64_t)a.K * 3, src_a);
        if (len_b) row_ptrs(a.rest.coef, g0, (int64_t)a.rest.K * 3, src_b);
    }
    void load(V* coef) const {
        load_rows(src_a, len_a, coef);
        if (len_b) load_rows(src_b, len_b, coef + len_a);
    }
};

// Band k's coefficient of channel ch in lane space.
struct LaneCoef {
    const V* coef;
    EDGS_INLINE V operator()(int k, int ch) const { return coef[3 * k + ch]; }
};

inline V radius_bits(V r) { return _mm256_castsi256_ps(_mm256_cvttps_epi32(r.v)); }  // (int) r, as float bits

// Forward of the 8 Gaussians g0 .. g0 + 7 in every camera: project_fwd's outputs, zeros where invisible.
inline void project_fwd_block(const ProjectArgs<float>& a, const ProjectOut<float>& out, int64_t g0) {
    GaussiansV gs;
    gs.load(a, g0);
    V coef[48];
    int coef_camera = -1;  // whose coefficients `coef` holds
    for (int c = 0; c < a.C; ++c) {
        const Camera<float>& cam = a.cams[c];
        const int64_t e0 = (int64_t)c * a.N + g0;
        ProjectedV o;
        project_lanes(cam, gs, a.eps2d, a.near_plane, a.far_plane, a.radius_clip, a.antialiased, o);
        const Mask vis = o.visible;
        const V zero = 0.0f;
        const bool any = vis.bits() != 0;
        V radii[2] = {any ? select(vis, radius_bits(o.rx), zero) : zero, any ? select(vis, radius_bits(o.ry), zero) : zero};
        store_block(reinterpret_cast<float*>(out.radii), e0, 2, radii);
        V m2d[2] = {any ? select(vis, o.mean2d[0], zero) : zero, any ? select(vis, o.mean2d[1], zero) : zero};
        store_block(out.means2d, e0, 2, m2d);
        _mm256_storeu_ps(out.depths + e0, any ? select(vis, o.p[2], zero).v : zero.v);
        V con[3];
        for (int i = 0; i < 3; ++i) con[i] = any ? select(vis, o.conic[i], zero) : zero;
        store_block(out.conics, e0, 3, con);
        _mm256_storeu_ps(out.opac_eff + e0, any ? select(vis, o.opac_eff, zero).v : zero.v);
        if (!out.colors) continue;
        V col[3] = {zero, zero, zero};
        if (any) {
            const int want = a.sh_cam_stride ? c : 0;
            if (coef_camera != want) {
                ShRowsV rows;
                rows.point(a, want, g0);
                rows.load(coef);
                coef_camera = want;
            }
            sh_colors(a.sh_degree, a.nb, ViewDir<V>(cam, gs.mean), LaneCoef{coef}, col);
            for (int i = 0; i < 3; ++i) col[i] = select(vis, col[i], zero);
        }
        store_block(out.colors, e0, 3, col);
    }
}

// The gradient sums of a block over the cameras; SH ones in lane space (index 3 k + ch).
struct GradsV {
    V mean[3] = {0.0f, 0.0f, 0.0f}, quat[4] = {0.0f, 0.0f, 0.0f, 0.0f}, scale[3] = {0.0f, 0.0f, 0.0f}, opacity = 0.0f;
    V coef[48];
    void add(Mask m, V& acc, V v) { acc = select(m, acc + v, acc); }
};

// The SH part of the backward for one camera: colour gradients -> coefficients and the mean.
inline void sh_bwd_lanes(const ProjectArgs<float>& a, const ViewDir<V>& dir, const V* coef, const V vcol[3], Mask vis,
                         GradsV& g) {
    sh_vjp(a.sh_degree, a.nb, dir, LaneCoef{coef}, vcol, vis, [&](int k, int ch) EDGS_LAMBDA -> V& { return g.coef[3 * k + ch]; },
           g.mean);
}

// The geometry part of the backward for one camera: project.h's geometry_vjp on the block's inputs.
inline void geometry_bwd_lanes(const ProjectArgs<float>& a, const ProjectGrads<float>& gr, const Camera<float>& cam,
                               const GaussiansV& gs, const ProjectedV& o, int64_t e0, Mask vis, GradsV& g) {
    V vcon[3], vm2d[2];
    load_block(gr.v_conics, e0, 3, vcon);
    load_block(gr.v_means2d, e0, 2, vm2d);
    const V v_depth = _mm256_loadu_ps(gr.v_depths + e0), vo_eff = _mm256_loadu_ps(gr.v_opac_eff + e0);
    geometry_vjp(cam, o, gs.scale, gs.opacity, a.antialiased, vm2d, v_depth, vcon, vo_eff, vis, g.mean, g.scale, g.quat,
                 g.opacity);
}

// rows[l][from .. to) = 0
inline void zero_rows(float* const rows[L], int from, int to) {
    for (int l = 0; l < L; ++l) std::fill(rows[l] + from, rows[l] + to, 0.0f);
}

constexpr int MAX_STREAMED_ROW = 64;  // floats per SH gradient row that store_sh_rows streams

// The SH gradient rows of a block, contiguous from `dst` (row l at dst + l * row_len): lane-space
// entries 0 .. len - 1 of `in`, then zeros to the end of the row. Assembled in L1 and written with
// non-temporal stores where dst is 32-byte aligned (no read for ownership of lines nothing reads
// soon: the caller fences, see for_each_gaussian).
inline void store_sh_rows(float* dst, int row_len, int len, const V* in) {
    float* rows[L];
    if (row_len > MAX_STREAMED_ROW || reinterpret_cast<uintptr_t>(dst) % 32) {
        row_ptrs(dst, 0, row_len, rows);
        store_rows(rows, len, in);
        zero_rows(rows, len, row_len);
        return;
    }
    alignas(32) float buf[L * MAX_STREAMED_ROW + 8];
    row_ptrs(buf, 0, row_len, rows);
    zero_rows(rows, len, row_len);
    store_rows(rows, len, in);
    for (int i = 0; i < row_len; ++i) _mm256_stream_ps(dst + 8 * i, _mm256_load_ps(buf + 8 * i));
}

// Backward of the 8 Gaussians g0 .. g0 + 7: every gradient row of them written (zeros where invisible).
inline void project_bwd_block(const ProjectArgs<float>& a, const ProjectGrads<float>& gr, int64_t g0) {
    GaussiansV gs;
    gs.load(a, g0);
    GradsV g;
    ShRowsV rows;
    rows.point(a, 0, g0);
    for (int i = 0; i < rows.len_a + rows.len_b; ++i) g.coef[i] = 0.0f;
    const bool use_sh = gr.v_colors && a.sh && gr.g_sh;
    V coef[48];
    int coef_camera = -1;
    // band-0 rows (every band without ShRest) of camera c's gradient: written after camera c with
    // per-camera SH, after the last camera otherwise
    auto store_sh_a = [&](int c) {
        store_sh_rows(gr.g_sh + c * a.sh_cam_stride + g0 * (int64_t)a.K * 3, a.K * 3, rows.len_a, g.coef);
        for (int i = 0; i < rows.len_a; ++i) g.coef[i] = 0.0f;
    };
    for (int c = 0; c < a.C; ++c) {
        const int64_t e0 = (int64_t)c * a.N + g0;
        V rr[2];
        load_block(reinterpret_cast<const float*>(gr.radii), e0, 2, rr);
        const __m256i zero_i = _mm256_setzero_si256();
        Mask vis = {_mm256_castsi256_ps(_mm256_or_si256(_mm256_cmpgt_epi32(_mm256_castps_si256(rr[0].v), zero_i),
                                                          _mm256_cmpgt_epi32(_mm256_castps_si256(rr[1].v), zero_i)))};
        const Camera<float>& cam = a.cams[c];
        ProjectedV o;
        if (vis.bits()) project_lanes(cam, gs, a.eps2d, a.near_plane, a.far_plane, a.radius_clip, a.antialiased, o);
        if (vis.bits()) vis = vis & o.visible;
        if (vis.bits()) {
            if (use_sh) {
                const int want = a.sh_cam_stride ? c : 0;
                if (coef_camera != want) {
                    ShRowsV src;
                    src.point(a, want, g0);
                    src.load(coef);
                    coef_camera = want;
                }
                V vcol[3];
                load_block(gr.v_colors, e0, 3, vcol);
                sh_bwd_lanes(a, ViewDir<V>(cam, gs.mean), coef, vcol, vis, g);
            }
            geometry_bwd_lanes(a, gr, cam, gs, o, e0, vis, g);
        }
        if (gr.g_sh && a.sh_cam_stride) store_sh_a(c);
    }
    if (gr.g_sh && !a.sh_cam_stride) store_sh_a(0);
    if (a.rest.grad) store_sh_rows(a.rest.grad + g0 * (int64_t)a.rest.K * 3, a.rest.K * 3, rows.len_b, g.coef + rows.len_a);
    store_block(gr.g_means, g0, 3, g.mean);
    store_block(gr.g_quats, g0, 4, g.quat);
    store_block(gr.g_scales, g0, 3, g.scale);
    _mm256_storeu_ps(gr.g_opacities + g0, g.opacity.v);
}

// ------------------------------------------------------------------------------------------
// The last N % 8 Gaussians: run as a block of 8 on padded copies (padding lanes have opacity 0: culled),
// so that every Gaussian goes through the same lane arithmetic whatever its index and N (lazy pruning
// compares runs with and without inert rows bit for bit).
// ------------------------------------------------------------------------------------------

// rows first .. first + n - 1 of `cameras` arrays of rows (`row` floats each, camera c's at c * cam_stride)
// into a zeroed block of 8 rows per camera.
template <typename T>
std::vector<T> padded_rows(const T* src, int64_t first, int n, int64_t row, int cameras, int64_t cam_stride) {
    std::vector<T> out((size_t)cameras * L * row, T(0));
    if (!src) return out;
    for (int c = 0; c < cameras; ++c)
        std::copy(src + c * cam_stride + first * row, src + c * cam_stride + (first + n) * row, out.begin() + (size_t)c * L * row);
    return out;
}

// The inverse: the first n of each camera's 8 rows back to rows first .. first + n - 1.
template <typename T>
void unpad_rows(const std::vector<T>& block, T* dst, int64_t first, int n, int64_t row, int cameras, int64_t cam_stride) {
    if (!dst) return;
    for (int c = 0; c < cameras; ++c)
        std::copy(block.begin() + (size_t)c * L * row, block.begin() + (size_t)c * L * row + n * row,
                  dst + c * cam_stride + first * row);
}

// The inputs of Gaussians g0 .. g0 + n - 1 as a whole block (N = 8) and the ProjectArgs reading them.
struct PaddedInputs {
    std::vector<float> means, quats, scales, opacities, sh, rest;
    ProjectArgs<float> args;
    PaddedInputs(const ProjectArgs<float>& a, int64_t g0, int n) : args(a) {
        const int sh_cams = a.sh_cam_stride ? a.C : 1;
        means = padded_rows(a.means, g0, n, 3, 1, 0);
        quats = padded_rows(a.quats, g0, n, 4, 1, 0);
        scales = padded_rows(a.scales, g0, n, 3, 1, 0);
        opacities = padded_rows(a.opacities, g0, n, 1, 1, 0);  // 0 in the padding: culled
        sh = padded_rows(a.sh, g0, n, (int64_t)a.K * 3, sh_cams, a.sh_cam_stride);
        rest = padded_rows(a.rest.coef, g0, n, (int64_t)a.rest.K * 3, 1, 0);
        args.N = L;
        args.means = means.data(), args.quats = quats.data(), args.scales = scales.data();
        args.opacities = opacities.data();
        args.sh = a.sh ? sh.data() : nullptr;
        args.sh_cam_stride = a.sh_cam_stride ? (int64_t)L * a.K * 3 : 0;
        args.rest.coef = a.rest.coef ? rest.data() : nullptr;
        args.rest.grad = nullptr;
    }
};

inline void project_fwd_tail(const ProjectArgs<float>& a, const ProjectOut<float>& out, int64_t g0, int n) {
    PaddedInputs in(a, g0, n);
    const int C = a.C;
    std::vector<int32_t> radii((size_t)C * L * 2);
    std::vector<float> means2d((size_t)C * L * 2), depths((size_t)C * L), conics((size_t)C * L * 3),
        opac_eff((size_t)C * L), colors((size_t)C * L * 3);
    project_fwd_block(in.args, {radii.data(), means2d.data(), depths.data(), conics.data(), opac_eff.data(),
                                out.colors ? colors.data() : nullptr}, 0);
    const int64_t N = a.N;
    unpad_rows(radii, out.radii, g0, n, 2, C, N * 2);
    unpad_rows(means2d, out.means2d, g0, n, 2, C, N * 2);
    unpad_rows(depths, out.depths, g0, n, 1, C, N);
    unpad_rows(conics, out.conics, g0, n, 3, C, N * 3);
    unpad_rows(opac_eff, out.opac_eff, g0, n, 1, C, N);
    unpad_rows(colors, out.colors, g0, n, 3, C, N * 3);
}

inline void project_bwd_tail(const ProjectArgs<float>& a, const ProjectGrads<float>& gr, int64_t g0, int n) {
    PaddedInputs in(a, g0, n);
    const int C = a.C;
    const int64_t N = a.N, sh_row = (int64_t)a.K * 3, rest_row = (int64_t)a.rest.K * 3;
    const int sh_cams = a.sh_cam_stride ? C : 1;
    std::vector<int32_t> radii = padded_rows(gr.radii, g0, n, 2, C, N * 2);  // 0 in the padding: skipped
    std::vector<float> v_means2d = padded_rows(gr.v_means2d, g0, n, 2, C, N * 2),
                       v_depths = padded_rows(gr.v_depths, g0, n, 1, C, N),
                       v_conics = padded_rows(gr.v_conics, g0, n, 3, C, N * 3),
                       v_opac_eff = padded_rows(gr.v_opac_eff, g0, n, 1, C, N),
                       v_colors = padded_rows(gr.v_colors, g0, n, 3, C, N * 3);
    std::vector<float> g_means(L * 3), g_quats(L * 4), g_scales(L * 3), g_opacities(L),
        g_sh((size_t)sh_cams * L * sh_row), g_rest((size_t)L * rest_row);
    in.args.rest.grad = a.rest.grad ? g_rest.data() : nullptr;
    ProjectGrads<float> local{radii.data(), v_means2d.data(), v_depths.data(), v_conics.data(), v_opac_eff.data(),
                              gr.v_colors ? v_colors.data() : nullptr, g_means.data(), g_quats.data(),
                              g_scales.data(), g_opacities.data(), gr.g_sh ? g_sh.data() : nullptr};
    project_bwd_block(in.args, local, 0);
    unpad_rows(g_means, gr.g_means, g0, n, 3, 1, 0);
    unpad_rows(g_quats, gr.g_quats, g0, n, 4, 1, 0);
    unpad_rows(g_scales, gr.g_scales, g0, n, 3, 1, 0);
    unpad_rows(g_opacities, gr.g_opacities, g0, n, 1, 1, 0);
    unpad_rows(g_sh, gr.g_sh, g0, n, sh_row, sh_cams, a.sh_cam_stride);
    unpad_rows(g_rest, a.rest.grad, g0, n, rest_row, 1, 0);
}

}  // namespace lanes
}  // namespace edgs
#endif
