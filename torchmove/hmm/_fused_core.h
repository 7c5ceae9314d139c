// Fused Gaussian-HMM forward (log normaliser) and backward (gradient w.r.t. the observations) on the CPU.
//
// One pass per block of W sequences (W = the lanes of one vector register) does,
// per time step and for all lanes at once: the emission log-densities
//     log N(x | mu_k, Sigma_k) = const_k - 1/2 ||U_k^T (x - mu_k)||^2   (Sigma_k^-1 = U_k U_k^T, U_k upper)
// the shift by the step's maximum, the clamped exp (entries more than `floor` nats below the maximum are
// exactly 0, as in torchmove.hmm.inference), and the normalised forward recursion
//     u_t = (A^T ahat_{t-1}) * exp(logB_t - m_t),  c_t = sum_k u_t,  ahat_t = u_t / c_t,
//     log P = sum_t (m_t + log c_t)
// over the nonzero entries of A only (a left-right matrix costs 2 K products per step, a dense one K^2).
// The product of the c_t is kept as mantissa and exponent (no log per step).
//
// Backward (gradient of sum_n g_n log P_n w.r.t. x): the scaled beta recursion
//     bhat_{T-1} = 1,  bhat_{t-1} = A (E_t * bhat_t) / c_t,  gamma_t = ahat_t * bhat_t,
//     d/dx_t = -sum_k g gamma_tk U_k U_k^T (x_t - mu_k),
// recomputing the emissions (and so E_t) instead of storing them; only ahat (T, K) and c (T) per
// sequence are kept from the forward pass.
//
// With g = 1 (a null g) the backward gives d log P_n / dx_n itself: the binding runs it right after the
// forward pass of each block, with ahat, c, the whitened residuals z and the shifted emissions E of
// the block in buffers that stay in cache (so the backward does not recompute the emissions).
//
// Flags (per sequence, uint8): forward 1 = some scale c_t below `thresh` or not a number (underflow,
// non-finite inputs); backward sets 1 for a non-finite gamma. The Python side recomputes flagged sequences with
// the eager path (its exact log-space redo), so no flagged result is ever used.
//
// Speed notes (measured, AMD EPYC, one thread): the model's constants are kept broadcast to whole vectors
// (the products read them as memory operands: log P 5-12 % faster than one scalar broadcast per
// product); a block of full-length sequences stored contiguously is packed and unpacked in W x W
// tiles through the shuffle unit; in the backward each (U_k z)_d is its own short sum and is added to
// the gradient once per state (accumulating every product into gx made the loop latency-bound); exp
// uses a fitted polynomial of degree 11 / 6 instead of Taylor's 13 / 7 (2-3 %). Compile-time K
// (KC = 7) and a pairwise sum of the scales measured no faster and are not used.
//
// Vectors are GCC vector extensions of one register (AVX2: 4 float64 / 8 float32 lanes; SSE2: 2 / 4;
// 64-byte vectors on AVX-512 measured no faster here):
// the same source compiles for either.
//
// This header is the torch-independent core; _fused.cpp is the PyTorch binding.
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#if defined(__x86_64__) || defined(__i386__)
#include <xmmintrin.h>
#define TM_HAVE_MXCSR 1
#endif

namespace tmhmm {

// one native register: wider GCC vectors lower the lane-wise ?: to scalar code
#if defined(__AVX2__)
constexpr int VBYTES = 32;
#else
constexpr int VBYTES = 16;
#endif
constexpr int KMAX = 32;
constexpr int DMAX = 32;

template <typename S> struct VT;
template <> struct VT<double> {
    typedef double V __attribute__((vector_size(VBYTES)));
    typedef int64_t I __attribute__((vector_size(VBYTES)));
    typedef uint64_t UI __attribute__((vector_size(VBYTES)));
    static constexpr int W = VBYTES / 8;
    static constexpr int MBITS = 52;
    static constexpr int64_t BIAS = 1023;
    static constexpr int64_t MANT = (int64_t(1) << 52) - 1;
};
template <> struct VT<float> {
    typedef float V __attribute__((vector_size(VBYTES)));
    typedef int32_t I __attribute__((vector_size(VBYTES)));
    typedef uint32_t UI __attribute__((vector_size(VBYTES)));
    static constexpr int W = VBYTES / 4;
    static constexpr int MBITS = 23;
    static constexpr int32_t BIAS = 127;
    static constexpr int32_t MANT = (int32_t(1) << 23) - 1;
};

// exp for x <= 0 and x >= the clamp floor (-700 / -85): Cody-Waite reduction x = k ln2 + r,
// |r| <= ln2 / 2, a polynomial of degree 11 / 6 fitted to exp on that interval (relative error of the
// polynomial itself 3e-18 / 2e-9, below half an ulp; evaluated in the working precision it is within
// 0.79 / 0.84 ulp of exp on 2 M random points, the previous Taylor polynomials of degree 13 / 7 0.71 /
// 0.74 ulp), times 2^k built in the exponent bits. NaN in, NaN out.
inline VT<double>::V vexp(VT<double>::V x) {
    typedef VT<double>::V V;
    typedef VT<double>::I I;
    const double magic = 6755399441055744.0;   // 1.5 * 2^52: adding it rounds to an integer
    V t = x * 1.4426950408889634 + magic;
    V kd = t - magic;
    V r = x - kd * 6.93147180369123816490e-01;
    r = r - kd * 1.90821492927058770002e-10;
    V p = r * 2.498922932524539e-08 + 2.76322596887299e-07;
    p = p * r + 2.7557639256168194e-06;
    p = p * r + 2.480148662289661e-05;
    p = p * r + 0.00019841269412650375;
    p = p * r + 0.0013888888951116788;
    p = p * r + 0.008333333333569759;
    p = p * r + 0.04166666666649323;
    p = p * r + 0.16666666666666147;
    p = p * r + 0.5000000000000018;
    p = p * r + 1.0;
    p = p * r + 1.0;
    V mg = V{} + magic;
    I k = (I)t - (I)mg;
    I bits = (k + VT<double>::BIAS) << VT<double>::MBITS;
    return p * (V)bits;
}

inline VT<float>::V vexp(VT<float>::V x) {
    typedef VT<float>::V V;
    typedef VT<float>::I I;
    const float magic = 12582912.0f;           // 1.5 * 2^23
    V t = x * 1.44269504088896341f + magic;
    V kd = t - magic;
    V r = x - kd * 0.693145751953125f;
    r = r - kd * 1.428606765330187045e-06f;
    V p = r * 0.0013829420786350965f + 0.008374771103262901f;
    p = p * r + 0.0416683591902256f;
    p = p * r + 0.1666642129421234f;
    p = p * r + 0.49999991059303284f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    V mg = V{} + magic;
    I k = (I)t - (I)mg;
    I bits = (k + VT<float>::BIAS) << VT<float>::MBITS;
    return p * (V)bits;
}

template <typename V> inline V vload(const void* p) { V v; std::memcpy(&v, p, sizeof(V)); return v; }
template <typename V> inline void vstore(void* p, V v) { std::memcpy(p, &v, sizeof(V)); }

struct FtzGuard {
#ifdef TM_HAVE_MXCSR
    unsigned int old;
    FtzGuard() : old(_mm_getcsr()) { _mm_setcsr(old | 0x8040); }   // FTZ | DAZ
    ~FtzGuard() { _mm_setcsr(old); }
#endif
};

// Model constants in the scalar type, plus the sparsity structure of A.
template <typename S> struct Model {
    int K, D;
    std::vector<S> mu, U, cst, pi;   // mu (K, D), U (K, D, D) upper, cst (K), pi (K)
    // forward: for state j, the states i with A[i, j] != 0 ; backward: for state i, the states j
    std::vector<int> fstart, fidx, bstart, bidx;
    std::vector<S> fval, bval;
    S floor, efloor, thresh;
    // mu and U again, each value broadcast to a whole vector (the products then read them as memory
    // operands instead of broadcasting one scalar per product)
    std::vector<typename VT<S>::V> muv, Uv, cstv, fvalv, bvalv;
};

template <typename S>
Model<S> make_model(int K, int D, const S* pm, const S* pu, const S* pc, const S* pp, const S* pa,
                    double floor, double thresh) {
    Model<S> m;
    m.K = K;
    m.D = D;
    m.mu.assign(pm, pm + K * D);
    m.U.assign(pu, pu + K * D * D);
    m.cst.assign(pc, pc + K);
    m.pi.assign(pp, pp + K);
    for (int i = 0; i < K * D; ++i) m.muv.push_back(typename VT<S>::V{} + pm[i]);
    for (int i = 0; i < K * D * D; ++i) m.Uv.push_back(typename VT<S>::V{} + pu[i]);
    m.fstart.push_back(0);
    for (int j = 0; j < K; ++j) {
        for (int i = 0; i < K; ++i)
            if (pa[i * K + j] != S(0)) { m.fidx.push_back(i); m.fval.push_back(pa[i * K + j]); }
        m.fstart.push_back((int)m.fidx.size());
    }
    m.bstart.push_back(0);
    for (int i = 0; i < K; ++i) {
        for (int j = 0; j < K; ++j)
            if (pa[i * K + j] != S(0)) { m.bidx.push_back(j); m.bval.push_back(pa[i * K + j]); }
        m.bstart.push_back((int)m.bidx.size());
    }
    for (int i = 0; i < K; ++i) m.cstv.push_back(typename VT<S>::V{} + pc[i]);
    for (S v : m.fval) m.fvalv.push_back(typename VT<S>::V{} + v);
    for (S v : m.bval) m.bvalv.push_back(typename VT<S>::V{} + v);
    m.floor = S(floor);
    typename VT<S>::V f = typename VT<S>::V{} + m.floor;
    m.efloor = vexp(f)[0];
    m.thresh = S(thresh);
    return m;
}

// Transpose a W x W tile: out[j][l] = in[l][j] (the lane shuffles of the vector unit).
inline void transpose_tile(const VT<double>::V* in, VT<double>::V* out) {
#if defined(__AVX2__)
    typedef VT<double>::I M;
    VT<double>::V t0 = __builtin_shuffle(in[0], in[1], M{0, 4, 2, 6});
    VT<double>::V t1 = __builtin_shuffle(in[0], in[1], M{1, 5, 3, 7});
    VT<double>::V t2 = __builtin_shuffle(in[2], in[3], M{0, 4, 2, 6});
    VT<double>::V t3 = __builtin_shuffle(in[2], in[3], M{1, 5, 3, 7});
    out[0] = __builtin_shuffle(t0, t2, M{0, 1, 4, 5});
    out[1] = __builtin_shuffle(t1, t3, M{0, 1, 4, 5});
    out[2] = __builtin_shuffle(t0, t2, M{2, 3, 6, 7});
    out[3] = __builtin_shuffle(t1, t3, M{2, 3, 6, 7});
#else
    typedef VT<double>::I M;
    out[0] = __builtin_shuffle(in[0], in[1], M{0, 2});
    out[1] = __builtin_shuffle(in[0], in[1], M{1, 3});
#endif
}

inline void transpose_tile(const VT<float>::V* in, VT<float>::V* out) {
    typedef VT<float>::V V;
    typedef VT<float>::I M;
#if defined(__AVX2__)
    V t[8], u[8];
    for (int p = 0; p < 4; ++p) {
        t[2 * p] = __builtin_shuffle(in[2 * p], in[2 * p + 1], M{0, 8, 1, 9, 4, 12, 5, 13});
        t[2 * p + 1] = __builtin_shuffle(in[2 * p], in[2 * p + 1], M{2, 10, 3, 11, 6, 14, 7, 15});
    }
    for (int h = 0; h < 2; ++h) {      // rows 4 h .. 4 h + 3
        V* uh = u + 4 * h;
        const V* th = t + 4 * h;
        uh[0] = __builtin_shuffle(th[0], th[2], M{0, 1, 8, 9, 4, 5, 12, 13});
        uh[1] = __builtin_shuffle(th[0], th[2], M{2, 3, 10, 11, 6, 7, 14, 15});
        uh[2] = __builtin_shuffle(th[1], th[3], M{0, 1, 8, 9, 4, 5, 12, 13});
        uh[3] = __builtin_shuffle(th[1], th[3], M{2, 3, 10, 11, 6, 7, 14, 15});
    }
    for (int j = 0; j < 4; ++j) {
        out[j] = __builtin_shuffle(u[j], u[4 + j], M{0, 1, 2, 3, 8, 9, 10, 11});
        out[4 + j] = __builtin_shuffle(u[j], u[4 + j], M{4, 5, 6, 7, 12, 13, 14, 15});
    }
#else
    V t0 = __builtin_shuffle(in[0], in[1], M{0, 4, 1, 5});
    V t1 = __builtin_shuffle(in[0], in[1], M{2, 6, 3, 7});
    V t2 = __builtin_shuffle(in[2], in[3], M{0, 4, 1, 5});
    V t3 = __builtin_shuffle(in[2], in[3], M{2, 6, 3, 7});
    out[0] = __builtin_shuffle(t0, t2, M{0, 1, 4, 5});
    out[1] = __builtin_shuffle(t0, t2, M{2, 3, 6, 7});
    out[2] = __builtin_shuffle(t1, t3, M{0, 1, 4, 5});
    out[3] = __builtin_shuffle(t1, t3, M{2, 3, 6, 7});
#endif
}

// Whether the block's W sequences are all present, full length and each stored as T D contiguous
// values (then pack and unpack move W x W tiles through the shuffle unit instead of single values).
template <typename S>
inline bool dense_block(int64_t sT, int64_t sD, int64_t n0, int64_t N, int T, int D, const int64_t* len) {
    constexpr int W = VT<S>::W;
    if (sD != 1 || sT != D || n0 + W > N) return false;
    for (int l = 0; l < W; ++l)
        if (len[n0 + l] != T) return false;
    return true;
}

// Copy the block's observations x[n0 + l, t, :] (strided) into buf[(t * D + d)] lane l; zero past
// each sequence's end and for lanes past N.
template <typename S>
void pack_block(const S* x, int64_t sN, int64_t sT, int64_t sD, int64_t n0, int64_t N, int T, int D,
                const int64_t* len, typename VT<S>::V* buf) {
    typedef typename VT<S>::V V;
    constexpr int W = VT<S>::W;
    if (dense_block<S>(sT, sD, n0, N, T, D, len)) {
        const int M = T * D;
        const S* xb = x + n0 * sN;
        int i = 0;
        for (; i + W <= M; i += W) {
            V in[W];
            for (int l = 0; l < W; ++l) in[l] = vload<V>(xb + l * sN + i);
            transpose_tile(in, buf + i);
        }
        for (; i < M; ++i)
            for (int l = 0; l < W; ++l) buf[i][l] = xb[l * sN + i];
        return;
    }
    std::memset((void*)buf, 0, sizeof(typename VT<S>::V) * (size_t)T * D);
    S* b = reinterpret_cast<S*>(buf);
    for (int l = 0; l < W; ++l) {
        int64_t n = n0 + l;
        if (n >= N) break;
        const S* xn = x + n * sN;
        int64_t Ln = len[n];
        for (int t = 0; t < Ln; ++t)
            for (int d = 0; d < D; ++d)
                b[((size_t)t * D + d) * W + l] = xn[t * sT + d * sD];
    }
}

// The emission log-density of state k for the block at one step: returns const_k - 1/2 ||z||^2 and
// leaves z = U_k^T (x - mu_k) in z.
template <typename S, int DC>
inline typename VT<S>::V emission(const Model<S>& md, int k, int Dr, const typename VT<S>::V* xv,
                                  typename VT<S>::V* z) {
    typedef typename VT<S>::V V;
    const int D = DC ? DC : Dr;
    const V* mu = &md.muv[(size_t)k * D];
    const V* U = &md.Uv[(size_t)k * D * D];
    V r[DC ? DC : DMAX];
    for (int d = 0; d < D; ++d) r[d] = xv[d] - mu[d];
    V q = V{};
    for (int e = 0; e < D; ++e) {
        V s = r[0] * U[0 * D + e];
        for (int d = 1; d <= e; ++d) s += r[d] * U[d * D + e];
        z[e] = s;
        q += s * s;
    }
    return md.cstv[k] - S(0.5) * q;
}

template <typename S, int DC, int KC>
void forward_block(const Model<S>& md, const typename VT<S>::V* buf, int T, const int64_t* len,
                   int64_t n0, int64_t N, S* out_ln, uint8_t* out_flag, S* alpha_blk, S* c_blk,
                   typename VT<S>::V* zsave = nullptr, typename VT<S>::V* esave = nullptr) {
    typedef typename VT<S>::V V;
    typedef typename VT<S>::I I;
    constexpr int W = VT<S>::W;
    const int K = KC ? KC : md.K, D = DC ? DC : md.D;
    V lenv = V{};
    for (int l = 0; l < W; ++l) lenv[l] = (n0 + l < N) ? S(len[n0 + l]) : S(0);
    V a[KMAX], lb[KMAX], u[KMAX], z[DC ? DC : DMAX];
    for (int k = 0; k < K; ++k) a[k] = V{};
    V msum = V{}, P = V{} + S(1);
    I eacc = I{};
    I bad = I{};
    const V floorv = V{} + md.floor;
    const I mant = I{} + VT<S>::MANT, one_exp = I{} + (VT<S>::BIAS << VT<S>::MBITS);
    for (int t = 0; t < T; ++t) {
        const V* xv = buf + (size_t)t * D;
        I valid = (V{} + S(t)) < lenv;
        V m = V{} - INFINITY;
        for (int k = 0; k < K; ++k) {
            lb[k] = emission<S, DC>(md, k, D, xv, zsave ? zsave + ((size_t)t * K + k) * D : z);
            m = lb[k] > m ? lb[k] : m;
        }
        for (int k = 0; k < K; ++k) {
            V v = lb[k] - m;
            v = v < floorv ? floorv : v;          // NaN stays NaN (and flags the sequence)
            lb[k] = vexp(v) - md.efloor;
            if (esave) esave[(size_t)t * K + k] = lb[k];
        }
        V c = V{};
        if (t == 0) {
            for (int k = 0; k < K; ++k) { u[k] = md.pi[k] * lb[k]; c += u[k]; }
        } else {
            for (int j = 0; j < K; ++j) {
                V s = V{};
                for (int q = md.fstart[j]; q < md.fstart[j + 1]; ++q) s += md.fvalv[q] * a[md.fidx[q]];
                u[j] = s * lb[j];
                c += u[j];
            }
        }
        bad |= valid & ~(c >= md.thresh);
        V inv = S(1) / c;
        for (int k = 0; k < K; ++k) a[k] = valid ? u[k] * inv : a[k];
        msum += valid ? m : V{};
        V Pn = P * c;
        I bits = (I)Pn;
        I e = (I)((typename VT<S>::UI)bits >> VT<S>::MBITS) - VT<S>::BIAS;   // Pn > 0
        Pn = (V)((bits & mant) | one_exp);
        P = valid ? Pn : P;
        eacc += valid & e;
        if (alpha_blk) {
            for (int k = 0; k < K; ++k) vstore(alpha_blk + ((size_t)t * K + k) * W, a[k]);
            vstore(c_blk + (size_t)t * W, valid ? c : V{} + S(1));
        }
    }
    for (int l = 0; l < W; ++l) {
        int64_t n = n0 + l;
        if (n >= N) break;
        out_flag[n] = bad[l] ? 1 : 0;
        out_ln[n] = bad[l] ? S(NAN)
                           : S((double)msum[l] + std::log((double)P[l]) + (double)eacc[l] * M_LN2);
    }
}

template <typename S, int DC, int KC>
void backward_block(const Model<S>& md, const typename VT<S>::V* buf, int T, const int64_t* len,
                    int64_t n0, int64_t N, const S* g, const S* alpha_blk, const S* c_blk,
                    typename VT<S>::V* gbuf, uint8_t* out_flag,
                    const typename VT<S>::V* zsave = nullptr, const typename VT<S>::V* esave = nullptr) {
    typedef typename VT<S>::V V;
    typedef typename VT<S>::I I;
    constexpr int W = VT<S>::W;
    const int K = KC ? KC : md.K, D = DC ? DC : md.D;
    V lenv = V{}, gv = V{};
    for (int l = 0; l < W; ++l) {
        bool in = n0 + l < N;
        lenv[l] = in ? S(len[n0 + l]) : S(0);
        gv[l] = in ? (g ? g[n0 + l] : S(1)) : S(0);
    }
    V beta[KMAX], lb[KMAX], z[DC ? DC : DMAX], gx[DC ? DC : DMAX];
    for (int k = 0; k < K; ++k) beta[k] = V{} + S(1);
    V gsum = V{};
    const V floorv = V{} + md.floor;
    for (int t = T - 1; t >= 0; --t) {
        const V* xv = buf + (size_t)t * D;
        I valid = (V{} + S(t)) < lenv;
        for (int d = 0; d < D; ++d) gx[d] = V{};
        V m = V{} - INFINITY;
        V gstep = V{};                    // this step's sum (a chain per step, not one per block)
        for (int k = 0; k < K; ++k) {
            const V* zk = z;
            if (zsave) {
                zk = zsave + ((size_t)t * K + k) * D;
            } else {
                lb[k] = emission<S, DC>(md, k, D, xv, z);
                m = lb[k] > m ? lb[k] : m;
            }
            V gam = vload<V>(alpha_blk + ((size_t)t * K + k) * W) * beta[k] * gv;
            gam = valid ? gam : V{};
            gstep += gam;
            // d logB_k / dx = -U_k z: each (U_k z)_d is its own short sum, so the accumulation into
            // gx is one product per state (a chain over e into gx made the loop latency-bound)
            const V* U = &md.Uv[(size_t)k * D * D];
            for (int d = 0; d < D; ++d) {
                V w = zk[d] * U[d * D + d];
                for (int e = d + 1; e < D; ++e) w += zk[e] * U[d * D + e];
                gx[d] -= gam * w;
            }
        }
        gsum += gstep;
        for (int d = 0; d < D; ++d) gbuf[(size_t)t * D + d] = gx[d];
        if (t == 0) break;
        for (int k = 0; k < K; ++k) {
            if (esave) {
                lb[k] = esave[(size_t)t * K + k] * beta[k];
            } else {
                V v = lb[k] - m;
                v = v < floorv ? floorv : v;
                lb[k] = (vexp(v) - md.efloor) * beta[k];
            }
        }
        V inv = S(1) / vload<V>(c_blk + (size_t)t * W);
        for (int i = 0; i < K; ++i) {
            V s = V{};
            for (int q = md.bstart[i]; q < md.bstart[i + 1]; ++q) s += md.bvalv[q] * lb[md.bidx[q]];
            beta[i] = valid ? s * inv : beta[i];
        }
    }
    for (int l = 0; l < W; ++l) {
        int64_t n = n0 + l;
        if (n >= N) break;
        if (!std::isfinite((double)gsum[l])) out_flag[n] = 1;
    }
}

// Write the block's gradient buf[(t * D + d)] lane l to g[n0 + l, t, d] (strided) for the lanes below N
// and all T steps (the backward leaves 0 past each length).
template <typename S>
void unpack_block(const typename VT<S>::V* buf, S* g, int64_t sN, int64_t sT, int64_t sD, int64_t n0,
                  int64_t N, int T, int D, const int64_t* len) {
    typedef typename VT<S>::V V;
    constexpr int W = VT<S>::W;
    if (dense_block<S>(sT, sD, n0, N, T, D, len)) {
        const int M = T * D;
        S* gb = g + n0 * sN;
        int i = 0;
        for (; i + W <= M; i += W) {
            V out[W];
            transpose_tile(buf + i, out);
            for (int l = 0; l < W; ++l) vstore(gb + l * sN + i, out[l]);
        }
        for (; i < M; ++i)
            for (int l = 0; l < W; ++l) gb[l * sN + i] = buf[i][l];
        return;
    }
    const S* b = reinterpret_cast<const S*>(buf);
    for (int l = 0; l < W; ++l) {
        int64_t n = n0 + l;
        if (n >= N) break;
        S* gn = g + n * sN;
        for (int t = 0; t < T; ++t)
            for (int d = 0; d < D; ++d)
                gn[t * sT + d * sD] = b[((size_t)t * D + d) * W + l];
    }
}

}  // namespace tmhmm
