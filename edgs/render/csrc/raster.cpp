// CPU kernels of edgs.render: fused projection + SH (forward, backward), tile binning,
// tile compositing (forward, backward) and a fused SSIM. Called through ctypes on
// contiguous buffers; every function exists for float (_f32) and double (_f64).
// Parallel over Gaussians or tiles with OpenMP; no atomics: each output element is
// written by exactly one thread in a fixed order, so results are bit-identical on repeat.
// The float compositing loops have AVX-512 versions (composite_avx512.h) where the CPU has it.
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <numeric>
#include <type_traits>
#include <vector>

#include "project.h"
#include "project_lanes.h"  // the float projection 8 Gaussians at a time (where the CPU has AVX2)

namespace edgs {

constexpr int TILE = 16;
constexpr int TILE_PIX = TILE * TILE;
constexpr int MAX_CHANNELS = 64;

// exp for x <= ~88, vectorisable (Cephes-style range reduction + degree-6 polynomial, ~1 ulp).
// Clamped at -80 so that results (and their products with opacities >= 1/255) stay normal
// numbers: denormals would cost ~100 cycles per operation.
inline float exp_vec(float x) {
    x = x > -80.0f ? x : -80.0f;
    float n = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;  // round to nearest (no -ffast-math)
    float r = x - n * 0.693359375f;
    r = r + n * 2.12194440e-4f;
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * r * r + r + 1.0f;
    int32_t bits = ((int32_t)n + 127) << 23;
    float scale;
    std::memcpy(&scale, &bits, sizeof(scale));
    return p * scale;
}
inline double exp_vec(double x) { return std::exp(x); }

// ------------------------------------------------------------------------------------------
// projection + SH
// ------------------------------------------------------------------------------------------
// Forward of Gaussian g in every camera (the scalar path: double, and float without the lanes).
template <typename T> void project_fwd_gaussian(const ProjectArgs<T>& a, const ProjectOut<T>& out, int64_t g) {
    const T* means = a.means;
    const int K = a.K, nb = a.nb;
    const ShRest<T>& rest = a.rest;
    Projected<T> o;
    for (int c = 0; c < a.C; ++c) {
        int64_t e = (int64_t)c * a.N + g;
        project_one(a.cams[c], means + 3 * g, a.quats + 4 * g, a.scales + 3 * g, a.opacities[g], a.eps2d,
                    a.near_plane, a.far_plane, a.radius_clip, a.antialiased, o);
        if (!o.visible) {
            out.radii[2 * e] = out.radii[2 * e + 1] = 0;
            out.means2d[2 * e] = out.means2d[2 * e + 1] = 0;
            out.depths[e] = 0;
            out.conics[3 * e] = out.conics[3 * e + 1] = out.conics[3 * e + 2] = 0;
            out.opac_eff[e] = 0;
            if (out.colors) out.colors[3 * e] = out.colors[3 * e + 1] = out.colors[3 * e + 2] = 0;
            continue;
        }
        out.radii[2 * e] = o.rx;
        out.radii[2 * e + 1] = o.ry;
        out.means2d[2 * e] = o.mean2d[0];
        out.means2d[2 * e + 1] = o.mean2d[1];
        out.depths[e] = o.p[2];
        for (int i = 0; i < 3; ++i) out.conics[3 * e + i] = o.conic[i];
        out.opac_eff[e] = o.opac_eff;
        if (out.colors) {
            const T* coef = a.sh + c * a.sh_cam_stride + g * (int64_t)K * 3;
            const T* rest_coef = rest.coef ? rest.coef + g * (int64_t)rest.K * 3 : nullptr;
            auto coef_of = [&](int k, int ch) EDGS_LAMBDA {
                return (rest_coef && k > 0 ? rest_coef + 3 * (k - 1) : coef + 3 * k)[ch];
            };
            sh_colors(a.sh_degree, nb, ViewDir<T>(a.cams[c], means + 3 * g), coef_of, out.colors + 3 * e);
        }
    }
}

// Backward of Gaussian g over every camera: writes every gradient row of g.
template <typename T> void project_bwd_gaussian(const ProjectArgs<T>& a, const ProjectGrads<T>& gr, int64_t g) {
    const T *means = a.means, *opacities = a.opacities, *sh = a.sh;
    const int K = a.K, C = a.C;
    const int64_t sh_cam_stride = a.sh_cam_stride;
    const ShRest<T>& rest = a.rest;
    T* g_sh = gr.g_sh;
    T gm[3] = {0, 0, 0}, gq[4] = {0, 0, 0, 0}, gs[3] = {0, 0, 0}, go = 0;
    Projected<T> o;
    // every gradient row is written here, so the callers pass uninitialised buffers (edgs_features_v)
    if (g_sh)
        for (int c = 0; c < (sh_cam_stride ? C : 1); ++c)
            std::fill_n(g_sh + c * sh_cam_stride + g * (int64_t)K * 3, (int64_t)K * 3, (T)0);
    if (rest.grad) std::fill_n(rest.grad + g * (int64_t)rest.K * 3, (int64_t)rest.K * 3, (T)0);
    for (int c = 0; c < C; ++c) {
        int64_t e = (int64_t)c * a.N + g;
        if (gr.radii[2 * e] <= 0 && gr.radii[2 * e + 1] <= 0) continue;
        const Camera<T>& cam = a.cams[c];
        project_one(cam, means + 3 * g, a.quats + 4 * g, a.scales + 3 * g, opacities[g], a.eps2d, a.near_plane,
                    a.far_plane, a.radius_clip, a.antialiased, o);
        if (!o.visible) continue;
        if (gr.v_colors && sh) {  // colours (SH) -> direction and coefficients
            const T* coef0 = sh + c * sh_cam_stride + g * (int64_t)K * 3;
            T* gcoef0 = g_sh + c * sh_cam_stride + g * (int64_t)K * 3;
            const T* rest_coef = rest.coef ? rest.coef + g * (int64_t)rest.K * 3 : nullptr;
            T* rest_grad = rest.coef ? rest.grad + g * (int64_t)rest.K * 3 : nullptr;
            auto coef_of = [&](int k, int ch) EDGS_LAMBDA {
                return (rest_coef && k > 0 ? rest_coef + 3 * (k - 1) : coef0 + 3 * k)[ch];
            };
            auto coef_grad = [&](int k, int ch) EDGS_LAMBDA -> T& {
                return (rest_grad && k > 0 ? rest_grad + 3 * (k - 1) : gcoef0 + 3 * k)[ch];
            };
            sh_vjp(a.sh_degree, a.nb, ViewDir<T>(cam, means + 3 * g), coef_of, gr.v_colors + 3 * e, Always{}, coef_grad, gm);
        }
        geometry_vjp(cam, o, a.scales + 3 * g, opacities[g], a.antialiased, gr.v_means2d + 2 * e, gr.v_depths[e],
                     gr.v_conics + 3 * e, gr.v_opac_eff[e], Always{}, gm, gs, gq, go);
    }
    for (int i = 0; i < 3; ++i) gr.g_means[3 * g + i] = gm[i];
    for (int i = 0; i < 4; ++i) gr.g_quats[4 * g + i] = gq[i];
    for (int i = 0; i < 3; ++i) gr.g_scales[3 * g + i] = gs[i];
    gr.g_opacities[g] = go;
}

template <typename T>
ProjectArgs<T> project_args(int N, int C, const T* means, const T* quats, const T* scales, const T* opacities,
                            const T* sh, int K, int sh_degree, int64_t sh_cam_stride, const Camera<T>* cams, T eps2d,
                            T near_plane, T far_plane, T radius_clip, int antialiased, const ShRest<T>& rest) {
    return {N, C, means, quats, scales, opacities, sh, K, sh_degree, (sh_degree + 1) * (sh_degree + 1), sh_cam_stride,
            cams, eps2d, near_plane, far_plane, radius_clip, antialiased != 0, rest};
}

// Runs per_gaussian(g) for every g; with the float lanes instead per_block(g0) for g0 = 0, 8, .. and
// per_tail(g0, n) for the last n = N % 8 (each Gaussian's result independent of the thread count, of N and
// of its index).
template <typename T, typename PerGaussian, typename PerBlock, typename PerTail>
void for_each_gaussian(int64_t N, int nthreads, PerGaussian per_gaussian, PerBlock per_block, PerTail per_tail) {
#if EDGS_PROJECTION_LANES
    if constexpr (std::is_same<T, float>::value) {
        const int64_t blocks = N / lanes::L;
#pragma omp parallel num_threads(nthreads)
        {
#pragma omp for schedule(dynamic, 64) nowait
            for (int64_t b = 0; b <= blocks; ++b) {
                if (b < blocks) per_block(b * lanes::L);
                else if (N % lanes::L) per_tail(b * lanes::L, (int)(N % lanes::L));
            }
            _mm_sfence();  // the blocks' non-temporal stores are visible before the kernel returns
        }
        return;
    }
#endif
    (void)per_block, (void)per_tail;
#pragma omp parallel for schedule(dynamic, 512) num_threads(nthreads)
    for (int64_t g = 0; g < N; ++g) per_gaussian(g);
}

template <typename T>
void project_fwd(int N, int C, const T* means, const T* quats, const T* scales, const T* opacities, const T* sh,
                 int K, int sh_degree, int64_t sh_cam_stride, const T* viewmats, const T* Ks, int width, int height,
                 T eps2d, T near_plane, T far_plane, T radius_clip, int antialiased, int nthreads, int32_t* radii,
                 T* means2d, T* depths, T* conics, T* opac_eff, T* colors, const ShRest<T>& rest = ShRest<T>()) {
    std::vector<Camera<T>> cams(C);
    for (int c = 0; c < C; ++c) cams[c].load(viewmats + 16 * c, Ks + 9 * c, width, height);
    const ProjectArgs<T> a = project_args(N, C, means, quats, scales, opacities, sh, K, sh_degree, sh_cam_stride,
                                          cams.data(), eps2d, near_plane, far_plane, radius_clip, antialiased, rest);
    const ProjectOut<T> out{radii, means2d, depths, conics, opac_eff, colors};
    for_each_gaussian<T>(N, nthreads, [&](int64_t g) { project_fwd_gaussian(a, out, g); },
                         [&](int64_t g0) {
#if EDGS_PROJECTION_LANES
                             if constexpr (std::is_same<T, float>::value) lanes::project_fwd_block(a, out, g0);
#endif
                             (void)g0;
                         },
                         [&](int64_t g0, int n) {
#if EDGS_PROJECTION_LANES
                             if constexpr (std::is_same<T, float>::value) lanes::project_fwd_tail(a, out, g0, n);
#endif
                             (void)g0, (void)n;
                         });
}

template <typename T>
void project_bwd(int N, int C, const T* means, const T* quats, const T* scales, const T* opacities, const T* sh,
                 int K, int sh_degree, int64_t sh_cam_stride, const T* viewmats, const T* Ks, int width, int height,
                 T eps2d, T near_plane, T far_plane, T radius_clip, int antialiased, int nthreads,
                 const int32_t* radii, const T* v_means2d, const T* v_depths, const T* v_conics, const T* v_opac_eff,
                 const T* v_colors, T* g_means, T* g_quats, T* g_scales, T* g_opacities, T* g_sh,
                 const ShRest<T>& rest = ShRest<T>()) {
    std::vector<Camera<T>> cams(C);
    for (int c = 0; c < C; ++c) cams[c].load(viewmats + 16 * c, Ks + 9 * c, width, height);
    const ProjectArgs<T> a = project_args(N, C, means, quats, scales, opacities, sh, K, sh_degree, sh_cam_stride,
                                          cams.data(), eps2d, near_plane, far_plane, radius_clip, antialiased, rest);
    const ProjectGrads<T> gr{radii, v_means2d, v_depths, v_conics, v_opac_eff, v_colors,
                             g_means, g_quats, g_scales, g_opacities, g_sh};
    for_each_gaussian<T>(N, nthreads, [&](int64_t g) { project_bwd_gaussian(a, gr, g); },
                         [&](int64_t g0) {
#if EDGS_PROJECTION_LANES
                             if constexpr (std::is_same<T, float>::value) lanes::project_bwd_block(a, gr, g0);
#endif
                             (void)g0;
                         },
                         [&](int64_t g0, int n) {
#if EDGS_PROJECTION_LANES
                             if constexpr (std::is_same<T, float>::value) lanes::project_bwd_tail(a, gr, g0, n);
#endif
                             (void)g0, (void)n;
                         });
}

}  // namespace edgs

// What the callers may rely on, as bits: 1 = project_bwd writes every row of its gradients and project_fwd
// every radius (no zero-filled buffers needed). Absent in earlier revisions (A/B benchmarks): 0.
extern "C" int edgs_features_v() { return 1; }

namespace edgs {

// Level of sigma below which alpha = o exp(-sigma) >= 1/255, with a safety margin.
template <typename T> inline double sigma_limit(T op) {
    double t = std::log(255.0 * (double)op);
    return t + 0.01 + 1e-3 * std::fabs(t);
}

// Does the ellipse {sigma <= limit} of entry e contain a pixel centre of tile (tx, ty)?
// Minimum of the convex quadratic sigma over the rectangle of the tile's pixel centres:
// 0 if the mean is inside, else the minimum over the four edges. Conservative (limit has a margin).
template <typename T>
inline bool ellipse_hits_tile(const T* means2d, const T* conics, double limit, int64_t e, int tx, int ty, int width,
                              int height) {
    const double mx = means2d[2 * e], my = means2d[2 * e + 1];
    const double a = conics[3 * e], b = conics[3 * e + 1], c = conics[3 * e + 2];
    if (!(a > 0) || !(c > 0)) return true;
    const double x0 = tx * TILE + 0.5 - mx, x1 = std::min(tx * TILE + TILE, width) - 0.5 - mx;
    const double y0 = ty * TILE + 0.5 - my, y1 = std::min(ty * TILE + TILE, height) - 0.5 - my;
    if (x0 <= 0 && 0 <= x1 && y0 <= 0 && 0 <= y1) return true;
    auto sig = [&](double u, double v) { return 0.5 * (a * u * u + c * v * v) + b * u * v; };
    double best = 1e300;
    const double bc = b / c, ba = b / a;
    for (double u : {x0, x1}) {  // vertical edges: minimise over v
        const double v = std::min(std::max(-bc * u, y0), y1);
        best = std::min(best, sig(u, v));
    }
    for (double v : {y0, y1}) {  // horizontal edges: minimise over u
        const double u = std::min(std::max(-ba * v, x0), x1);
        best = std::min(best, sig(u, v));
    }
    return best <= limit;
}

// ------------------------------------------------------------------------------------------
// tile binning: entries (camera, Gaussian) with radii > 0, per-tile lists in depth order
// ------------------------------------------------------------------------------------------
struct TileGrid {
    int width, height, tiles_x, tiles_y;
    int64_t per_camera() const { return (int64_t)tiles_x * tiles_y; }
};

template <typename T>
inline bool tile_rect(const TileGrid& grid, const T* means2d, const int32_t* radii, int64_t e, int& x0, int& x1,
                      int& y0, int& y1) {
    int rx = radii[2 * e], ry = radii[2 * e + 1];
    if (rx <= 0 && ry <= 0) return false;
    T mx = means2d[2 * e], my = means2d[2 * e + 1];
    x0 = std::min(std::max((int)std::floor((mx - rx) / TILE), 0), grid.tiles_x);
    x1 = std::min(std::max((int)std::ceil((mx + rx) / TILE), 0), grid.tiles_x);
    y0 = std::min(std::max((int)std::floor((my - ry) / TILE), 0), grid.tiles_y);
    y1 = std::min(std::max((int)std::ceil((my + ry) / TILE), 0), grid.tiles_y);
    return x1 > x0 && y1 > y0;
}

inline int entry_camera(const int32_t* camera_ids, int64_t e, int64_t n_dense) {
    return camera_ids ? camera_ids[e] : (int)(e / n_dense);
}

// Visible entries sorted by (camera, depth, index) into order; returns their number.
// float: stable LSD radix sort on order-preserving depth bits (3 passes of 11 bits), then a stable
// counting pass on the camera; double: std::sort on (camera, depth, index) so that depths closer
// than a float's precision keep their exact order.
inline uint32_t float_order_bits(float d) {
    uint32_t bits;
    std::memcpy(&bits, &d, sizeof(bits));
    return (bits & 0x80000000u) ? ~bits : (bits | 0x80000000u);
}

template <typename T>
int64_t sort_visible(const TileGrid& grid, int64_t M, int64_t n_dense, const int32_t* camera_ids, const T* means2d,
                     const int32_t* radii, const T* depths, int C, int32_t* order) {
    std::vector<int32_t> vis;
    vis.reserve(M);
    for (int64_t e = 0; e < M; ++e) {
        int x0 = 0, x1 = 0, y0 = 0, y1 = 0;
        if (tile_rect(grid, means2d, radii, e, x0, x1, y0, y1)) vis.push_back((int32_t)e);
    }
    const int64_t n = (int64_t)vis.size();
    if (sizeof(T) == sizeof(double)) {
        std::sort(vis.begin(), vis.end(), [=](int32_t a, int32_t b) {
            const int ca = entry_camera(camera_ids, a, n_dense), cb = entry_camera(camera_ids, b, n_dense);
            if (ca != cb) return ca < cb;
            return depths[a] < depths[b] || (depths[a] == depths[b] && a < b);
        });
        std::copy(vis.begin(), vis.end(), order);
        return n;
    }
    std::vector<uint32_t> key(n), key2(n);
    std::vector<int32_t> tmp(n);
    for (int64_t i = 0; i < n; ++i) key[i] = float_order_bits((float)depths[vis[i]]);
    int32_t* src = vis.data();
    int32_t* dst = tmp.data();
    for (int shift = 0; shift < 32; shift += 11) {
        const int bins = 1 << 11;
        std::vector<int64_t> count(bins + 1, 0);
        for (int64_t i = 0; i < n; ++i) count[((key[i] >> shift) & (bins - 1)) + 1]++;
        for (int b = 0; b < bins; ++b) count[b + 1] += count[b];
        for (int64_t i = 0; i < n; ++i) {
            const int64_t at = count[(key[i] >> shift) & (bins - 1)]++;
            dst[at] = src[i];
            key2[at] = key[i];
        }
        std::swap(src, dst);
        key.swap(key2);
    }
    if (C > 1) {  // stable by camera
        std::vector<int64_t> count(C + 1, 0);
        for (int64_t i = 0; i < n; ++i) count[entry_camera(camera_ids, src[i], n_dense) + 1]++;
        for (int c = 0; c < C; ++c) count[c + 1] += count[c];
        for (int64_t i = 0; i < n; ++i) dst[count[entry_camera(camera_ids, src[i], n_dense)]++] = src[i];
        std::swap(src, dst);
    }
    std::copy(src, src + n, order);
    return n;
}

// Pass 1: visible entries sorted by (camera, depth, index) into order[0..n_vis), per-entry counts of
// the tiles their ellipse reaches, exclusive prefix sums in pos[0..M]. Returns the number of
// intersections. Parallel over entries (each writes its own slot).
template <typename T>
int64_t bin_count(int64_t M, int64_t n_dense, const int32_t* camera_ids, const T* means2d, const int32_t* radii,
                  const T* conics, const T* opacities, const T* depths, int C, int width, int height, int nthreads,
                  int32_t* order, int64_t* pos, uint64_t* hit_masks) {
    TileGrid grid{width, height, (width + TILE - 1) / TILE, (height + TILE - 1) / TILE};
    const int64_t n_vis = sort_visible(grid, M, n_dense, camera_ids, means2d, radii, depths, C, order);
#pragma omp parallel for schedule(dynamic, 1024) num_threads(nthreads)
    for (int64_t i = 0; i < n_vis; ++i) {
        const int32_t e = order[i];
        int x0 = 0, x1 = 0, y0 = 0, y1 = 0;
        tile_rect(grid, means2d, radii, e, x0, x1, y0, y1);
        const double limit = sigma_limit(opacities[e]);
        int64_t n = 0;
        uint64_t mask = 0;
        int bit = 0;
        for (int ty = y0; ty < y1; ++ty)
            for (int tx = x0; tx < x1; ++tx, ++bit) {
                const bool hit = ellipse_hits_tile(means2d, conics, limit, e, tx, ty, width, height);
                n += hit;
                if (hit && bit < 64) mask |= (uint64_t)1 << bit;
            }
        hit_masks[i] = mask;  // only used when the box has <= 64 tiles
        pos[i + 1] = n;
    }
    pos[0] = 0;
    for (int64_t i = 0; i < n_vis; ++i) pos[i + 1] += pos[i];
    for (int64_t i = n_vis; i < M; ++i) pos[i + 1] = pos[n_vis];
    return pos[n_vis];
}

// Pass 2: (tile, entry) pairs in depth order, then a stable counting sort by tile.
// tile_offsets: [C * tiles + 1]; tile_list: [total] entries, depth-ordered within each tile.
template <typename T>
void bin_fill(int64_t M, int64_t n_dense, const int32_t* camera_ids, const T* means2d, const int32_t* radii,
              const T* conics, const T* opacities, int C, int width, int height, int nthreads, const int32_t* order,
              const int64_t* pos, const uint64_t* hit_masks, int64_t* tile_offsets, int32_t* tile_list) {
    TileGrid grid{width, height, (width + TILE - 1) / TILE, (height + TILE - 1) / TILE};
    const int64_t total = pos[M];  // order[i] is meaningful only where pos[i + 1] > pos[i]
    std::vector<int32_t> pair_tile(total);
#pragma omp parallel for schedule(dynamic, 1024) num_threads(nthreads)
    for (int64_t i = 0; i < M; ++i) {
        if (pos[i + 1] == pos[i]) continue;
        const int32_t e = order[i];
        int x0 = 0, x1 = 0, y0 = 0, y1 = 0;
        tile_rect(grid, means2d, radii, e, x0, x1, y0, y1);
        const double limit = sigma_limit(opacities[e]);
        const int64_t base = entry_camera(camera_ids, e, n_dense) * grid.per_camera();
        int64_t k = pos[i];
        const bool use_mask = (int64_t)(x1 - x0) * (y1 - y0) <= 64;
        int bit = 0;
        for (int ty = y0; ty < y1; ++ty)
            for (int tx = x0; tx < x1; ++tx, ++bit)
                if (use_mask ? ((hit_masks[i] >> bit) & 1) != 0
                             : ellipse_hits_tile(means2d, conics, limit, e, tx, ty, width, height))
                    pair_tile[k++] = (int32_t)(base + (int64_t)ty * grid.tiles_x + tx);
    }
    const int64_t n_tiles = (int64_t)C * grid.per_camera();
    std::memset(tile_offsets, 0, sizeof(int64_t) * (n_tiles + 1));
    for (int64_t k = 0; k < total; ++k) tile_offsets[pair_tile[k] + 1] += 1;
    for (int64_t t = 0; t < n_tiles; ++t) tile_offsets[t + 1] += tile_offsets[t];
    std::vector<int64_t> cursor(tile_offsets, tile_offsets + n_tiles);
    for (int64_t i = 0; i < M; ++i) {
        if (pos[i + 1] == pos[i]) continue;
        const int32_t e = order[i];
        for (int64_t k = pos[i]; k < pos[i + 1]; ++k) tile_list[cursor[pair_tile[k]]++] = e;
    }
}

// ------------------------------------------------------------------------------------------
// compositing
// ------------------------------------------------------------------------------------------
template <typename T> struct Splat;

template <typename T> struct RasterArgs {
    int C, D, width, height;
    const int64_t* tile_offsets;
    const int32_t* tile_list;
    const T* means2d;
    const T* conics;
    const T* colors;
    const T* opacities;
    const int32_t* radii;
    const T* backgrounds;  // [C, D] or null
    const Splat<T>* splats = nullptr;  // per-entry records (make_splats), set by raster_fwd / raster_bwd
};

// One entry (camera, Gaussian) as the compositing loops read it, packed in one record (64 bytes
// for float) so that each (entry, tile) pair touches one cache line instead of one per input array;
// limit = sigma_limit(op) is computed once per entry instead of once per tile.
template <typename T> struct Splat {
    T mx, my, ca, cb, cc, op;
    double limit;
    int32_t px0, px1, py0, py1;  // pixel box of the radii (+1 pixel), before clipping to a tile
    T col[4];                    // the first min(D, 4) channels
};

// Records of the entries that tile_list refers to (index = entry); the others stay unset.
template <typename T>
std::vector<Splat<T>> make_splats(const RasterArgs<T>& a, int64_t n_isect, int nthreads) {
    int64_t n_entries = 0;
    for (int64_t i = 0; i < n_isect; ++i) n_entries = std::max(n_entries, (int64_t)a.tile_list[i] + 1);
    std::vector<Splat<T>> splats(n_entries);
    const int nc = std::min(a.D, 4);
#pragma omp parallel for schedule(static) num_threads(nthreads)
    for (int64_t e = 0; e < n_entries; ++e) {
        if (a.radii[2 * e] <= 0 && a.radii[2 * e + 1] <= 0) continue;
        Splat<T>& s = splats[e];
        s.mx = a.means2d[2 * e];
        s.my = a.means2d[2 * e + 1];
        s.ca = a.conics[3 * e];
        s.cb = a.conics[3 * e + 1];
        s.cc = a.conics[3 * e + 2];
        s.op = a.opacities[e];
        s.limit = sigma_limit(s.op);
        const int rx = a.radii[2 * e], ry = a.radii[2 * e + 1];
        s.px0 = (int)std::floor(s.mx - rx) - 1;
        s.px1 = (int)std::floor(s.mx + rx) + 1;
        s.py0 = (int)std::floor(s.my - ry) - 1;
        s.py1 = (int)std::floor(s.my + ry) + 1;
        for (int d = 0; d < nc; ++d) s.col[d] = a.colors[e * a.D + d];
    }
    return splats;
}

// Pixel range of the entry inside the tile [tx0, tx1) x [ty0, ty1) (superset of where alpha >= 1/255).
template <typename T>
inline bool splat_box(const Splat<T>& s, int tx0, int tx1, int ty0, int ty1, int& bx0, int& bx1, int& by0, int& by1) {
    bx0 = std::max(tx0, s.px0);
    bx1 = std::min(tx1, s.px1);
    by0 = std::max(ty0, s.py0);
    by1 = std::min(ty1, s.py1);
    return bx1 > bx0 && by1 > by0;
}

// Tile geometry shared by the forward and backward kernels.
struct TileBox {
    int c, tx0, ty0, tx1, ty1;
};

inline TileBox tile_box(int width, int height, int64_t tile) {
    const int tiles_x = (width + TILE - 1) / TILE, tiles_y = (height + TILE - 1) / TILE;
    const int64_t per_cam = (int64_t)tiles_x * tiles_y;
    TileBox b;
    b.c = (int)(tile / per_cam);
    const int t = (int)(tile % per_cam);
    b.tx0 = (t % tiles_x) * TILE;
    b.ty0 = (t / tiles_x) * TILE;
    b.tx1 = std::min(b.tx0 + TILE, width);
    b.ty1 = std::min(b.ty0 + TILE, height);
    return b;
}

// Spans of all rows of a tile at once (vectorised): for tile row r (pixel row ty0 + r) the pixels
// [x0, x1) where sigma <= limit can hold, from the ellipse's quadratic plus one pixel each side,
// clipped to the box [bx0, bx1); rows r outside [by0 - ty0, by1 - ty0) or without pixels get x0 >= x1.
template <typename T>
inline void tile_row_spans(T mx, T my, T ca, T cb, T cc, double limit, int ty0, int bx0, int bx1, int by0, int by1,
                           int* x0, int* x1) {
    const double a = ca, b = cb, c = cc;
    if (!(a > 0)) {  // degenerate conic: the whole box
        for (int r = 0; r < TILE; ++r) {
            const bool in = ty0 + r >= by0 && ty0 + r < by1;
            x0[r] = bx0;
            x1[r] = in ? bx1 : bx0;
        }
        return;
    }
    const double k1 = b * b - a * c, k2 = 2 * a * limit, inv_a = 1 / a;
    const double base = (double)mx - 0.5;
    alignas(64) double lo[TILE], hi[TILE];
#pragma omp simd
    for (int r = 0; r < TILE; ++r) {
        const double y = (double)(my - ((T)(ty0 + r) + (T)0.5));
        const double disc = k1 * y * y + k2;
        const double sq = std::sqrt(disc > 0 ? disc : 0.0);
        lo[r] = disc >= 0 ? std::floor(base - (-b * y + sq) * inv_a) - 1 : 1e9;
        hi[r] = disc >= 0 ? std::floor(base - (-b * y - sq) * inv_a) + 2 : -1e9;
    }
    for (int r = 0; r < TILE; ++r) {
        const bool in = ty0 + r >= by0 && ty0 + r < by1;
        const double l = std::max((double)bx0, lo[r]), h = std::min((double)bx1, hi[r]);
        x0[r] = (int)l;
        x1[r] = (in && h > l) ? (int)h : (int)l;
    }
}

// Sum of 16 lanes as a fixed pairwise tree (vectorises; the same order on every run).
template <typename T> inline T lane_sum(const T* v) {
    T h[8];
    for (int j = 0; j < 8; ++j) h[j] = v[j] + v[j + 8];
    T q[4];
    for (int j = 0; j < 4; ++j) q[j] = h[j] + h[j + 4];
    return (q[0] + q[2]) + (q[1] + q[3]);
}

// Has every pixel of the tile finished (transmittance stored negative)?
template <typename T> inline bool tile_finished(const T* trans) {
    T open = 0;
    for (int p = 0; p < TILE_PIX; ++p) open += trans[p] > 0 ? (T)1 : (T)0;
    return open == 0;
}

// One row of an entry's footprint in the forward pass: W lanes from lane `base`, masked to [lo, hi).
template <typename T, int DT, int W>
inline void fwd_row(int base, int D_, T lo, T hi, T dy, T cdy, T op, int32_t k1, const T* qa, const T* qb,
                    const T* lane_j, const T* col, T* tr, int32_t* ls, T* ac) {
    const int D = DT > 0 ? DT : D_;
    const T alpha_min = (T)ALPHA_MIN, alpha_max = (T)0.999, t_min = (T)1e-4;
#pragma omp simd
    for (int jj = 0; jj < W; ++jj) {
        const int j = base + jj;
        const T sigma = qa[j] + dy * qb[j] + cdy;
        const T vis = op * exp_vec(-sigma);
        const T alpha = vis < alpha_max ? vis : alpha_max;
        const T t = tr[j];  // < 0: the pixel has finished, -t is its final transmittance
        const T m_ok = (lane_j[j] >= lo ? (T)1 : (T)0) * (lane_j[j] < hi ? (T)1 : (T)0) * (t > 0 ? (T)1 : (T)0) *
                       (sigma >= 0 ? (T)1 : (T)0) * (alpha >= alpha_min ? (T)1 : (T)0);
        const T next = t * (1 - alpha);
        const T m_fin = m_ok * (next <= t_min ? (T)1 : (T)0);
        const T m_use = m_ok - m_fin;
        const T w = m_use * alpha * t;
        for (int d = 0; d < D; ++d) ac[d * TILE_PIX + j] += w * col[d];
        tr[j] = m_use > 0 ? next : (m_fin > 0 ? -t : t);
        ls[j] = m_use > 0 ? k1 : ls[j];
    }
}

// Per-lane gradient sums of one entry over its rows in a tile (lane = pixel column of the tile).
// u = d loss / d opacity at a pixel; d loss / d sigma = -op u there, and sigma is a quadratic in
// (dx, dy) with dx fixed per lane and dy per row, so the conic and mean gradients follow from the
// per-lane sums of u, u dy and u dy^2 (bwd_entry_grads). With absgrad the per-pixel |d loss / d mean|
// is needed, and those lanes sum the per-pixel gradients instead.
template <typename T, int DM> struct LaneSums {
    alignas(64) T col[DM * TILE];
    alignas(64) T u[TILE], u_dy[TILE], u_dy2[TILE];
    alignas(64) T mx[TILE], my[TILE], a[TILE], b[TILE], c[TILE], ax[TILE], ay[TILE];  // absgrad only
    void clear(int D, bool absgrad) {
        for (int j = 0; j < D * TILE; ++j) col[j] = 0;
        for (int j = 0; j < TILE; ++j) u[j] = u_dy[j] = u_dy2[j] = 0;
        if (absgrad)
            for (int j = 0; j < TILE; ++j) mx[j] = my[j] = a[j] = b[j] = c[j] = ax[j] = ay[j] = 0;
    }
};

}  // namespace edgs

#include "composite_avx512.h"  // the AVX-512 loops (where the CPU has them)

namespace edgs {

// One row in the backward pass (see raster_bwd_tile).
template <typename T, int DT, int W, bool ABS, int DM>
inline void bwd_row(int base, int D_, int r, T lo, T hi, T dy, T cdy, T bdy, T mx, T ca, T cb, T cc, T op,
                    int32_t k, const T* qa, const T* qb, const T* lane_x, const T* lane_j, const T* col, T* tr,
                    const T* tl, const int32_t* ls, const T* dC, T* behind, LaneSums<T, DM>& L) {
    const int D = DT > 0 ? DT : D_;
    const T alpha_min = (T)ALPHA_MIN, alpha_max = (T)0.999;
    const T dy2 = dy * dy;
#pragma omp simd
    for (int jj = 0; jj < W; ++jj) {
        const int j = base + jj;
        const T sigma = qa[j] + dy * qb[j] + cdy;
        const T ex = exp_vec(-sigma);
        const T vis = op * ex;
        const T alpha = vis < alpha_max ? vis : alpha_max;
        const T m_ok = (lane_j[j] >= lo ? (T)1 : (T)0) * (lane_j[j] < hi ? (T)1 : (T)0) *
                       (k < ls[j] ? (T)1 : (T)0) * (sigma >= 0 ? (T)1 : (T)0) * (alpha >= alpha_min ? (T)1 : (T)0);
        const T ra = 1 / (1 - alpha);
        const T t_front = tr[j] * ra;
        const T w = m_ok * alpha * t_front;
        T v_alpha = tl[j] * ra;
        for (int d = 0; d < D; ++d) {
            const T dc = dC[d * TILE_PIX + r + j];
            L.col[d * TILE + j] += w * dc;
            v_alpha += (col[d] * t_front - behind[d * TILE_PIX + r + j] * ra) * dc;
            behind[d * TILE_PIX + r + j] += col[d] * w;
        }
        tr[j] = m_ok > 0 ? t_front : tr[j];
        const T m_g = m_ok * (vis <= alpha_max ? (T)1 : (T)0);
        const T u = m_g * ex * v_alpha;
        L.u[j] += u;
        if (ABS) {
            const T dx = mx - lane_x[j];
            const T v_sigma = -m_g * vis * v_alpha;
            L.a[j] += (T)0.5 * v_sigma * dx * dx;
            L.b[j] += v_sigma * dx * dy;
            L.c[j] += (T)0.5 * v_sigma * dy * dy;
            const T gx = v_sigma * (ca * dx + bdy), gy = v_sigma * (cb * dx + cc * dy);
            L.mx[j] += gx;
            L.my[j] += gy;
            L.ax[j] += std::abs(gx);
            L.ay[j] += std::abs(gy);
        } else {
            L.u_dy[j] += u * dy;
            L.u_dy2[j] += u * dy2;
        }
    }
}

// An entry's gradients in a tile from its lane sums: out[0..1] mean2d, [2..4] conic, [5] opacity,
// [6..6+D) colour, then with absgrad |mean2d|. sigma = 0.5 a dx^2 + b dx dy + 0.5 c dy^2 with
// dx = mx - x, dy = my - y, and d loss / d sigma = -op u.
template <typename T, int DM>
inline void bwd_entry_grads(const LaneSums<T, DM>& L, int D, bool absgrad, T mx, T ca, T cb, T cc, T op,
                            const T* lane_x, T* out) {
    out[5] = lane_sum(L.u);
    for (int d = 0; d < D; ++d) out[6 + d] = lane_sum(L.col + d * TILE);
    if (absgrad) {
        out[0] = lane_sum(L.mx);
        out[1] = lane_sum(L.my);
        out[2] = lane_sum(L.a);
        out[3] = lane_sum(L.b);
        out[4] = lane_sum(L.c);
        out[6 + D] = lane_sum(L.ax);
        out[7 + D] = lane_sum(L.ay);
        return;
    }
    alignas(64) T g_mx[TILE], g_my[TILE], g_a[TILE], g_b[TILE];
    for (int j = 0; j < TILE; ++j) {
        const T dx = mx - lane_x[j];
        g_mx[j] = ca * dx * L.u[j] + cb * L.u_dy[j];
        g_my[j] = cb * dx * L.u[j] + cc * L.u_dy[j];
        g_a[j] = dx * dx * L.u[j];
        g_b[j] = dx * L.u_dy[j];
    }
    out[0] = -op * lane_sum(g_mx);
    out[1] = -op * lane_sum(g_my);
    out[2] = (T)-0.5 * op * lane_sum(g_a);
    out[3] = -op * lane_sum(g_b);
    out[4] = (T)-0.5 * op * lane_sum(L.u_dy2);
}

// Forward, one tile: entries front to back; each row of an entry's footprint is processed as
// 16 masked lanes (a fixed trip count that vectorises fully), pixels outside [xa, xb) masked.
template <typename T, int DT>
void raster_fwd_tile(const RasterArgs<T>& a, int64_t tile, T* out_colors, T* out_alphas, T* out_trans,
                     int32_t* out_last) {
    const int D = DT > 0 ? DT : a.D;
    const TileBox tb = tile_box(a.width, a.height, tile);
    const int tx0 = tb.tx0, ty0 = tb.ty0, tx1 = tb.tx1, ty1 = tb.ty1;
    alignas(64) T trans[TILE_PIX];  // < 0 where the pixel has finished (or lies outside the image)
    alignas(64) T acc[(DT > 0 ? DT : MAX_CHANNELS) * TILE_PIX];
    alignas(64) int32_t last[TILE_PIX];
    alignas(64) T lane_x[TILE];
    alignas(64) T lane_j[TILE];
    for (int j = 0; j < TILE; ++j) {
        lane_x[j] = (T)(tx0 + j) + (T)0.5;
        lane_j[j] = (T)j;
    }
    for (int p = 0; p < TILE_PIX; ++p) {
        const bool inside = p / TILE < ty1 - ty0 && p % TILE < tx1 - tx0;
        trans[p] = inside ? 1 : -1;
        last[p] = 0;
    }
    for (int i = 0; i < D * TILE_PIX; ++i) acc[i] = 0;
    const int64_t start = a.tile_offsets[tile], end = a.tile_offsets[tile + 1];
#if EDGS_COMPOSITING_AVX512
    if constexpr (std::is_same<T, float>::value && DT >= 1 && DT <= 4) {
        const int64_t n_tiles = (int64_t)a.C * ((a.width + TILE - 1) / TILE) * ((a.height + TILE - 1) / TILE);
        avx512::fwd_tile<DT>(a, tb, start, end, a.tile_offsets[std::min(tile + 2, n_tiles)], trans, last, acc);
    } else
#endif
    for (int64_t i = start; i < end; ++i) {
        // every 8 entries: stop when every pixel has finished (the entries after that would change nothing)
        if (((i - start) & 7) == 0 && i > start && tile_finished(trans)) break;
        const int32_t e = a.tile_list[i];
        int bx0, bx1, by0, by1;
        const Splat<T>& sp = a.splats[e];
        if (!splat_box(sp, tx0, tx1, ty0, ty1, bx0, bx1, by0, by1)) continue;
        const T mx = sp.mx, my = sp.my, ca = sp.ca, cb = sp.cb, cc = sp.cc, op = sp.op;
        T col[DT > 0 ? DT : MAX_CHANNELS];
        for (int d = 0; d < D; ++d) col[d] = (DT > 0 && DT <= 4) ? sp.col[d] : a.colors[(int64_t)e * D + d];
        const int32_t k1 = (int32_t)(i - start + 1);
        const double limit = sp.limit;
        alignas(64) T qa[TILE], qb[TILE];  // sigma = qa + dy qb + 0.5 c dy^2 along a row
        int rows_y[TILE];
        T rows_lo[TILE], rows_hi[TILE];
        int nrows = 0;
        int span0[TILE], span1[TILE];
        tile_row_spans(mx, my, ca, cb, cc, limit, ty0, bx0, bx1, by0, by1, span0, span1);
        for (int r = 0; r < TILE; ++r) {
            if (span1[r] <= span0[r]) continue;
            rows_y[nrows] = r;
            rows_lo[nrows] = (T)(span0[r] - tx0);
            rows_hi[nrows] = (T)(span1[r] - tx0);
            ++nrows;
        }
        if (nrows == 0) continue;
        for (int j = 0; j < TILE; ++j) {
            const T dx = mx - lane_x[j];
            qa[j] = (T)0.5 * ca * dx * dx;
            qb[j] = cb * dx;
        }
        for (int r = 0; r < nrows; ++r) {
            const int ry = rows_y[r];
            const T dy = my - ((T)(ty0 + ry) + (T)0.5);
            const T lo = rows_lo[r], hi = rows_hi[r];
            T* tr = trans + ry * TILE;
            int32_t* ls = last + ry * TILE;
            T* ac = acc + ry * TILE;
            const T cdy = (T)0.5 * cc * dy * dy;
            // narrow spans run 8 lanes from an offset, wider ones the full 16
            if (hi - lo <= 8) {
                const int base = std::min((int)lo, TILE - 8);
                fwd_row<T, DT, 8>(base, D, lo, hi, dy, cdy, op, k1, qa, qb, lane_j, col, tr, ls, ac);
            } else {
                fwd_row<T, DT, TILE>(0, D, lo, hi, dy, cdy, op, k1, qa, qb, lane_j, col, tr, ls, ac);
            }
        }
    }
    const T* bg = a.backgrounds ? a.backgrounds + (int64_t)tb.c * D : nullptr;
    for (int py = ty0; py < ty1; ++py) {
        for (int px = tx0; px < tx1; ++px) {
            const int p = (py - ty0) * TILE + (px - tx0);
            const int64_t pix = ((int64_t)tb.c * a.height + py) * a.width + px;
            const T t_final = std::abs(trans[p]);  // finished pixels hold -T
            for (int d = 0; d < D; ++d) out_colors[pix * D + d] = acc[d * TILE_PIX + p] + (bg ? t_final * bg[d] : (T)0);
            out_alphas[pix] = 1 - t_final;
            out_trans[pix] = t_final;
            out_last[pix] = last[p];
        }
    }
}

// Backward, one tile: entries back to front from the last contributor, transmittance recovered
// by division, colour behind each pixel accumulated; gradients summed per lane then per entry.
template <typename T, int DT>
void raster_bwd_tile(const RasterArgs<T>& a, int64_t tile, const T* v_colors, const T* v_alphas, const T* trans_final,
                     const int32_t* lasts, int stride, bool absgrad, T* isect_grads) {
    const int D = DT > 0 ? DT : a.D;
    constexpr int DM = DT > 0 ? DT : MAX_CHANNELS;
    const TileBox tb = tile_box(a.width, a.height, tile);
    const int tx0 = tb.tx0, ty0 = tb.ty0, tx1 = tb.tx1, ty1 = tb.ty1;
    const int64_t start = a.tile_offsets[tile], end = a.tile_offsets[tile + 1];
    if (end == start) return;
    alignas(64) T trans[TILE_PIX];  // transmittance behind the current entry
    alignas(64) T tail[TILE_PIX];   // T_final * (dA - bg . dC)
    alignas(64) int32_t last[TILE_PIX];
    alignas(64) T dC[DM * TILE_PIX];
    alignas(64) T behind[DM * TILE_PIX];  // colour accumulated behind
    alignas(64) T lane_x[TILE];
    alignas(64) T lane_j[TILE];
    for (int j = 0; j < TILE; ++j) {
        lane_x[j] = (T)(tx0 + j) + (T)0.5;
        lane_j[j] = (T)j;
    }
    const T* bg = a.backgrounds ? a.backgrounds + (int64_t)tb.c * D : nullptr;
    int max_last = 0;
    for (int p = 0; p < TILE_PIX; ++p) {
        trans[p] = 1;
        tail[p] = 0;
        last[p] = 0;
    }
    for (int i = 0; i < D * TILE_PIX; ++i) dC[i] = behind[i] = 0;
    for (int py = ty0; py < ty1; ++py) {
        for (int px = tx0; px < tx1; ++px) {
            const int p = (py - ty0) * TILE + (px - tx0);
            const int64_t pix = ((int64_t)tb.c * a.height + py) * a.width + px;
            T bgdot = 0;
            for (int d = 0; d < D; ++d) {
                dC[d * TILE_PIX + p] = v_colors[pix * D + d];
                if (bg) bgdot += bg[d] * v_colors[pix * D + d];
            }
            trans[p] = trans_final[pix];
            tail[p] = trans_final[pix] * (v_alphas[pix] - bgdot);
            last[p] = lasts[pix];
            max_last = std::max(max_last, (int)last[p]);
        }
    }
    int row_max_last[TILE];  // rows whose pixels all stopped before entry k are skipped
    for (int ry = 0; ry < TILE; ++ry) {
        int m = 0;
        for (int j = 0; j < TILE; ++j) m = std::max(m, (int)last[ry * TILE + j]);
        row_max_last[ry] = m;
    }
    LaneSums<T, DM> lanes;
    for (int64_t i = start + max_last - 1; i >= start; --i) {
        const int32_t e = a.tile_list[i];
        T* out = isect_grads + i * stride;
        int bx0, bx1, by0, by1;
        const Splat<T>& sp = a.splats[e];
#if EDGS_COMPOSITING_AVX512
        if constexpr (std::is_same<T, float>::value && DT >= 1 && DT <= 4) {
            if (!absgrad) {  // the AVX-512 loops, with the records of the entries ahead prefetched
                if (i - 8 >= start) _mm_prefetch((const char*)&a.splats[a.tile_list[i - 8]], _MM_HINT_T0);
                if (splat_box(sp, tx0, tx1, ty0, ty1, bx0, bx1, by0, by1) &&
                    avx512::bwd_entry<DT>(sp, tb, bx0, bx1, by0, by1, (int32_t)(i - start), row_max_last, trans, tail,
                                          last, dC, behind, lanes))
                    bwd_entry_grads(lanes, D, false, sp.mx, sp.ca, sp.cb, sp.cc, sp.op, lane_x, out);
                continue;
            }
        }
#endif
        if (!splat_box(sp, tx0, tx1, ty0, ty1, bx0, bx1, by0, by1)) continue;
        const T mx = sp.mx, my = sp.my, ca = sp.ca, cb = sp.cb, cc = sp.cc, op = sp.op;
        T col[DM];
        for (int d = 0; d < D; ++d) col[d] = (DT > 0 && DT <= 4) ? sp.col[d] : a.colors[(int64_t)e * D + d];
        const int32_t k = (int32_t)(i - start);
        const double limit = sp.limit;
        alignas(64) T qa[TILE], qb[TILE];
        int rows_y[TILE];
        T rows_lo[TILE], rows_hi[TILE];
        int nrows = 0;
        int span0[TILE], span1[TILE];
        tile_row_spans(mx, my, ca, cb, cc, limit, ty0, bx0, bx1, by0, by1, span0, span1);
        for (int r = 0; r < TILE; ++r) {
            if (span1[r] <= span0[r] || k >= row_max_last[r]) continue;
            rows_y[nrows] = r;
            rows_lo[nrows] = (T)(span0[r] - tx0);
            rows_hi[nrows] = (T)(span1[r] - tx0);
            ++nrows;
        }
        if (nrows == 0) continue;  // its rows of isect_grads stay zero
        lanes.clear(D, absgrad);
        for (int j = 0; j < TILE; ++j) {
            const T dx = mx - lane_x[j];
            qa[j] = (T)0.5 * ca * dx * dx;
            qb[j] = cb * dx;
        }
        for (int rr = 0; rr < nrows; ++rr) {
            const int ry = rows_y[rr];
            const T dy = my - ((T)(ty0 + ry) + (T)0.5);
            const T lo = rows_lo[rr], hi = rows_hi[rr];
            const int r = ry * TILE;
            T* tr = trans + r;
            const T* tl = tail + r;
            const int32_t* ls = last + r;
            const T cdy = (T)0.5 * cc * dy * dy, bdy = cb * dy;
            const bool narrow = hi - lo <= 8;
            const int base = narrow ? std::min((int)lo, TILE - 8) : 0;
#define EDGS_BWD_ROW(W, ABS)                                                                                    \
    bwd_row<T, DT, W, ABS, DM>(base, D, r, lo, hi, dy, cdy, bdy, mx, ca, cb, cc, op, k, qa, qb, lane_x, lane_j, col, \
                               tr, tl, ls, dC, behind, lanes)
            if (narrow) {
                if (absgrad) EDGS_BWD_ROW(8, true); else EDGS_BWD_ROW(8, false);
            } else {
                if (absgrad) EDGS_BWD_ROW(TILE, true); else EDGS_BWD_ROW(TILE, false);
            }
#undef EDGS_BWD_ROW
        }
        bwd_entry_grads(lanes, D, absgrad, mx, ca, cb, cc, op, lane_x, out);
    }
}

template <typename T, int DT>
void raster_fwd_all(const RasterArgs<T>& a, int nthreads, T* out_colors, T* out_alphas, T* out_trans,
                    int32_t* out_last) {
    const int64_t n_tiles = (int64_t)a.C * ((a.width + TILE - 1) / TILE) * ((a.height + TILE - 1) / TILE);
#pragma omp parallel for schedule(dynamic, 1) num_threads(nthreads)
    for (int64_t tile = 0; tile < n_tiles; ++tile) raster_fwd_tile<T, DT>(a, tile, out_colors, out_alphas, out_trans, out_last);
}

template <typename T, int DT>
void raster_bwd_all(const RasterArgs<T>& a, int nthreads, const T* v_colors, const T* v_alphas, const T* trans_final,
                    const int32_t* lasts, int stride, bool absgrad, T* isect_grads) {
    const int64_t n_tiles = (int64_t)a.C * ((a.width + TILE - 1) / TILE) * ((a.height + TILE - 1) / TILE);
#pragma omp parallel for schedule(dynamic, 1) num_threads(nthreads)
    for (int64_t tile = 0; tile < n_tiles; ++tile)
        raster_bwd_tile<T, DT>(a, tile, v_colors, v_alphas, trans_final, lasts, stride, absgrad, isect_grads);
}

template <typename T>
void raster_fwd(const RasterArgs<T>& args, int nthreads, T* out_colors, T* out_alphas, T* out_trans, int32_t* out_last) {
    RasterArgs<T> a = args;
    const int64_t n_tiles = (int64_t)a.C * ((a.width + TILE - 1) / TILE) * ((a.height + TILE - 1) / TILE);
    const std::vector<Splat<T>> splats = make_splats(a, a.tile_offsets[n_tiles], nthreads);
    a.splats = splats.data();
    switch (a.D) {
        case 1: raster_fwd_all<T, 1>(a, nthreads, out_colors, out_alphas, out_trans, out_last); break;
        case 3: raster_fwd_all<T, 3>(a, nthreads, out_colors, out_alphas, out_trans, out_last); break;
        case 4: raster_fwd_all<T, 4>(a, nthreads, out_colors, out_alphas, out_trans, out_last); break;
        default: raster_fwd_all<T, 0>(a, nthreads, out_colors, out_alphas, out_trans, out_last);
    }
}

// Backward: per-intersection gradients (no atomics), then a sequential, ordered sum per entry.
template <typename T>
void raster_bwd(const RasterArgs<T>& args, int nthreads, int64_t n_isect, const T* v_colors, const T* v_alphas,
                const T* trans_final, const int32_t* lasts, int absgrad, T* isect_grads, T* v_means2d, T* v_conics,
                T* v_opacities, T* v_feats, T* v_abs) {
    RasterArgs<T> a = args;
    const std::vector<Splat<T>> splats = make_splats(a, n_isect, nthreads);
    a.splats = splats.data();
    const int D = a.D;
    const int stride = 6 + D + (absgrad ? 2 : 0);
    // entries never reached by a pixel keep zero rows
    std::memset(isect_grads, 0, sizeof(T) * n_isect * stride);
    switch (D) {
        case 1: raster_bwd_all<T, 1>(a, nthreads, v_colors, v_alphas, trans_final, lasts, stride, absgrad, isect_grads); break;
        case 3: raster_bwd_all<T, 3>(a, nthreads, v_colors, v_alphas, trans_final, lasts, stride, absgrad, isect_grads); break;
        case 4: raster_bwd_all<T, 4>(a, nthreads, v_colors, v_alphas, trans_final, lasts, stride, absgrad, isect_grads); break;
        default: raster_bwd_all<T, 0>(a, nthreads, v_colors, v_alphas, trans_final, lasts, stride, absgrad, isect_grads);
    }
    for (int64_t i = 0; i < n_isect; ++i) {
        const int64_t e = a.tile_list[i];
        const T* g = isect_grads + i * stride;
        v_means2d[2 * e] += g[0];
        v_means2d[2 * e + 1] += g[1];
        v_conics[3 * e] += g[2];
        v_conics[3 * e + 1] += g[3];
        v_conics[3 * e + 2] += g[4];
        v_opacities[e] += g[5];
        for (int d = 0; d < D; ++d) v_feats[e * D + d] += g[6 + d];
        if (absgrad) {
            v_abs[2 * e] += g[6 + D];
            v_abs[2 * e + 1] += g[7 + D];
        }
    }
}

}  // namespace edgs

// ------------------------------------------------------------------------------------------
// C ABI
// ------------------------------------------------------------------------------------------
#define EDGS_EXPORT_ALL(T, SUF)                                                                                      \
    extern "C" void edgs_project_fwd_##SUF(int N, int C, const T* means, const T* quats, const T* scales,           \
                                           const T* opacities, const T* sh, int K, int sh_degree,                   \
                                           int64_t sh_cam_stride, const T* viewmats, const T* Ks, int width,        \
                                           int height, T eps2d, T near_plane, T far_plane, T radius_clip,           \
                                           int antialiased, int nthreads, int32_t* radii, T* means2d, T* depths,    \
                                           T* conics, T* opac_eff, T* colors) {                                     \
        edgs::project_fwd<T>(N, C, means, quats, scales, opacities, sh, K, sh_degree, sh_cam_stride, viewmats, Ks, \
                             width, height, eps2d, near_plane, far_plane, radius_clip, antialiased, nthreads,       \
                             radii, means2d, depths, conics, opac_eff, colors);                                     \
    }                                                                                                                \
    extern "C" void edgs_project_bwd_##SUF(                                                                         \
        int N, int C, const T* means, const T* quats, const T* scales, const T* opacities, const T* sh, int K,      \
        int sh_degree, int64_t sh_cam_stride, const T* viewmats, const T* Ks, int width, int height, T eps2d,       \
        T near_plane, T far_plane, T radius_clip, int antialiased, int nthreads, const int32_t* radii,              \
        const T* v_means2d, const T* v_depths, const T* v_conics, const T* v_opac_eff, const T* v_colors,           \
        T* g_means, T* g_quats, T* g_scales, T* g_opacities, T* g_sh) {                                             \
        edgs::project_bwd<T>(N, C, means, quats, scales, opacities, sh, K, sh_degree, sh_cam_stride, viewmats, Ks, \
                             width, height, eps2d, near_plane, far_plane, radius_clip, antialiased, nthreads,       \
                             radii, v_means2d, v_depths, v_conics, v_opac_eff, v_colors, g_means, g_quats,          \
                             g_scales, g_opacities, g_sh);                                                          \
    }                                                                                                                \
    extern "C" void edgs_project_split_fwd_##SUF(                                                                   \
        int N, int C, const T* means, const T* quats, const T* scales, const T* opacities, const T* sh, int K,      \
        int sh_degree, int64_t sh_cam_stride, const T* viewmats, const T* Ks, int width, int height, T eps2d,       \
        T near_plane, T far_plane, T radius_clip, int antialiased, int nthreads, int32_t* radii, T* means2d,        \
        T* depths, T* conics, T* opac_eff, T* colors, const T* sh_rest, int K_rest) {                               \
        edgs::ShRest<T> rest{sh_rest, K_rest, nullptr};                                                             \
        edgs::project_fwd<T>(N, C, means, quats, scales, opacities, sh, K, sh_degree, sh_cam_stride, viewmats, Ks, \
                             width, height, eps2d, near_plane, far_plane, radius_clip, antialiased, nthreads,       \
                             radii, means2d, depths, conics, opac_eff, colors, rest);                               \
    }                                                                                                                \
    extern "C" void edgs_project_split_bwd_##SUF(                                                                   \
        int N, int C, const T* means, const T* quats, const T* scales, const T* opacities, const T* sh, int K,      \
        int sh_degree, int64_t sh_cam_stride, const T* viewmats, const T* Ks, int width, int height, T eps2d,       \
        T near_plane, T far_plane, T radius_clip, int antialiased, int nthreads, const int32_t* radii,              \
        const T* v_means2d, const T* v_depths, const T* v_conics, const T* v_opac_eff, const T* v_colors,           \
        T* g_means, T* g_quats, T* g_scales, T* g_opacities, T* g_sh, const T* sh_rest, int K_rest,               \
        T* g_sh_rest) {                                                                                             \
        edgs::ShRest<T> rest{sh_rest, K_rest, g_sh_rest};                                                           \
        edgs::project_bwd<T>(N, C, means, quats, scales, opacities, sh, K, sh_degree, sh_cam_stride, viewmats, Ks, \
                             width, height, eps2d, near_plane, far_plane, radius_clip, antialiased, nthreads,       \
                             radii, v_means2d, v_depths, v_conics, v_opac_eff, v_colors, g_means, g_quats,          \
                             g_scales, g_opacities, g_sh, rest);                                                    \
    }                                                                                                                \
    extern "C" int64_t edgs_bin_count_##SUF(int64_t M, int64_t n_dense, const int32_t* camera_ids,                  \
                                            const T* means2d, const int32_t* radii, const T* conics,                \
                                            const T* opacities, const T* depths, int C, int width, int height,      \
                                            int nthreads, int32_t* order, int64_t* pos, uint64_t* masks) {          \
        return edgs::bin_count<T>(M, n_dense, camera_ids, means2d, radii, conics, opacities, depths, C, width,     \
                                  height, nthreads, order, pos, masks);                                             \
    }                                                                                                                \
    extern "C" void edgs_bin_fill_##SUF(int64_t M, int64_t n_dense, const int32_t* camera_ids, const T* means2d,    \
                                        const int32_t* radii, const T* conics, const T* opacities, int C,           \
                                        int width, int height, int nthreads, const int32_t* order,                  \
                                        const int64_t* pos, const uint64_t* masks, int64_t* tile_offsets,          \
                                        int32_t* tile_list) {                                                       \
        edgs::bin_fill<T>(M, n_dense, camera_ids, means2d, radii, conics, opacities, C, width, height, nthreads,   \
                          order, pos, masks, tile_offsets, tile_list);                                              \
    }                                                                                                                \
    extern "C" void edgs_raster_fwd_##SUF(int C, int D, int width, int height, const int64_t* tile_offsets,         \
                                          const int32_t* tile_list, const T* means2d, const T* conics,              \
                                          const T* colors, const T* opacities, const int32_t* radii,                \
                                          const T* backgrounds, int nthreads, T* out_colors, T* out_alphas,         \
                                          T* out_trans, int32_t* out_last) {                                        \
        edgs::RasterArgs<T> a{C, D, width, height, tile_offsets, tile_list, means2d, conics, colors, opacities,    \
                              radii, backgrounds};                                                                  \
        edgs::raster_fwd<T>(a, nthreads, out_colors, out_alphas, out_trans, out_last);                              \
    }                                                                                                                \
    extern "C" void edgs_raster_bwd_##SUF(                                                                          \
        int C, int D, int width, int height, const int64_t* tile_offsets, const int32_t* tile_list,                 \
        const T* means2d, const T* conics, const T* colors, const T* opacities, const int32_t* radii,               \
        const T* backgrounds, int nthreads, int64_t n_isect, const T* v_colors, const T* v_alphas,                  \
        const T* trans_final, const int32_t* lasts, int absgrad, T* isect_grads, T* v_means2d, T* v_conics,         \
        T* v_opacities, T* v_feats, T* v_abs) {                                                                     \
        edgs::RasterArgs<T> a{C, D, width, height, tile_offsets, tile_list, means2d, conics, colors, opacities,    \
                              radii, backgrounds};                                                                  \
        edgs::raster_bwd<T>(a, nthreads, n_isect, v_colors, v_alphas, trans_final, lasts, absgrad, isect_grads,    \
                            v_means2d, v_conics, v_opacities, v_feats, v_abs);                                      \
    }

EDGS_EXPORT_ALL(float, f32)
EDGS_EXPORT_ALL(double, f64)
