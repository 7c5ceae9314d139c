// The trajectory side of the fused generation objective on the CPU (torchmove.kinematics.traj):
//
//   traj_q        q (J, M, A) = (q_start + base) + sum_i D_i u_i       (Problem.q_T)
//   traj_grad_u   dL/du (A, J, p) = sum_m dL/dq (J, m, A) D (m, J, p)  (Problem.grad_u_T)
//   traj_features the HMM features x (M, 6, A): hand position fk(q) / reach (the product of exponentials over the
//                 chain's stages, as kinematics.kernel.PositionKernel) and the finite-difference velocity (as
//                 kinematics.features.fd_velocity_into), keeping the stages' cosines and sines for the backward
//   traj_backward dL/dq (J, M, A) from dL/dx (M, 6, A): the transposed stencil, then the kernel's analytic
//                 backward (the inward vectors are recomputed from the kept cosines and sines, or with
//                 traj_features(..., save=False) from qT itself by the forward's code: the same bits)
//
// Row independence: the batch (A, the last, contiguous dimension) is processed in vectors of W lanes; the tail is
// padded into a full vector and goes through the same vector code, so every request gets the same operations
// in the same order whatever the batch it is in (no reduction runs across requests).
//
// The kinematics is evaluated in float64 for both storage types (float32 inputs are widened on load, the outputs
// rounded on store); the sums of q_T and grad_u_T run in the storage type, as the Python path's.
// sin / cos: Cody-Waite reduction by pi/2 and the fdlibm kernels (within ~1 ulp except near the zeros of
// large arguments, where the error is ~1e-25 absolute); lanes with
// |x| > 2^19 or not finite use std::sin / std::cos.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/csrc/utils/pybind.h>

#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <mutex>
#include <new>
#include <vector>

namespace tmtraj {

// ------------------------------------------------------------------------------------------ output memory
// The outputs (qT, x, the kept cosines and sines, dL/dqT: 3-6 MB each at A = 1,000) are allocated and freed
// once per objective evaluation. glibc returns such blocks to the OS when several are freed together and the
// next call faults the pages in again (measured on the 2-core machine: q_T 2.8 ms instead of 0.6). The
// blocks of at least 1 MiB freed last (up to 8, at most 256 MiB together: larger batches pay the faults, which
// are small against their compute) are therefore kept and reused by a request of a size within a factor 2;
// traj_release_cache() (torchmove.hmm.fused.release_cache()) frees them.
struct Blocks {
    std::mutex mu;
    std::vector<std::pair<void*, size_t>> free;   // oldest first
};
Blocks& blocks() {
    static Blocks* b = new Blocks();   // never destroyed: tensors may be freed at exit
    return *b;
}
constexpr size_t BLOCK_MIN = size_t(1) << 20;
constexpr size_t BLOCK_KEEP = 8;
constexpr size_t BLOCK_KEEP_BYTES = size_t(256) << 20;

void* block_take(size_t bytes, size_t* got) {
    Blocks& b = blocks();
    {
        std::lock_guard<std::mutex> lk(b.mu);
        int best = -1;
        for (size_t i = 0; i < b.free.size(); ++i) {
            const size_t n = b.free[i].second;
            if (n >= bytes && n / 2 <= bytes && (best < 0 || n < b.free[(size_t)best].second)) best = (int)i;
        }
        if (best >= 0) {
            void* p = b.free[(size_t)best].first;
            *got = b.free[(size_t)best].second;
            b.free.erase(b.free.begin() + best);
            return p;
        }
    }
    const size_t n = (bytes + 63) / 64 * 64;
    void* p = std::aligned_alloc(64, n);
    if (!p) throw std::bad_alloc();
    *got = n;
    return p;
}

void block_give(void* p, size_t n) {
    void* drop = nullptr;
    {
        Blocks& b = blocks();
        std::lock_guard<std::mutex> lk(b.mu);
        if (n > BLOCK_KEEP_BYTES) {
            drop = p;
        } else {
            b.free.emplace_back(p, n);
            size_t total = 0;
            for (auto& e : b.free) total += e.second;
            while (b.free.size() > BLOCK_KEEP || total > BLOCK_KEEP_BYTES) {   // drop the oldest
                total -= b.free.front().second;
                std::free(b.free.front().first);
                b.free.erase(b.free.begin());
            }
        }
    }
    std::free(drop);
}

int64_t release_cache() {
    std::vector<std::pair<void*, size_t>> all;
    {
        Blocks& b = blocks();
        std::lock_guard<std::mutex> lk(b.mu);
        all.swap(b.free);
    }
    int64_t n = 0;
    for (auto& e : all) { n += (int64_t)e.second; std::free(e.first); }
    return n;
}

// an uninitialised contiguous tensor, from the kept blocks when it is large
at::Tensor empty_out(at::IntArrayRef sizes, const at::TensorOptions& opt) {
    int64_t numel = 1;
    for (int64_t s : sizes) numel *= s;
    const size_t bytes = (size_t)numel * at::elementSize(at::typeMetaToScalarType(opt.dtype()));
    if (bytes < BLOCK_MIN) return at::empty(sizes, opt);
    size_t got = 0;
    void* p = block_take(bytes, &got);
    return at::from_blob(p, sizes, [got](void* q) { block_give(q, got); }, opt);
}

#if defined(__AVX2__)
constexpr int VB = 32;
#else
constexpr int VB = 16;
#endif

typedef double Vd __attribute__((vector_size(VB)));
typedef int64_t Vi __attribute__((vector_size(VB)));
constexpr int W = VB / 8;   // lanes of the float64 kinematics

template <typename S> struct VS;
template <> struct VS<double> { typedef double V __attribute__((vector_size(VB))); static constexpr int W = VB / 8; };
template <> struct VS<float> { typedef float V __attribute__((vector_size(VB))); static constexpr int W = VB / 4; };

// --------------------------------------------------------------------------------------------- sin and cos
inline void vsincos(Vd x, Vd& s_out, Vd& c_out) {
    const double magic = 6755399441055744.0;            // 1.5 * 2^52
    const double pio2_1 = 1.57079632673412561417e+00;   // first 33 bits of pi/2
    const double pio2_2 = 6.07710050630396597660e-11;   // next 33 bits
    const double pio2_3 = 2.02226624871116645580e-21;   // next 33 bits
    Vd t = x * 6.36619772367581382433e-01 + magic;
    Vd n = t - magic;                                     // round(x * 2/pi)
    Vd r = x - n * pio2_1;                               // exact for |n| < 2^20
    r = r - n * pio2_2;
    r = r - n * pio2_3;
    Vd z = r * r;
    // sin: fdlibm __kernel_sin(r, 0)
    Vd v = z * r;
    Vd sp = z * (z * (z * (z * 1.58969099521155010221e-10 - 2.50507602534068634195e-08) + 2.75573137070700676789e-06)
                 - 1.98412698298579493134e-04) + 8.33333333332248946124e-03;
    Vd sn = r + v * (z * sp - 1.66666666666666324348e-01);
    sn = (r == 0) ? r : sn;                               // sin(-0) = -0
    // cos: fdlibm __kernel_cos(r, 0)
    Vd w2 = z * z;
    Vd cr = z * (z * (z * 2.48015872894767294178e-05 - 1.38888888888741095749e-03) + 4.16666666666666019037e-02) +
            w2 * w2 * (z * (z * -1.13596475577881948265e-11 + 2.08757232129817482790e-09) - 2.75573143513906633035e-07);
    Vd hz = 0.5 * z;
    Vd one = Vd{} + 1.0;
    Vd wc = one - hz;
    Vd cs = wc + (((one - wc) - hz) + z * cr);
    Vi q = (Vi)t - (Vi)(Vd{} + magic);                  // the quadrant, n mod 4 in the low bits
    Vi q1 = (q & 1) != 0;
    Vi q2 = (q & 2) != 0;
    Vi q3 = ((q + 1) & 2) != 0;
    Vd s = q1 ? cs : sn;
    Vd c = q1 ? sn : cs;
    s = q2 ? -s : s;
    c = q3 ? -c : c;
    Vd ax = x < 0 ? -x : x;
    Vi big = (ax <= 524288.0) == 0;                         // |x| > 2^19 or NaN / inf: the library functions
    bool any = false;
    for (int l = 0; l < W; ++l) any |= big[l] != 0;
    if (any) {
        for (int l = 0; l < W; ++l)
            if (big[l]) { s[l] = std::sin(x[l]); c[l] = std::cos(x[l]); }
    }
    s_out = s;
    c_out = c;
}

// ------------------------------------------------------------------------------------------------ stages
struct St {
    bool rev, direct, aligned;
    double w[3], c[3], m, b;
    int src, sig_i, sig_j;
    double sig;
    int ai, aj;
};

// table (K, 14) float64: rev, w0..2, c0..2, src, m, b, aligned, sign, i, j
std::vector<St> stages_of(const at::Tensor& table) {
    TORCH_CHECK(table.dim() == 2 && table.size(1) == 14 && table.scalar_type() == at::kDouble,
                "stage table must be (K, 14) float64");
    auto t = table.contiguous();
    const double* p = t.data_ptr<double>();
    std::vector<St> out((size_t)t.size(0));
    for (int64_t k = 0; k < t.size(0); ++k) {
        const double* r = p + 14 * k;
        St& s = out[(size_t)k];
        s.rev = r[0] != 0;
        for (int a = 0; a < 3; ++a) { s.w[a] = r[1 + a]; s.c[a] = r[4 + a]; }
        s.src = (int)r[7];
        s.m = r[8];
        s.b = r[9];
        s.direct = s.m == 1.0 && s.b == 0.0;
        s.aligned = r[10] != 0;
        s.sig = r[11];
        s.ai = (int)r[12];
        s.aj = (int)r[13];
    }
    return out;
}

inline Vd pick(int i, Vd a, Vd b, Vd c) { return i == 0 ? a : (i == 1 ? b : c); }

// rotate v by the stage's angle with cosine c and sine sgn * s (v in three registers: the axis-aligned cases
// are compiled per plane, so no runtime index touches v)
template <int I, int J>
inline void rot_plane(Vd* v, Vd c, Vd s, double sig) {
    Vd vi = v[I], vj = v[J];
    v[I] = c * vi - (s * vj) * sig;
    v[J] = (s * vi) * sig + c * vj;
}

inline void rotate(const St& st, Vd& v0, Vd& v1, Vd& v2, Vd c, Vd s, double sgn) {
    if (st.aligned) {
        Vd v[3] = {v0, v1, v2};
        const double sig = st.sig * sgn;
        if (st.ai == 1 && st.aj == 2) rot_plane<1, 2>(v, c, s, sig);
        else if (st.ai == 2 && st.aj == 0) rot_plane<2, 0>(v, c, s, sig);
        else if (st.ai == 0 && st.aj == 1) rot_plane<0, 1>(v, c, s, sig);
        else if (st.ai == 2 && st.aj == 1) rot_plane<2, 1>(v, c, s, sig);
        else if (st.ai == 0 && st.aj == 2) rot_plane<0, 2>(v, c, s, sig);
        else rot_plane<1, 0>(v, c, s, sig);
        v0 = v[0]; v1 = v[1]; v2 = v[2];
        return;
    }
    const double* w = st.w;
    Vd d = v0 * w[0] + v1 * w[1] + v2 * w[2];
    Vd cr0 = v2 * w[1] - v1 * w[2], cr1 = v0 * w[2] - v2 * w[0], cr2 = v1 * w[0] - v0 * w[1];
    Vd u0 = v0 - d * w[0], u1 = v1 - d * w[1], u2 = v2 - d * w[2];
    v0 = (c * u0 + (s * cr0) * sgn) + d * w[0];
    v1 = (c * u1 + (s * cr1) * sgn) + d * w[1];
    v2 = (c * u2 + (s * cr2) * sgn) + d * w[2];
}

typedef float Vh __attribute__((vector_size(VB / 2)));   // W floats

// W values from p (n <= W of them, the other lanes 0) as float64 lanes, and back
template <typename S> inline Vd load_d(const S* p, int n);
template <> inline Vd load_d<double>(const double* p, int n) {
    Vd v = Vd{};
    if (n == W) std::memcpy(&v, p, sizeof(Vd));
    else for (int l = 0; l < n; ++l) v[l] = p[l];
    return v;
}
template <> inline Vd load_d<float>(const float* p, int n) {
    Vh h = Vh{};
    if (n == W) std::memcpy(&h, p, sizeof(Vh));
    else for (int l = 0; l < n; ++l) h[l] = p[l];
    return __builtin_convertvector(h, Vd);
}
template <typename S> inline void store_d(S* p, Vd v, int n);
template <> inline void store_d<double>(double* p, Vd v, int n) {
    if (n == W) std::memcpy(p, &v, sizeof(Vd));
    else for (int l = 0; l < n; ++l) p[l] = v[l];
}
template <> inline void store_d<float>(float* p, Vd v, int n) {
    Vh h = __builtin_convertvector(v, Vh);
    if (n == W) std::memcpy(p, &h, sizeof(Vh));
    else for (int l = 0; l < n; ++l) p[l] = h[l];
}

// ------------------------------------------------------------------------------------------ inward pass
// The stages from the end link inwards on one block of W lanes at instant m: the hand position (v0, v1, v2)
// and, per stage k, its cosine and sine (prismatic: the displacement and 0) in cs[2k], cs[2k + 1] and, when vk
// is given, the inward vector after it in vk[3k..3k+2]. qv, cj, sj: J vectors of scratch.
template <typename S>
inline void inward(const std::vector<St>& st, const std::vector<char>& need, const S* qp, int64_t J, int64_t M,
                   int64_t A, int64_t m, int64_t a0, int n, Vd* qv, Vd* cj, Vd* sj, Vd* cs, Vd* vk,
                   Vd& v0, Vd& v1, Vd& v2) {
    for (int64_t j = 0; j < J; ++j) {
        qv[j] = load_d(qp + (j * M + m) * A + a0, n);
        if (need[(size_t)j]) vsincos(qv[j], sj[j], cj[j]);
    }
    const int K = (int)st.size();
    v0 = Vd{}; v1 = Vd{}; v2 = Vd{};
    for (int k = K - 1; k >= 0; --k) {
        const St& s = st[(size_t)k];
        v0 = v0 + s.c[0]; v1 = v1 + s.c[1]; v2 = v2 + s.c[2];
        Vd ph = qv[s.src];
        if (!s.direct) {
            ph = ph * s.m;
            if (s.b != 0.0) ph = ph + s.b;
        }
        Vd c, sn;
        if (s.rev) {
            if (s.direct) { c = cj[s.src]; sn = sj[s.src]; }
            else vsincos(ph, sn, c);
            rotate(s, v0, v1, v2, c, sn, 1.0);
        } else {
            v0 = v0 + ph * s.w[0]; v1 = v1 + ph * s.w[1]; v2 = v2 + ph * s.w[2];
            c = ph; sn = Vd{};
        }
        cs[2 * k] = c;
        cs[2 * k + 1] = sn;
        if (vk) { vk[3 * k] = v0; vk[3 * k + 1] = v1; vk[3 * k + 2] = v2; }
    }
}

// ---------------------------------------------------------------------------------------------- features
// qT (J, M, A) contiguous; returns x (M, 6, A) and saved (M, nb, K, 2, W) float64
template <typename S>
std::vector<at::Tensor> features_t(const at::Tensor& qT_, const std::vector<St>& st, double inv_r, double h,
                                   bool save) {
    auto qT = qT_.contiguous();
    const int64_t J = qT.size(0), M = qT.size(1), A = qT.size(2);
    const int K = (int)st.size();
    const int64_t nb = (A + W - 1) / W;
    at::Tensor x = empty_out({M, 6, A}, qT.options());
    at::Tensor saved = save ? empty_out({M, nb, (int64_t)K, 2, (int64_t)W}, qT.options().dtype(at::kDouble))
                            : qT;   // without the kept cosines and sines the backward recomputes them from qT
    const S* qp = qT.data_ptr<S>();
    S* xp = x.data_ptr<S>();
    double* sp = save ? saved.data_ptr<double>() : nullptr;
    std::vector<char> need((size_t)J, 0);
    for (const St& s : st)
        if (s.rev && s.direct) need[(size_t)s.src] = 1;
    at::parallel_for(0, M * nb, 16, [&](int64_t b0, int64_t b1) {
        std::vector<Vd> qv((size_t)J), cj((size_t)J), sj((size_t)J), cs((size_t)(2 * K));
        for (int64_t blk = b0; blk < b1; ++blk) {
            const int64_t m = blk / nb, a0 = (blk % nb) * W;
            const int n = (int)std::min<int64_t>(W, A - a0);
            Vd v0, v1, v2;
            inward<S>(st, need, qp, J, M, A, m, a0, n, qv.data(), cj.data(), sj.data(), cs.data(), nullptr, v0, v1, v2);
            if (save) std::memcpy(sp + blk * (int64_t)K * 2 * W, cs.data(), sizeof(Vd) * 2 * K);
            store_d(xp + (m * 6 + 0) * A + a0, v0 * inv_r, n);
            store_d(xp + (m * 6 + 1) * A + a0, v1 * inv_r, n);
            store_d(xp + (m * 6 + 2) * A + a0, v2 * inv_r, n);
        }
    });
    // velocities from the (stored) normalised positions, fd_velocity_into's stencil
    at::parallel_for(0, M * nb, 16, [&](int64_t b0, int64_t b1) {
        for (int64_t blk = b0; blk < b1; ++blk) {
            const int64_t m = blk / nb, a0 = (blk % nb) * W;
            const int n = (int)std::min<int64_t>(W, A - a0);
            for (int a = 0; a < 3; ++a) {
                auto P = [&](int64_t t) { return load_d(xp + (t * 6 + a) * A + a0, n); };
                Vd d;
                if (m == 0) d = ((-3.0 * P(0) + 4.0 * P(1)) - P(2)) * h;
                else if (m == M - 1) d = ((3.0 * P(M - 1) - 4.0 * P(M - 2)) + P(M - 3)) * h;
                else d = (P(m + 1) - P(m - 1)) * h;
                store_d(xp + (m * 6 + 3 + a) * A + a0, d, n);
            }
        }
    });
    return {x, saved};
}

inline Vd finite_or_zero(Vd x) { return (x - x == 0) ? x : Vd{}; }

// gx (M, 6, A) -> dL/dq (J, M, A); scal = -1 / (reach M)
template <typename S>
at::Tensor backward_t(const at::Tensor& gx_, const at::Tensor& saved_, const std::vector<St>& st, int64_t J,
                      double h, double scal) {
    auto gx = gx_.contiguous();
    auto saved = saved_.contiguous();
    const int64_t M = gx.size(0), A = gx.size(2);
    const int K = (int)st.size();
    const int64_t nb = (A + W - 1) / W;
    // saved: the kept cosines and sines (M, nb, K, 2, W) float64, or qT (J, M, A) itself (recomputed)
    const bool kept = saved.dim() == 5;
    TORCH_CHECK((kept && saved.scalar_type() == at::kDouble && saved.size(0) == M && saved.size(1) == nb &&
                 saved.size(2) == K && saved.size(3) == 2 && saved.size(4) == W) ||
                (!kept && saved.dim() == 3 && saved.scalar_type() == gx.scalar_type() && saved.size(0) == J &&
                 saved.size(1) == M && saved.size(2) == A), "saved does not match gx and the stages");
    at::Tensor dq = empty_out({J, M, A}, gx.options());
    const S* gp = gx.data_ptr<S>();
    const double* sp = kept ? saved.data_ptr<double>() : nullptr;
    const S* qp = kept ? nullptr : saved.data_ptr<S>();
    std::vector<char> need((size_t)J, 0);
    for (const St& s : st)
        if (s.rev && s.direct) need[(size_t)s.src] = 1;
    S* dp = dq.data_ptr<S>();
    at::parallel_for(0, M * nb, 16, [&](int64_t b0, int64_t b1) {
        std::vector<Vd> vk((size_t)K * 3), contrib((size_t)J), cs((size_t)(2 * K));
        std::vector<Vd> qv((size_t)J), cj((size_t)J), sj((size_t)J);
        for (int64_t blk = b0; blk < b1; ++blk) {
            const int64_t m = blk / nb, a0 = (blk % nb) * W;
            const int n = (int)std::min<int64_t>(W, A - a0);
            auto G = [&](int64_t t, int c) { return finite_or_zero(load_d(gp + (t * 6 + c) * A + a0, n)); };
            // d L / d positions: fd_velocity_grad_add's operations on this row, in its order, then * scal
            Vd g[3];
            for (int a = 0; a < 3; ++a) {
                Vd r = G(m, a);
                if (m >= 2) r = r + G(m - 1, 3 + a) * h;
                if (m <= M - 3) r = r - G(m + 1, 3 + a) * h;
                if (m <= 2) {
                    const Vd g0 = G(0, 3 + a) * h;
                    if (m == 0) r = r - 3.0 * g0;
                    if (m == 1) r = r + 4.0 * g0;
                    if (m == 2) r = r - g0;
                }
                if (m >= M - 3) {
                    const Vd g1 = G(M - 1, 3 + a) * h;
                    if (m == M - 1) r = r + 3.0 * g1;
                    if (m == M - 2) r = r - 4.0 * g1;
                    if (m == M - 3) r = r + g1;
                }
                g[a] = r * scal;
            }
            Vd g0 = g[0], g1 = g[1], g2 = g[2];
            // the inward vectors v_k again, from the kept cosines and sines or from qT (the forward's code)
            if (kept) {
                std::memcpy(cs.data(), sp + blk * (int64_t)K * 2 * W, sizeof(Vd) * 2 * K);
                Vd v0 = Vd{}, v1 = Vd{}, v2 = Vd{};
                for (int k = K - 1; k >= 0; --k) {
                    const St& s = st[(size_t)k];
                    v0 = v0 + s.c[0]; v1 = v1 + s.c[1]; v2 = v2 + s.c[2];
                    const Vd c = cs[(size_t)(2 * k)], sn = cs[(size_t)(2 * k + 1)];
                    if (s.rev) rotate(s, v0, v1, v2, c, sn, 1.0);
                    else { v0 = v0 + c * s.w[0]; v1 = v1 + c * s.w[1]; v2 = v2 + c * s.w[2]; }
                    vk[(size_t)(3 * k)] = v0; vk[(size_t)(3 * k + 1)] = v1; vk[(size_t)(3 * k + 2)] = v2;
                }
            } else {
                Vd v0, v1, v2;
                inward<S>(st, need, qp, J, M, A, m, a0, n, qv.data(), cj.data(), sj.data(), cs.data(), vk.data(),
                          v0, v1, v2);
            }
            for (int64_t j = 0; j < J; ++j) contrib[(size_t)j] = Vd{};
            for (int k = 0; k < K; ++k) {
                const St& s = st[(size_t)k];
                const Vd w0 = vk[(size_t)(3 * k)], w1 = vk[(size_t)(3 * k + 1)], w2 = vk[(size_t)(3 * k + 2)];
                Vd t;
                if (s.rev) {
                    if (s.aligned) {
                        const Vd gi = pick(s.ai, g0, g1, g2), gj = pick(s.aj, g0, g1, g2);
                        const Vd vi = pick(s.ai, w0, w1, w2), vj = pick(s.aj, w0, w1, w2);
                        t = (gj * vi) * s.sig - (gi * vj) * s.sig;
                    } else {
                        const double* w = s.w;
                        t = g0 * (w2 * w[1] - w1 * w[2]) + g1 * (w0 * w[2] - w2 * w[0]) + g2 * (w1 * w[0] - w0 * w[1]);
                    }
                } else {
                    t = g0 * s.w[0] + g1 * s.w[1] + g2 * s.w[2];
                }
                if (s.m != 1.0) t = t * s.m;
                contrib[(size_t)s.src] = contrib[(size_t)s.src] + t;
                if (s.rev && k < K - 1) rotate(s, g0, g1, g2, cs[(size_t)(2 * k)], cs[(size_t)(2 * k + 1)], -1.0);
            }
            for (int64_t j = 0; j < J; ++j) store_d(dp + (j * M + m) * A + a0, contrib[(size_t)j], n);
        }
    });
    return dq;
}

// ------------------------------------------------------------------------------------- q_T and grad_u_T
// u (A, J, p), D (J, M, p), base (J, M), qs (A, J) -> qT (J, M, A). Compiled without FMA contraction: the
// products and sums are then rounded as Problem.q's separate torch multiplies and adds round them, so the
// trajectories the limits are checked on here are bit for bit those the penalty and the outputs use.
#if defined(__clang__)
#define TM_NO_CONTRACT _Pragma("clang fp contract(off)")
#else
#define TM_NO_CONTRACT
#pragma GCC push_options
#pragma GCC optimize("fp-contract=off")
#endif
template <typename S>
at::Tensor q_t(const at::Tensor& u_, const at::Tensor& D_, const at::Tensor& base_, const at::Tensor& qs_) {
    typedef typename VS<S>::V V;
    constexpr int WS = VS<S>::W;
    const int64_t A = u_.size(0), J = u_.size(1), p = u_.size(2), M = D_.size(1);
    TORCH_CHECK(D_.size(0) == J && D_.size(2) == p && base_.size(0) == J && base_.size(1) == M &&
                qs_.size(0) == A && qs_.size(1) == J, "traj_q: shapes do not match");
    const int64_t nb = (A + WS - 1) / WS, Ap = nb * WS;
    // u and q_start transposed to (J, p, Ap) and (J, Ap), padded with zeros
    at::Tensor uT = at::zeros({J, p, Ap}, u_.options());
    uT.narrow(2, 0, A).copy_(u_.permute({1, 2, 0}));
    at::Tensor qsT = at::zeros({J, Ap}, u_.options());
    qsT.narrow(1, 0, A).copy_(qs_.t());
    auto D = D_.contiguous();
    auto base = base_.contiguous();
    at::Tensor out = empty_out({J, M, A}, u_.options());
    const S* up = uT.data_ptr<S>();
    const S* qp = qsT.data_ptr<S>();
    const S* Dp = D.data_ptr<S>();
    const S* bp = base.data_ptr<S>();
    S* op = out.data_ptr<S>();
    at::parallel_for(0, J * M, 8, [&](int64_t r0, int64_t r1) {
        TM_NO_CONTRACT
        for (int64_t r = r0; r < r1; ++r) {
            const int64_t j = r / M, m = r % M;
            const S* d = Dp + (j * M + m) * p;
            const S bj = bp[j * M + m];
            for (int64_t b = 0; b < nb; ++b) {
                V acc, ui;
                std::memcpy(&ui, up + (j * p) * Ap + b * WS, sizeof(V));
                acc = ui * d[0];
                for (int64_t i = 1; i < p; ++i) {
                    std::memcpy(&ui, up + (j * p + i) * Ap + b * WS, sizeof(V));
                    acc = acc + ui * d[i];
                }
                V q0;
                std::memcpy(&q0, qp + j * Ap + b * WS, sizeof(V));
                V res = (q0 + bj) + acc;
                const int n = (int)std::min<int64_t>(WS, A - b * WS);
                if (n == WS) std::memcpy(op + r * A + b * WS, &res, sizeof(V));
                else for (int l = 0; l < n; ++l) op[r * A + b * WS + l] = res[l];
            }
        }
    });
    return out;
}
#if !defined(__clang__)
#pragma GCC pop_options
#endif

// g (J, M, A), D (J, M, p) -> (A, J, p): sum over the M instants in order, per request
template <typename S>
at::Tensor grad_u_t(const at::Tensor& g_, const at::Tensor& D_) {
    typedef typename VS<S>::V V;
    constexpr int WS = VS<S>::W;
    auto g = g_.contiguous();
    auto D = D_.contiguous();
    const int64_t J = g.size(0), M = g.size(1), A = g.size(2), p = D.size(2);
    TORCH_CHECK(D.size(0) == J && D.size(1) == M, "traj_grad_u: shapes do not match");
    const int64_t nb = (A + WS - 1) / WS;
    at::Tensor out = at::empty({A, J, p}, g.options());
    const S* gp = g.data_ptr<S>();
    const S* Dp = D.data_ptr<S>();
    S* op = out.data_ptr<S>();
    at::parallel_for(0, J * nb, 8, [&](int64_t r0, int64_t r1) {
        std::vector<V> acc((size_t)p);
        for (int64_t r = r0; r < r1; ++r) {
            const int64_t j = r / nb, a0 = (r % nb) * WS;
            const int n = (int)std::min<int64_t>(WS, A - a0);
            for (int64_t m = 0; m < M; ++m) {
                V gv = V{};
                const S* src = gp + (j * M + m) * A + a0;
                if (n == WS) std::memcpy(&gv, src, sizeof(V));
                else for (int l = 0; l < n; ++l) gv[l] = src[l];
                const S* d = Dp + (j * M + m) * p;
                if (m == 0) for (int64_t i = 0; i < p; ++i) acc[(size_t)i] = gv * d[i];
                else for (int64_t i = 0; i < p; ++i) acc[(size_t)i] = acc[(size_t)i] + gv * d[i];
            }
            for (int l = 0; l < n; ++l) {
                S* dst = op + ((a0 + l) * J + j) * p;
                for (int64_t i = 0; i < p; ++i) dst[i] = acc[(size_t)i][l];
            }
        }
    });
    return out;
}

void check_cpu_float(const at::Tensor& t, const char* what) {
    TORCH_CHECK(t.device().is_cpu(), what, " must be a CPU tensor");
    TORCH_CHECK(t.scalar_type() == at::kDouble || t.scalar_type() == at::kFloat, what, " must be float32 or float64");
}

std::vector<at::Tensor> traj_features(const at::Tensor& qT, const at::Tensor& table, double inv_r, double h,
                                      bool save) {
    check_cpu_float(qT, "qT");
    TORCH_CHECK(qT.dim() == 3 && qT.size(1) >= 3, "qT must be (J, M >= 3, A)");
    auto st = stages_of(table);
    for (const St& s : st) TORCH_CHECK(s.src >= 0 && s.src < qT.size(0), "stage source joint out of range");
    if (qT.scalar_type() == at::kDouble) return features_t<double>(qT, st, inv_r, h, save);
    return features_t<float>(qT, st, inv_r, h, save);
}

at::Tensor traj_backward(const at::Tensor& gx, const at::Tensor& saved, const at::Tensor& table, int64_t J,
                         double h, double scal) {
    check_cpu_float(gx, "gx");
    TORCH_CHECK(gx.dim() == 3 && gx.size(1) == 6 && gx.size(0) >= 3, "gx must be (M >= 3, 6, A)");
    auto st = stages_of(table);
    for (const St& s : st) TORCH_CHECK(s.src >= 0 && s.src < J, "stage source joint out of range");
    if (gx.scalar_type() == at::kDouble) return backward_t<double>(gx, saved, st, J, h, scal);
    return backward_t<float>(gx, saved, st, J, h, scal);
}

at::Tensor traj_q(const at::Tensor& u, const at::Tensor& D, const at::Tensor& base, const at::Tensor& qs) {
    check_cpu_float(u, "u");
    TORCH_CHECK(u.dim() == 3 && D.dim() == 3 && base.dim() == 2 && qs.dim() == 2, "traj_q: bad ranks");
    TORCH_CHECK(D.scalar_type() == u.scalar_type() && base.scalar_type() == u.scalar_type() &&
                qs.scalar_type() == u.scalar_type(), "traj_q: dtypes differ");
    TORCH_CHECK(u.size(2) >= 1, "traj_q: p must be >= 1");
    if (u.scalar_type() == at::kDouble) return q_t<double>(u, D, base, qs);
    return q_t<float>(u, D, base, qs);
}

at::Tensor traj_grad_u(const at::Tensor& g, const at::Tensor& D) {
    check_cpu_float(g, "g");
    TORCH_CHECK(g.dim() == 3 && D.dim() == 3 && D.scalar_type() == g.scalar_type(), "traj_grad_u: bad inputs");
    if (g.scalar_type() == at::kDouble) return grad_u_t<double>(g, D);
    return grad_u_t<float>(g, D);
}

at::Tensor sincos_test(const at::Tensor& x_) {   // (N,) float64 -> (2, N): sin, cos (tests)
    auto x = x_.contiguous();
    TORCH_CHECK(x.scalar_type() == at::kDouble && x.dim() == 1, "x must be (N,) float64");
    const int64_t N = x.size(0);
    at::Tensor out = at::empty({2, N}, x.options());
    const double* xp = x.data_ptr<double>();
    double* op = out.data_ptr<double>();
    for (int64_t i = 0; i < N; i += W) {
        const int n = (int)std::min<int64_t>(W, N - i);
        Vd s, c;
        vsincos(load_d(xp + i, n), s, c);
        store_d(op + i, s, n);
        store_d(op + N + i, c, n);
    }
    return out;
}

void bind(pybind11::module& m) {
    m.def("traj_features", &traj_features, "fused FK + finite-difference velocity: x (M, 6, A) and saved state",
          pybind11::arg("qT"), pybind11::arg("table"), pybind11::arg("inv_r"), pybind11::arg("h"),
          pybind11::arg("save") = true);
    m.def("traj_backward", &traj_backward, "d L / d qT (J, M, A) from d L / d x (M, 6, A)");
    m.def("traj_q", &traj_q, "trajectories qT (J, M, A) of weights u (A, J, p)");
    m.def("traj_grad_u", &traj_grad_u, "d L / d u (A, J, p) from d L / d qT (J, M, A)");
    m.def("traj_sincos", &sincos_test, "the kernels' vector sin / cos (tests)");
    m.def("traj_release_cache", &release_cache, "free the kept output blocks; returns their size in bytes");
    m.attr("traj_lanes") = W;
}

}  // namespace tmtraj

#ifdef TM_TRAJ_STANDALONE
PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) { tmtraj::bind(m); }
#endif
