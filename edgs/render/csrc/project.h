// EWA projection of 3D Gaussians and spherical-harmonics colours, forward and hand-written backward.
// Conventions are gsplat 1.5.3's (world-to-camera 4x4 row-major viewmats, OpenCV axes, K in pixels,
// wxyz quaternions normalised inside, linear scales, conic = inverse of the blurred 2D covariance).
//
// The maths is written once, as templates on the value type T: float or double (one Gaussian: project_one
// here, project_bwd_gaussian in raster.cpp) or lanes::V (8 Gaussians, one per lane: project_lanes.h),
// with the camera's numbers of type S (T, or float for the lanes). The callers keep their control flow
// (early returns and branches in the scalar code, masks and selects in the lanes); where a formula sits
// under a branch, it goes through a hook that project_lanes.h declares again for V:
//   min_of, max_of, sqrt_of, ceil_of   std::min / std::max / std::sqrt / std::ceil
//   select(m, a, b)                    m ? a : b, both values computed
//   where(m, body)                     if (m) body(Always{})       | body(m)
//   where_else(m, then_body, else_body) if (m) then_body(Always{}) else else_body(Always{})
//                                                                  | then_body(m); else_body(!m)
//   add_where(m, acc, term_fn)         acc += term_fn()            | acc = select(m, acc + term_fn(), acc)
// (scalar | lanes). A body makes its updates with add_where(its argument, ...); the scalar code passes
// Always{} where the lanes pass their visibility mask. A comparison of T values is a LaneTypes<T>::Mask
// (bool, or a lane mask).
//
// Every path computes the bits it did when the maths was written out in each caller (g++ 12.2,
// -march=native; bench/compare_projection_builds.py checks it against another revision). gcc's FMA
// contraction (-ffp-contract=fast) and its vectorisation depend on how the code is laid out, so: the
// helpers and lambdas are always inlined; a term under a branch is computed inside it (the lambdas); a sum
// is added where its last product is computed; the scalar code keeps its branches and plain `+=`
// (Always{}); dot products are written out. Each of a loop-form dot, one struct for the gradient sums and a
// masked `if (m) acc += x` inside the scalar branches changed a few gradients in the last bit.
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>

namespace edgs {

constexpr double ALPHA_MIN = 1.0 / 255.0;

// The shared maths is always inlined, so that its callers compile (FMA contractions, vectorisation) as the
// code did when it was written out in each of them.
#define EDGS_INLINE inline __attribute__((always_inline))
#define EDGS_LAMBDA __attribute__((always_inline))  // the same for a lambda: [&](args) EDGS_LAMBDA { ... }

// ---- the hooks for one Gaussian (float, double) ----
EDGS_INLINE float min_of(float a, float b) { return std::min(a, b); }
EDGS_INLINE double min_of(double a, double b) { return std::min(a, b); }
EDGS_INLINE float max_of(float a, float b) { return std::max(a, b); }
EDGS_INLINE double max_of(double a, double b) { return std::max(a, b); }
EDGS_INLINE float sqrt_of(float a) { return std::sqrt(a); }
EDGS_INLINE double sqrt_of(double a) { return std::sqrt(a); }
EDGS_INLINE float ceil_of(float a) { return std::ceil(a); }
EDGS_INLINE double ceil_of(double a) { return std::ceil(a); }
template <typename T> EDGS_INLINE T select(bool m, T a, T b) { return m ? a : b; }
// The mask of one Gaussian's code where it runs (every update of a taken branch): a plain `+=`.
struct Always {};
EDGS_INLINE Always operator&(Always, Always) { return {}; }
template <typename T, typename F> EDGS_INLINE void add_where(Always, T& acc, F term_fn) { acc += term_fn(); }
template <typename F> EDGS_INLINE void where(bool m, F body) {
    if (m) body(Always{});
}
template <typename F, typename G> EDGS_INLINE void where_else(bool m, F then_body, G else_body) {
    if (m) then_body(Always{});
    else else_body(Always{});
}

// What a comparison of T gives (Mask) and the type of the pixel radii (Radius); project_lanes.h for V.
template <typename T> struct LaneTypes {
    using Mask = bool;
    using Radius = int;
};

template <typename T> EDGS_INLINE void quat_to_rot(const T q[4], T R[3][3]) {
    T w = q[0], x = q[1], y = q[2], z = q[3];
    R[0][0] = 1 - 2 * (y * y + z * z);
    R[0][1] = 2 * (x * y - w * z);
    R[0][2] = 2 * (x * z + w * y);
    R[1][0] = 2 * (x * y + w * z);
    R[1][1] = 1 - 2 * (x * x + z * z);
    R[1][2] = 2 * (y * z - w * x);
    R[2][0] = 2 * (x * z - w * y);
    R[2][1] = 2 * (y * z + w * x);
    R[2][2] = 1 - 2 * (x * x + y * y);
}

// Normalise like torch.nn.functional.normalize (eps 1e-12). Returns the norm used.
template <typename T> EDGS_INLINE T normalize4(const T q[4], T out[4]) {
    T n = sqrt_of(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    T d = max_of(n, (T)1e-12);
    for (int i = 0; i < 4; ++i) out[i] = q[i] / d;
    return n;
}

// Real SH bases (gsplat / Sloan ordering) at unit direction (x, y, z), up to `degree`.
template <typename T> EDGS_INLINE void sh_bases(int degree, T x, T y, T z, T b[16]) {
    b[0] = (T)0.2820947917738781;
    if (degree < 1) return;
    const T c1 = (T)0.48860251190292;
    b[1] = -c1 * y;
    b[2] = c1 * z;
    b[3] = -c1 * x;
    if (degree < 2) return;
    const T a2 = (T)0.5462742152960395, b2 = (T)1.092548430592079;
    b[4] = a2 * (2 * x * y);
    b[5] = -b2 * z * y;
    b[6] = (T)0.9461746957575601 * z * z - (T)0.3153915652525201;
    b[7] = -b2 * z * x;
    b[8] = a2 * (x * x - y * y);
    if (degree < 3) return;
    const T A3 = (T)-0.5900435899266435, B3 = (T)1.445305721320277;
    const T C1 = (T)-2.285228997322329, C0 = (T)0.4570457994644658;
    const T D1 = (T)1.865881662950577, D0 = (T)-1.119528997770346;
    T fc = C1 * z * z + C0;
    b[9] = A3 * (3 * x * x * y - y * y * y);
    b[10] = B3 * z * (2 * x * y);
    b[11] = fc * y;
    b[12] = z * (D1 * z * z + D0);
    b[13] = fc * x;
    b[14] = B3 * z * (x * x - y * y);
    b[15] = A3 * (x * x * x - 3 * x * y * y);
}

// v_dir (w.r.t. the unit direction components) += sum_k v_b[k] dB_k/d(x,y,z).
template <typename T> EDGS_INLINE void sh_bases_vjp(int degree, T x, T y, T z, const T vb[16], T vd[3]) {
    if (degree < 1) return;
    const T c1 = (T)0.48860251190292;
    vd[1] += -c1 * vb[1];
    vd[2] += c1 * vb[2];
    vd[0] += -c1 * vb[3];
    if (degree < 2) return;
    const T a2 = (T)0.5462742152960395, b2 = (T)1.092548430592079;
    vd[0] += 2 * a2 * y * vb[4];
    vd[1] += 2 * a2 * x * vb[4];
    vd[1] += -b2 * z * vb[5];
    vd[2] += -b2 * y * vb[5];
    vd[2] += 2 * (T)0.9461746957575601 * z * vb[6];
    vd[0] += -b2 * z * vb[7];
    vd[2] += -b2 * x * vb[7];
    vd[0] += 2 * a2 * x * vb[8];
    vd[1] += -2 * a2 * y * vb[8];
    if (degree < 3) return;
    const T A3 = (T)-0.5900435899266435, B3 = (T)1.445305721320277;
    const T C1 = (T)-2.285228997322329, C0 = (T)0.4570457994644658;
    const T D1 = (T)1.865881662950577, D0 = (T)-1.119528997770346;
    T fc = C1 * z * z + C0;
    vd[0] += A3 * 6 * x * y * vb[9];
    vd[1] += A3 * (3 * x * x - 3 * y * y) * vb[9];
    vd[0] += 2 * B3 * z * y * vb[10];
    vd[1] += 2 * B3 * z * x * vb[10];
    vd[2] += 2 * B3 * x * y * vb[10];
    vd[1] += fc * vb[11];
    vd[2] += 2 * C1 * z * y * vb[11];
    vd[2] += (3 * D1 * z * z + D0) * vb[12];
    vd[0] += fc * vb[13];
    vd[2] += 2 * C1 * z * x * vb[13];
    vd[0] += 2 * B3 * z * x * vb[14];
    vd[1] += -2 * B3 * z * y * vb[14];
    vd[2] += B3 * (x * x - y * y) * vb[14];
    vd[0] += A3 * (3 * x * x - 3 * y * y) * vb[15];
    vd[1] += A3 * (-6 * x * y) * vb[15];
}

// Everything the forward computes for one (camera, Gaussian) pair, or 8 of them (T = lanes::V); the
// backward recomputes it. `visible` is project_one's result (the lanes' visibility mask).
template <typename T> struct Projected {
    typename LaneTypes<T>::Mask visible;
    T qn[4], qnorm, R[3][3], M[3][3], cov3[3][3];
    T p[3];            // camera-space mean
    T covc[3][3];      // camera-space covariance
    T J[2][3];
    typename LaneTypes<T>::Mask clamp_x, clamp_y;
    T tx, ty;
    T S0[2][2];        // 2D covariance before the blur
    T S[2][2];         // after + eps2d I
    T det0, det, comp, conic[3], mean2d[2], opac_eff;
    typename LaneTypes<T>::Radius rx, ry;
};

template <typename T> struct Camera {
    T R[3][3], t[3], fx, fy, cx, cy, centre[3];
    int width, height;
    void load(const T* viewmat, const T* K, int w, int h) {
        for (int i = 0; i < 3; ++i) {
            for (int j = 0; j < 3; ++j) R[i][j] = viewmat[i * 4 + j];
            t[i] = viewmat[i * 4 + 3];
        }
        for (int i = 0; i < 3; ++i) centre[i] = -(R[0][i] * t[0] + R[1][i] * t[1] + R[2][i] * t[2]);
        fx = K[0];
        fy = K[4];
        cx = K[2];
        cy = K[5];
        width = w;
        height = h;
    }
};

// ---- forward maths (project_one, lanes::project_lanes) ----

// p = Rc mean + t: a world point (3) in camera space.
template <typename T, typename S> EDGS_INLINE void world_to_camera(const Camera<S>& cam, const T mean[3], T p[3]) {
    for (int i = 0; i < 3; ++i) p[i] = cam.R[i][0] * mean[0] + cam.R[i][1] * mean[1] + cam.R[i][2] * mean[2] + cam.t[i];
}

// From the quaternion (wxyz, any norm) and the linear scales (3): o.qnorm, o.qn, the rotation o.R,
// o.M = R diag(scale), the world covariance o.cov3 = M M^T and the camera one o.covc = Rc cov3 Rc^T.
template <typename T, typename S>
EDGS_INLINE void covariance_in_camera(const Camera<S>& cam, const T quat[4], const T scale[3], Projected<T>& o) {
    o.qnorm = normalize4(quat, o.qn);
    quat_to_rot(o.qn, o.R);
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) o.M[i][j] = o.R[i][j] * scale[j];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) o.cov3[i][j] = o.M[i][0] * o.M[j][0] + o.M[i][1] * o.M[j][1] + o.M[i][2] * o.M[j][2];
    T tmp[3][3];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            tmp[i][j] = cam.R[i][0] * o.cov3[0][j] + cam.R[i][1] * o.cov3[1][j] + cam.R[i][2] * o.cov3[2][j];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            o.covc[i][j] = tmp[i][0] * cam.R[j][0] + tmp[i][1] * cam.R[j][1] + tmp[i][2] * cam.R[j][2];
}

// gsplat's guard band: x / z and y / z of the mean are clamped to the field of view plus 30 % of its
// half-width per side before the Jacobian is taken (units of x / z, y / z).
template <typename S> struct GuardBand {
    S x_pos, x_neg, y_pos, y_neg;
    EDGS_INLINE explicit GuardBand(const Camera<S>& cam) {
        const S W = (S)cam.width, H = (S)cam.height;
        const S tan_fovx = (S)0.5 * W / cam.fx, tan_fovy = (S)0.5 * H / cam.fy;
        x_pos = (W - cam.cx) / cam.fx + (S)0.3 * tan_fovx;
        x_neg = cam.cx / cam.fx + (S)0.3 * tan_fovx;
        y_pos = (H - cam.cy) / cam.fy + (S)0.3 * tan_fovy;
        y_neg = cam.cy / cam.fy + (S)0.3 * tan_fovy;
    }
};

// From o.p and o.covc: o.clamp_x / y and the clamped o.tx / ty (camera space), the perspective Jacobian
// o.J at (tx, ty, z), o.S0 = J covc J^T, o.mean2d (pixels), o.det0 = det S0, o.S = S0 + eps2d I, o.det.
template <typename T, typename S> EDGS_INLINE void screen_covariance(const Camera<S>& cam, S eps2d, Projected<T>& o) {
    const GuardBand<S> band(cam);
    T x = o.p[0], y = o.p[1], z = o.p[2];
    T rz = 1 / z, rz2 = rz * rz;
    T xr = x * rz, yr = y * rz;
    o.clamp_x = !((xr <= band.x_pos) & (xr >= -band.x_neg));
    o.clamp_y = !((yr <= band.y_pos) & (yr >= -band.y_neg));
    o.tx = z * min_of(band.x_pos, max_of(-band.x_neg, xr));
    o.ty = z * min_of(band.y_pos, max_of(-band.y_neg, yr));
    o.J[0][0] = cam.fx * rz; o.J[0][1] = 0; o.J[0][2] = -cam.fx * o.tx * rz2;
    o.J[1][0] = 0; o.J[1][1] = cam.fy * rz; o.J[1][2] = -cam.fy * o.ty * rz2;
    T JS[2][3];
    for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 3; ++j) JS[i][j] = o.J[i][0] * o.covc[0][j] + o.J[i][1] * o.covc[1][j] + o.J[i][2] * o.covc[2][j];
    for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 2; ++j) o.S0[i][j] = JS[i][0] * o.J[j][0] + JS[i][1] * o.J[j][1] + JS[i][2] * o.J[j][2];
    o.mean2d[0] = cam.fx * x * rz + cam.cx;
    o.mean2d[1] = cam.fy * y * rz + cam.cy;
    o.det0 = o.S0[0][0] * o.S0[1][1] - o.S0[0][1] * o.S0[1][0];
    o.S[0][0] = o.S0[0][0] + eps2d; o.S[0][1] = o.S0[0][1];
    o.S[1][0] = o.S0[1][0]; o.S[1][1] = o.S0[1][1] + eps2d;
    o.det = o.S[0][0] * o.S[1][1] - o.S[0][1] * o.S[1][0];
}

// o.comp (the antialiasing compensation sqrt(det0 / det), 1 without), o.opac_eff = opacity comp and
// o.conic = S^-1 as (xx, xy, yy).
template <typename T> EDGS_INLINE void opacity_and_conic(T opacity, bool antialiased, Projected<T>& o) {
    o.comp = antialiased ? sqrt_of(max_of((T)0, o.det0 / o.det)) : (T)1;
    o.opac_eff = opacity * o.comp;
    T inv_det = 1 / o.det;
    o.conic[0] = o.S[1][1] * inv_det;
    o.conic[1] = -(o.S[0][1] + o.S[1][0]) * (T)0.5 * inv_det;
    o.conic[2] = o.S[0][0] * inv_det;
}

// How many sigmas the drawn ellipse reaches (where opac_eff exp(-e^2 / 2) = ALPHA_MIN, at most 3.33), for
// one Gaussian (libm's log: the lanes call it lane by lane).
template <typename T> EDGS_INLINE T extent_sigmas(T opac_eff) {
    return std::min((T)3.33, std::sqrt(2 * std::log(opac_eff / (T)ALPHA_MIN)));
}

// The radius in pixels (before the cast to int) along an axis of 2D variance `var`.
template <typename T> EDGS_INLINE T radius_of(T extent, T var) { return ceil_of(extent * sqrt_of(var)); }

// The culling tests on the radii (pixels): both within radius_clip; the box mean2d +- r off the image.
template <typename T, typename S> EDGS_INLINE auto within_clip(T rx, T ry, S radius_clip) {
    return (rx <= radius_clip) & (ry <= radius_clip);
}
template <typename T, typename S> EDGS_INLINE auto off_screen(const Camera<S>& cam, const T mean2d[2], T rx, T ry) {
    const S W = (S)cam.width, H = (S)cam.height;
    return (mean2d[0] + rx <= 0) | (mean2d[0] - rx >= W) | (mean2d[1] + ry <= 0) | (mean2d[1] - ry >= H);
}

template <typename T>
inline void project_one(const Camera<T>& cam, const T* mean, const T* quat, const T* scale, T opacity, T eps2d,
                        T near_plane, T far_plane, T radius_clip, bool antialiased, Projected<T>& o) {
    o.visible = false;
    // opac_eff = opacity * comp with comp <= 1 is then below ALPHA_MIN too (e.g. lazy pruning's inert rows)
    if (!(opacity >= (T)ALPHA_MIN)) return;
    world_to_camera(cam, mean, o.p);
    T z = o.p[2];
    if (!(z >= near_plane && z <= far_plane)) return;
    covariance_in_camera(cam, quat, scale, o);
    screen_covariance(cam, eps2d, o);
    if (!(o.det > 0)) return;
    opacity_and_conic(opacity, antialiased, o);
    if (!(o.opac_eff >= (T)ALPHA_MIN)) return;
    T extent = extent_sigmas(o.opac_eff);
    T rxf = radius_of(extent, o.S[0][0]), ryf = radius_of(extent, o.S[1][1]);
    if (within_clip(rxf, ryf, radius_clip)) return;
    if (off_screen(cam, o.mean2d, rxf, ryf)) return;
    o.rx = (int)rxf;
    o.ry = (int)ryf;
    o.visible = true;
}

// ---- backward maths (project_bwd_gaussian in raster.cpp, lanes::geometry_bwd_lanes / sh_bwd_lanes) ----

// dL/dS (2x2) from dL/dconic (xx, xy, yy): conic = P = S^-1, so dL/dS = -P G P with G the symmetric
// gradient of the full inverse.
template <typename T> EDGS_INLINE void conic_vjp(const Projected<T>& o, const T v_conic[3], T VS[2][2]) {
    T inv_det = 1 / o.det;
    T P[2][2] = {{o.S[1][1] * inv_det, -o.S[0][1] * inv_det}, {-o.S[1][0] * inv_det, o.S[0][0] * inv_det}};
    T G[2][2] = {{v_conic[0], v_conic[1] * (T)0.5}, {v_conic[1] * (T)0.5, v_conic[2]}};
    T PG[2][2];
    for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 2; ++j) PG[i][j] = P[i][0] * G[0][j] + P[i][1] * G[1][j];
    for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 2; ++j) VS[i][j] = -(PG[i][0] * P[0][j] + PG[i][1] * P[1][j]);
}

// The antialiasing compensation's share of dL/dS from dL/dopac_eff (opac_eff = opacity comp, comp =
// sqrt(det0 / det)); it counts where comp > 0.
template <typename T> EDGS_INLINE void compensation_vjp(T opacity, T v_opac_eff, const Projected<T>& o, T dVS[2][2]) {
    T vcomp = opacity * v_opac_eff;
    T f = vcomp / (2 * o.comp);
    T a0 = f / o.det, a1 = f * o.det0 / (o.det * o.det);
    dVS[0][0] = a0 * o.S0[1][1] - a1 * o.S[1][1];
    dVS[1][1] = a0 * o.S0[0][0] - a1 * o.S[0][0];
    dVS[0][1] = -a0 * o.S0[1][0] + a1 * o.S[1][0];
    dVS[1][0] = -a0 * o.S0[0][1] + a1 * o.S[0][1];
}

// dL/dcovc (3x3) and dL/dJ (2x3) from dL/dS0 through S0 = J covc J^T.
template <typename T> EDGS_INLINE void screen_covariance_vjp(const Projected<T>& o, const T VS[2][2], T Vcovc[3][3], T VJ[2][3]) {
    T VSJ[2][3];
    for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 3; ++j) VSJ[i][j] = VS[i][0] * o.J[0][j] + VS[i][1] * o.J[1][j];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) Vcovc[i][j] = o.J[0][i] * VSJ[0][j] + o.J[1][i] * VSJ[1][j];
    for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 3; ++j)
            VJ[i][j] = 2 * (VSJ[i][0] * o.covc[0][j] + VSJ[i][1] * o.covc[1][j] + VSJ[i][2] * o.covc[2][j]);
}

// dL/dp (the camera-space mean, 3) from dL/dmean2d (pixels, 2), dL/ddepth and dL/dJ; J's last column
// depends on tx (ty): on x (y) inside the guard band, on z where clamped. Each term stays in the lambda
// its branch runs (one basic block with its sum: the same FMAs as before the maths was shared).
template <typename T, typename S>
EDGS_INLINE void camera_mean_vjp(const Camera<S>& cam, const Projected<T>& o, const T v_mean2d[2], T v_depth, const T VJ[2][3],
                            T vp[3]) {
    T x = o.p[0], y = o.p[1], z = o.p[2];
    T rz = 1 / z, rz2 = rz * rz, rz3 = rz2 * rz;
    for (int i = 0; i < 3; ++i) vp[i] = 0;
    T vmx = v_mean2d[0], vmy = v_mean2d[1];
    vp[0] += cam.fx * rz * vmx;
    vp[1] += cam.fy * rz * vmy;
    vp[2] += -(cam.fx * x * vmx + cam.fy * y * vmy) * rz2;
    vp[2] += v_depth;
    where_else(
        !o.clamp_x, [&](auto m) EDGS_LAMBDA { add_where(m, vp[0], [&]() EDGS_LAMBDA { return -cam.fx * rz2 * VJ[0][2]; }); },
        [&](auto m) EDGS_LAMBDA { add_where(m, vp[2], [&]() EDGS_LAMBDA { return -cam.fx * rz3 * VJ[0][2] * o.tx; }); });
    where_else(
        !o.clamp_y, [&](auto m) EDGS_LAMBDA { add_where(m, vp[1], [&]() EDGS_LAMBDA { return -cam.fy * rz2 * VJ[1][2]; }); },
        [&](auto m) EDGS_LAMBDA { add_where(m, vp[2], [&]() EDGS_LAMBDA { return -cam.fy * rz3 * VJ[1][2] * o.ty; }); });
    vp[2] += -cam.fx * rz2 * VJ[0][0] - cam.fy * rz2 * VJ[1][1] + 2 * cam.fx * o.tx * rz3 * VJ[0][2] +
             2 * cam.fy * o.ty * rz3 * VJ[1][2];
}

// dL/dx (world, 3) from dL/d(Rc x): Rc^T v.
template <typename T, typename S> EDGS_INLINE void camera_to_world_vjp(const Camera<S>& cam, const T v[3], T out[3]) {
    for (int i = 0; i < 3; ++i) out[i] = cam.R[0][i] * v[0] + cam.R[1][i] * v[1] + cam.R[2][i] * v[2];
}

// dL/dcov3 = Rc^T dL/dcovc Rc (covc = Rc cov3 Rc^T).
template <typename T, typename S>
EDGS_INLINE void covariance_to_world_vjp(const Camera<S>& cam, const T Vcovc[3][3], T Vcov[3][3]) {
    T tmp[3][3];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            tmp[i][j] = cam.R[0][i] * Vcovc[0][j] + cam.R[1][i] * Vcovc[1][j] + cam.R[2][i] * Vcovc[2][j];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            Vcov[i][j] = tmp[i][0] * cam.R[0][j] + tmp[i][1] * cam.R[1][j] + tmp[i][2] * cam.R[2][j];
}

// dL/dscale (3) and dL/dR (3x3) from dL/dcov3 through cov3 = M M^T, M = R diag(scale).
template <typename T>
EDGS_INLINE void scale_rotation_vjp(const Projected<T>& o, const T scale[3], const T Vcov[3][3], T vscale[3], T VR[3][3]) {
    T VM[3][3];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            VM[i][j] = (Vcov[i][0] + Vcov[0][i]) * o.M[0][j] + (Vcov[i][1] + Vcov[1][i]) * o.M[1][j] +
                       (Vcov[i][2] + Vcov[2][i]) * o.M[2][j];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) VR[i][j] = VM[i][j] * scale[j];
    for (int j = 0; j < 3; ++j) vscale[j] = VM[0][j] * o.R[0][j] + VM[1][j] * o.R[1][j] + VM[2][j] * o.R[2][j];
}

// dL/dqn (the unit quaternion, wxyz) from dL/dR through quat_to_rot.
template <typename T> EDGS_INLINE void quat_to_rot_vjp(const T qn[4], const T VR[3][3], T vq[4]) {
    T w = qn[0], qx = qn[1], qy = qn[2], qz = qn[3];
    vq[0] = 2 * (-qz * VR[0][1] + qy * VR[0][2] + qz * VR[1][0] - qx * VR[1][2] - qy * VR[2][0] + qx * VR[2][1]);
    vq[1] = 2 * (qy * VR[0][1] + qz * VR[0][2] + qy * VR[1][0] - w * VR[1][2] + qz * VR[2][0] + w * VR[2][1]) -
            4 * qx * (VR[1][1] + VR[2][2]);
    vq[2] = 2 * (qx * VR[0][1] + w * VR[0][2] + qx * VR[1][0] + qz * VR[1][2] - w * VR[2][0] + qz * VR[2][1]) -
            4 * qy * (VR[0][0] + VR[2][2]);
    vq[3] = 2 * (-w * VR[0][1] + qx * VR[0][2] + w * VR[1][0] + qy * VR[1][2] + qx * VR[2][0] + qy * VR[2][1]) -
            4 * qz * (VR[0][0] + VR[1][1]);
}

// a . b for D = 3 or 4 (written out: a loop gives other FMAs)
template <int D, typename T> EDGS_INLINE T dot_of(const T a[D], const T b[D]) {
    if constexpr (D == 3) return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    else return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3];
}

// acc (D) += dL/dx where `vis`, through u = x / max(|x|, 1e-12) from v = dL/du: (v - u (u . v)) / len where
// len = |x| > 1e-12, else v / small.
template <int D, typename T, typename Mask>
EDGS_INLINE void add_unit_vector_vjp(const T v[D], const T u[D], T len, T small, Mask vis, T acc[D]) {
    where_else(
        len > (T)1e-12,
        [&](auto away) EDGS_LAMBDA {
            T dot = dot_of<D>(v, u);
            for (int i = 0; i < D; ++i) add_where(vis & away, acc[i], [&]() EDGS_LAMBDA { return (v[i] - u[i] * dot) / len; });
        },
        [&](auto near) EDGS_LAMBDA {
            for (int i = 0; i < D; ++i) add_where(vis & near, acc[i], [&]() EDGS_LAMBDA { return v[i] / small; });
        });
}

// Adds to the gradient sums of a Gaussian (mean: world, 3; scale, 3; quat: as given, any norm, 4; opacity),
// where `vis`, those of one camera from dL/d(mean2d (2), depth, conic (3), opac_eff) of its projection o.
// Each sum is added where its terms are computed (an FMA with the last product, as before the maths was
// shared); the sums are separate arrays, not one struct, for the same reason (gcc compiled the scalar path
// differently with a struct).
template <typename T, typename S, typename Mask>
EDGS_INLINE void geometry_vjp(const Camera<S>& cam, const Projected<T>& o, const T scale[3], T opacity, bool antialiased,
                              const T v_mean2d[2], T v_depth, const T v_conic[3], T v_opac_eff, Mask vis, T mean_grad[3],
                              T scale_grad[3], T quat_grad[4], T& opacity_grad) {
    T VS[2][2];
    conic_vjp(o, v_conic, VS);
    add_where(vis, opacity_grad, [&]() EDGS_LAMBDA { return v_opac_eff * o.comp; });
    if (antialiased)
        where(o.comp > 0, [&](auto m) EDGS_LAMBDA {
            T dVS[2][2];
            compensation_vjp(opacity, v_opac_eff, o, dVS);
            for (int i = 0; i < 2; ++i)
                for (int j = 0; j < 2; ++j) add_where(m, VS[i][j], [&]() EDGS_LAMBDA { return dVS[i][j]; });
        });
    T Vcovc[3][3], VJ[2][3], vp[3], vmean[3], Vcov[3][3], vscale[3], VR[3][3], vq[4];
    screen_covariance_vjp(o, VS, Vcovc, VJ);
    camera_mean_vjp(cam, o, v_mean2d, v_depth, VJ, vp);
    camera_to_world_vjp(cam, vp, vmean);
    for (int i = 0; i < 3; ++i) add_where(vis, mean_grad[i], [&]() EDGS_LAMBDA { return vmean[i]; });
    covariance_to_world_vjp(cam, Vcovc, Vcov);
    scale_rotation_vjp(o, scale, Vcov, vscale, VR);
    for (int i = 0; i < 3; ++i) add_where(vis, scale_grad[i], [&]() EDGS_LAMBDA { return vscale[i]; });
    quat_to_rot_vjp(o.qn, VR, vq);
    add_unit_vector_vjp<4>(vq, o.qn, o.qnorm, (T)1e-12, vis, quat_grad);
}

// ---- spherical harmonics (forward and backward, both paths) ----

// The view direction from the camera centre to a world mean (3): u (unit, or 0 at the centre), len =
// |mean - centre| and n = max(len, 1e-12).
template <typename T> struct ViewDir {
    T u[3], len, n;
    template <typename S> EDGS_INLINE ViewDir(const Camera<S>& cam, const T mean[3]) {
        T d[3] = {mean[0] - cam.centre[0], mean[1] - cam.centre[1], mean[2] - cam.centre[2]};
        len = sqrt_of(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
        n = max_of(len, (T)1e-12);
        for (int i = 0; i < 3; ++i) u[i] = d[i] / n;
    }
};

// Channel ch before the +0.5 offset and the clamp at 0: sum over the nb bands of b_k coef(k, ch)
// (coef: a callable giving band k's coefficient of channel ch).
template <typename T, typename Coef> EDGS_INLINE T sh_sum(const T b[16], int nb, int ch, Coef coef) {
    T s = 0;
    for (int k = 0; k < nb; ++k) s += b[k] * coef(k, ch);
    return s;
}

// colors (3) = max(sh_sum + 0.5, 0) at the view direction.
template <typename T, typename Coef>
EDGS_INLINE void sh_colors(int degree, int nb, const ViewDir<T>& dir, Coef coef, T colors[3]) {
    T b[16];
    sh_bases(degree, dir.u[0], dir.u[1], dir.u[2], b);
    for (int ch = 0; ch < 3; ++ch) colors[ch] = max_of(sh_sum(b, nb, ch, coef) + (T)0.5, (T)0);
}

// The SH part of the backward for one camera, added where `vis` (true for one Gaussian): from dL/dcolors (3)
// to the coefficients' gradient sums, coef_grad(k, ch) (a reference), and to the mean's, mean_grad (3),
// through the view direction.
template <typename T, typename Coef, typename CoefGrad, typename Mask>
EDGS_INLINE void sh_vjp(int degree, int nb, const ViewDir<T>& dir, Coef coef, const T v_colors[3], Mask vis,
                        CoefGrad coef_grad, T mean_grad[3]) {
    T b[16];
    sh_bases(degree, dir.u[0], dir.u[1], dir.u[2], b);
    T vraw[3];  // the clamp at 0 passes the gradient where the sum + 0.5 >= 0
    for (int ch = 0; ch < 3; ++ch) vraw[ch] = select(sh_sum(b, nb, ch, coef) + (T)0.5 >= 0, v_colors[ch], (T)0);
    T vb[16];
    for (int k = 0; k < nb; ++k) {
        vb[k] = 0;
        for (int ch = 0; ch < 3; ++ch) {
            add_where(vis, coef_grad(k, ch), [&]() EDGS_LAMBDA { return b[k] * vraw[ch]; });
            vb[k] += coef(k, ch) * vraw[ch];
        }
    }
    T vu[3] = {0, 0, 0};
    sh_bases_vjp(degree, dir.u[0], dir.u[1], dir.u[2], vb, vu);
    add_unit_vector_vjp<3>(vu, dir.u, dir.len, dir.n, vis, mean_grad);
}

// SH bands 1.. kept apart from band 0 (gsplat's sh0 / shN parameters, no concatenation): coef [N, K, 3]
// and its gradient grad (same shape); coef == nullptr when the array `sh` holds every band.
template <typename T> struct ShRest {
    const T* coef = nullptr;
    int K = 0;
    T* grad = nullptr;
};

// The inputs of project_fwd / project_bwd (raster.cpp), as the per-Gaussian and the per-block code read
// them: N Gaussians, C cameras, sh [N, K, 3] (camera c's at c * sh_cam_stride when that is not 0) of which
// the first nb = (sh_degree + 1)^2 bands count.
template <typename T> struct ProjectArgs {
    int64_t N;
    int C;
    const T *means, *quats, *scales, *opacities, *sh;
    int K, sh_degree, nb;
    int64_t sh_cam_stride;
    const Camera<T>* cams;
    T eps2d, near_plane, far_plane, radius_clip;
    bool antialiased;
    ShRest<T> rest;
};

// project_fwd's outputs, entry e = c N + g: radii [C, N, 2], means2d [C, N, 2], depths [C, N],
// conics [C, N, 3], opac_eff [C, N], colors [C, N, 3] (or nullptr).
template <typename T> struct ProjectOut {
    int32_t* radii;
    T *means2d, *depths, *conics, *opac_eff, *colors;
};

// project_bwd's inputs (the forward's radii, the outputs' gradients, shapes as ProjectOut) and outputs
// (gradients of means [N, 3], quats [N, 4], scales [N, 3], opacities [N], sh (its shape)).
template <typename T> struct ProjectGrads {
    const int32_t* radii;
    const T *v_means2d, *v_depths, *v_conics, *v_opac_eff, *v_colors;
    T *g_means, *g_quats, *g_scales, *g_opacities, *g_sh;
};

}  // namespace edgs
