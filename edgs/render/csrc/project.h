// EWA projection of 3D Gaussians and spherical-harmonics colours, forward and hand-written backward.
// Conventions are gsplat 1.5.3's (world-to-camera 4x4 row-major viewmats, OpenCV axes, K in pixels,
// wxyz quaternions normalised inside, linear scales, conic = inverse of the blurred 2D covariance).
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>

namespace edgs {

constexpr double ALPHA_MIN = 1.0 / 255.0;

template <typename T> struct Mat3 {
    T m[3][3];
};

template <typename T> inline void quat_to_rot(const T q[4], T R[3][3]) {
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
template <typename T> inline T normalize4(const T q[4], T out[4]) {
    T n = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    T d = std::max(n, (T)1e-12);
    for (int i = 0; i < 4; ++i) out[i] = q[i] / d;
    return n;
}

// Real SH bases (gsplat / Sloan ordering) at unit direction (x, y, z), up to `degree`.
template <typename T> inline void sh_bases(int degree, T x, T y, T z, T b[16]) {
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
template <typename T> inline void sh_bases_vjp(int degree, T x, T y, T z, const T vb[16], T vd[3]) {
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

// Everything the forward computes for one (camera, Gaussian) pair; the backward recomputes it.
template <typename T> struct Projected {
    bool visible;
    T qn[4], qnorm, R[3][3], M[3][3], cov3[3][3];
    T p[3];            // camera-space mean
    T covc[3][3];      // camera-space covariance
    T J[2][3];
    bool clamp_x, clamp_y;
    T tx, ty;
    T S0[2][2];        // 2D covariance before the blur
    T S[2][2];         // after + eps2d I
    T det0, det, comp, conic[3], mean2d[2], opac_eff;
    int rx, ry;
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

template <typename T>
inline void project_one(const Camera<T>& cam, const T* mean, const T* quat, const T* scale, T opacity, T eps2d,
                        T near_plane, T far_plane, T radius_clip, bool antialiased, Projected<T>& o) {
    o.visible = false;
    // opac_eff = opacity * comp with comp <= 1 is then below ALPHA_MIN too (e.g. lazy pruning's inert rows)
    if (!(opacity >= (T)ALPHA_MIN)) return;
    for (int i = 0; i < 3; ++i) o.p[i] = cam.R[i][0] * mean[0] + cam.R[i][1] * mean[1] + cam.R[i][2] * mean[2] + cam.t[i];
    T z = o.p[2];
    if (!(z >= near_plane && z <= far_plane)) return;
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
    T W = (T)cam.width, H = (T)cam.height;
    T tan_fovx = (T)0.5 * W / cam.fx, tan_fovy = (T)0.5 * H / cam.fy;
    T lim_x_pos = (W - cam.cx) / cam.fx + (T)0.3 * tan_fovx;
    T lim_x_neg = cam.cx / cam.fx + (T)0.3 * tan_fovx;
    T lim_y_pos = (H - cam.cy) / cam.fy + (T)0.3 * tan_fovy;
    T lim_y_neg = cam.cy / cam.fy + (T)0.3 * tan_fovy;
    T x = o.p[0], y = o.p[1];
    T rz = 1 / z, rz2 = rz * rz;
    T xr = x * rz, yr = y * rz;
    o.clamp_x = !(xr <= lim_x_pos && xr >= -lim_x_neg);
    o.clamp_y = !(yr <= lim_y_pos && yr >= -lim_y_neg);
    o.tx = z * std::min(lim_x_pos, std::max(-lim_x_neg, xr));
    o.ty = z * std::min(lim_y_pos, std::max(-lim_y_neg, yr));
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
    if (!(o.det > 0)) return;
    o.comp = antialiased ? std::sqrt(std::max((T)0, o.det0 / o.det)) : (T)1;
    o.opac_eff = opacity * o.comp;
    T inv_det = 1 / o.det;
    o.conic[0] = o.S[1][1] * inv_det;
    o.conic[1] = -(o.S[0][1] + o.S[1][0]) * (T)0.5 * inv_det;
    o.conic[2] = o.S[0][0] * inv_det;
    if (!(o.opac_eff >= (T)ALPHA_MIN)) return;
    T extend = std::min((T)3.33, std::sqrt(2 * std::log(o.opac_eff / (T)ALPHA_MIN)));
    T rxf = std::ceil(extend * std::sqrt(o.S[0][0]));
    T ryf = std::ceil(extend * std::sqrt(o.S[1][1]));
    if (rxf <= radius_clip && ryf <= radius_clip) return;
    if (o.mean2d[0] + rxf <= 0 || o.mean2d[0] - rxf >= W || o.mean2d[1] + ryf <= 0 || o.mean2d[1] - ryf >= H) return;
    o.rx = (int)rxf;
    o.ry = (int)ryf;
    o.visible = true;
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
