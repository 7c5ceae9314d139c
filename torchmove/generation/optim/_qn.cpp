// Fused per-request linear algebra of the projected quasi-Newton optimiser (torchmove.generation.optim).
//
// One loop over the requests, each request's work in a fixed order (no batched BLAS/LAPACK), so a request
// gets the same bits alone as in any batch. Built lazily by torchmove/generation/optim/_qn_ext.py; the
// PyTorch code in kkt.py / quasi_newton.py is the reference and the fallback.
//
//   qn_newton_step : the projected-Newton step of kkt.newton_step (reduce + Cholesky on the free weights +
//                    Schur complement for the per-joint goal hyperplane and binding slab, twice re-bound)
//   qn_active_set  : the binding set and reduced gradient of kkt.active_set (no via-points)
//   qn_project_pairs: projection._project_box_hyperplane per pair, flagging those whose slab then needs the
//                    slab solve of projection.py
//   qn_qp_box_rows_ineq: the interior-point QP of limit_repair.qp_box_rows_ineq, per problem
//   qn_bfgs_update : the Powell-damped BFGS update of quasi_newton._bfgs_update (in place on a copy)
//   qn_loop_a / qn_loop_b: the whole per-iteration bookkeeping of quasi_newton.optimise_qn between two
//                    evaluations, in place on the full-B state (quasi_newton._kernel_iteration), built
//                    from the routines above
//   qn_eval_penalty: quasi_newton._evaluate's violation and penalty bookkeeping after the fused objective
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <tuple>
#include <vector>

namespace {

// max(acc, |x|) that propagates NaN as torch's amax does (std::max drops a NaN x: a NaN gradient would read as
// "small" or a NaN step as "no move")
template <typename T>
inline T amax_abs(T acc, T x) {
    const T a = std::abs(x);
    return (a > acc || a != a) ? a : acc;
}

template <typename T>
struct Shape {
    int64_t n, J, p;
    const T* a;    // (J, p) goal-hyperplane normal per joint
    const T* gs;   // (J, p) offset-slab normal per joint
};

// In-place Cholesky (lower, row-major m x m); false when the matrix is not positive definite (or NaN).
template <typename T>
bool cholesky(T* M, int64_t m) {
    for (int64_t j = 0; j < m; ++j) {
        T s = M[j * m + j];
        for (int64_t k = 0; k < j; ++k) s -= M[j * m + k] * M[j * m + k];
        if (!(s > T(0)) || !std::isfinite(s)) return false;
        const T dj = std::sqrt(s);
        M[j * m + j] = dj;
        for (int64_t i = j + 1; i < m; ++i) {
            T t = M[i * m + j];
            for (int64_t k = 0; k < j; ++k) t -= M[i * m + k] * M[j * m + k];
            M[i * m + j] = t / dj;
        }
    }
    return true;
}

// x <- L^-1 x (L lower, m x m row-major)
template <typename T>
void forward(const T* L, T* x, int64_t m) {
    for (int64_t i = 0; i < m; ++i) {
        T t = x[i];
        for (int64_t k = 0; k < i; ++k) t -= L[i * m + k] * x[k];
        x[i] = t / L[i * m + i];
    }
}

// x <- L^-1 x where x is zero above row r0 (L lower, m x m row-major): the same bits as forward() (the
// skipped terms are exact zeros)
template <typename T>
void forward_from(const T* L, T* x, int64_t m, int64_t r0) {
    for (int64_t i = r0; i < m; ++i) {
        T t = x[i];
        for (int64_t k = r0; k < i; ++k) t -= L[i * m + k] * x[k];
        x[i] = t / L[i * m + i];
    }
}

// x <- L^-T x
template <typename T>
void backward(const T* L, T* x, int64_t m) {
    for (int64_t i = m - 1; i >= 0; --i) {
        T t = x[i];
        for (int64_t k = i + 1; k < m; ++k) t -= L[k * m + i] * x[k];
        x[i] = t / L[i * m + i];
    }
}

template <typename T>
struct Work {
    std::vector<T> pg, v, w, M, Y, S, b;
    std::vector<int64_t> fi, c0;
    Work(int64_t n, int64_t J)
        : pg(n), v(n), w(n), M(n * n), Y((1 + 2 * J) * n), S(4 * J * J), b(2 * J), fi(n), c0(2 * J) {}
};

// kkt.kkt_step for one request: d (n) from H (n x n), g (n), free (n), bind_s (J).
template <typename T>
void kkt_one(const Shape<T>& sh, const T* H, const T* g, const bool* fr, const bool* bs, T* d, Work<T>& wk) {
    const int64_t n = sh.n, J = sh.J, p = sh.p;
    const T tiny = std::numeric_limits<T>::min();
    T* pg = wk.pg.data();
    T* v = wk.v.data();
    T* w = wk.w.data();
    // reduce (kkt.reduce): per joint, Gram-Schmidt of the hyperplane and slab normals on the free weights
    bool wused[64];
    bool vused[64];
    for (int64_t j = 0; j < J; ++j) {
        const T* aj = sh.a + j * p;
        const T* sj = sh.gs + j * p;
        const bool* fj = fr + j * p;
        const T* gj = g + j * p;
        T* vj = v + j * p;
        T* wj = w + j * p;
        T* pj = pg + j * p;
        T vv = 0, xv = 0;
        for (int64_t i = 0; i < p; ++i) {
            vj[i] = fj[i] ? aj[i] : T(0);
            vv += vj[i] * vj[i];
        }
        const T vinv = vv > tiny ? T(1) / vv : T(0);
        for (int64_t i = 0; i < p; ++i) xv += (fj[i] ? gj[i] : T(0)) * vj[i];
        T wv = 0, w0 = 0;
        for (int64_t i = 0; i < p; ++i) {
            const T si = fj[i] ? sj[i] : T(0);
            wv += si * vj[i];
            w0 += si * si;
        }
        T ww = 0;
        for (int64_t i = 0; i < p; ++i) {
            pj[i] = (fj[i] ? gj[i] : T(0)) - xv * vinv * vj[i];
            wj[i] = (fj[i] ? sj[i] : T(0)) - wv * vinv * vj[i];
            ww += wj[i] * wj[i];
        }
        // a slab normal in the span of the hyperplane's (on the free weights) leaves rounding noise: no constraint
        const T winv = (ww > tiny && ww > T(1e-20) * w0 && bs[j]) ? T(1) / ww : T(0);
        T xw = 0;
        for (int64_t i = 0; i < p; ++i) xw += pj[i] * wj[i];
        for (int64_t i = 0; i < p; ++i) pj[i] -= xw * winv * wj[i];
        vused[j] = vv > 0;
        wused[j] = winv > 0 && ww > 0;
    }
    // the free block of H and its Cholesky factor
    int64_t nf = 0;
    for (int64_t i = 0; i < n; ++i)
        if (fr[i]) wk.fi[nf++] = i;
    const int64_t* fi = wk.fi.data();
    bool ok = true;
    for (int64_t i = 0; i < n; ++i) d[i] = T(0);
    if (nf > 0) {
        T* M = wk.M.data();
        for (int64_t r = 0; r < nf; ++r)
            for (int64_t c = 0; c <= r; ++c) M[r * nf + c] = H[fi[r] * n + fi[c]];
        ok = cholesky(M, nf);
        if (ok) {
            // columns: y = L^-1 g_free, then the used constraint normals (joint j's block)
            T* Y = wk.Y.data();
            for (int64_t r = 0; r < nf; ++r) Y[r] = g[fi[r]];
            forward(M, Y, nf);
            // joint j's column is zero above its first free weight (r0): the solve and the products below
            // start there (the skipped terms are exact zeros: the same bits)
            int64_t m = 0;
            int64_t* c0 = wk.c0.data();
            for (int64_t s = 0; s < 2; ++s) {
                for (int64_t j = 0; j < J; ++j) {
                    if (!(s == 0 ? vused[j] : wused[j])) continue;
                    const T* src = (s == 0 ? v : w);
                    T* col = Y + (1 + m) * nf;
                    int64_t r0 = nf;
                    for (int64_t r = 0; r < nf; ++r) {
                        const int64_t i = fi[r];
                        const bool in = i / p == j;
                        col[r] = in ? src[i] : T(0);
                        if (in && r < r0) r0 = r;
                    }
                    forward_from(M, col, nf, r0);
                    c0[m] = r0;
                    ++m;
                }
            }
            T* z = Y;   // z = y + Y_C mu, in place of y
            if (m > 0) {
                T* S = wk.S.data();
                T* b = wk.b.data();
                for (int64_t r = 0; r < m; ++r) {
                    const T* cr = Y + (1 + r) * nf;
                    for (int64_t c = 0; c <= r; ++c) {
                        const T* cc = Y + (1 + c) * nf;
                        T t = 0;
                        for (int64_t k = std::max(c0[r], c0[c]); k < nf; ++k) t += cr[k] * cc[k];
                        S[r * m + c] = t;
                    }
                    T t = 0;
                    for (int64_t k = c0[r]; k < nf; ++k) t += cr[k] * Y[k];
                    b[r] = t;
                }
                ok = cholesky(S, m);
                if (ok) {
                    forward(S, b, m);
                    backward(S, b, m);   // b = S^-1 Y_C^T y; mu = -b
                    for (int64_t r = 0; r < m; ++r) {
                        const T* cr = Y + (1 + r) * nf;
                        const T mu = -b[r];
                        for (int64_t k = c0[r]; k < nf; ++k) z[k] += cr[k] * mu;
                    }
                }
            }
            if (ok) {
                backward(M, z, nf);
                for (int64_t r = 0; r < nf; ++r) d[fi[r]] = -z[r];
            }
        }
    }
    if (ok)
        for (int64_t i = 0; i < n; ++i)
            if (!std::isfinite(d[i])) { ok = false; break; }
    if (!ok)
        for (int64_t i = 0; i < n; ++i) d[i] = -pg[i];
}

// kkt.newton_step (+ kkt.cap) for one request: d (n) from H, g and its active set (free0 (n), bind0, su,
// s_lo, s_hi, sc (J)); fr (n) and bs (J) are buffers.
template <typename T>
void newton_one(const Shape<T>& sh, const T* Hr, const T* gr, const bool* free0, const bool* bind0,
                const bool* at_lo, const bool* at_hi, const T* su, const T* s_lo, const T* s_hi, const T* sc,
                int64_t rounds, const T* rad, T* dr, Work<T>& wk, char* fr, char* bs) {
    const int64_t n = sh.n, J = sh.J, p = sh.p;
    for (int64_t i = 0; i < n; ++i) fr[i] = free0[i];
    for (int64_t j = 0; j < J; ++j) bs[j] = bind0[j];
    kkt_one(sh, Hr, gr, reinterpret_cast<const bool*>(fr), reinterpret_cast<const bool*>(bs), dr, wk);
    for (int64_t it = 0; it < rounds; ++it) {
        bool any = false;
        for (int64_t i = 0; i < n; ++i) {
            const bool out = fr[i] && ((at_lo[i] && dr[i] < 0) || (at_hi[i] && dr[i] > 0));
            if (out) { fr[i] = 0; any = true; }
        }
        for (int64_t j = 0; j < J; ++j) {
            T ds = 0;
            for (int64_t i = 0; i < p; ++i) ds += sh.gs[j * p + i] * dr[j * p + i];
            const bool s_out = !bs[j] && (((su[j] >= s_hi[j] - sc[j]) && ds > 0) ||
                                          ((su[j] <= s_lo[j] + sc[j]) && ds < 0));
            if (s_out) { bs[j] = 1; any = true; }
        }
        if (!any) break;
        kkt_one(sh, Hr, gr, reinterpret_cast<const bool*>(fr), reinterpret_cast<const bool*>(bs), dr, wk);
    }
    if (rad != nullptr) {   // kkt.cap: shortened to the radius in the max norm
        T dmax = 0;
        for (int64_t i = 0; i < n; ++i) dmax = std::max(dmax, std::abs(dr[i]));
        if (dmax > *rad) {
            const T f = *rad / dmax;
            for (int64_t i = 0; i < n; ++i) dr[i] = dr[i] * f;
        }
    }
}

template <typename T>
void newton_rows(const Shape<T>& sh, const T* H, const T* g, const bool* free0, const bool* bind0,
                 const bool* at_lo, const bool* at_hi, const T* su, const T* s_lo, const T* s_hi, const T* sc,
                 int64_t rounds, const T* rad, T* d, int64_t begin, int64_t end) {
    const int64_t n = sh.n, J = sh.J;
    Work<T> wk(n, J);
    std::vector<char> fr(n), bs(J);
    for (int64_t r = begin; r < end; ++r)
        newton_one(sh, H + r * n * n, g + r * n, free0 + r * n, bind0 + r * J, at_lo + r * n, at_hi + r * n,
                   su + r * J, s_lo + r * J, s_hi + r * J, sc + r * J, rounds, rad != nullptr ? rad + r : nullptr,
                   d + r * n, wk, fr.data(), bs.data());
}

torch::Tensor qn_newton_step(torch::Tensor H, torch::Tensor g, torch::Tensor free, torch::Tensor bind_s,
                             torch::Tensor at_lo, torch::Tensor at_hi, torch::Tensor su, torch::Tensor s_lo,
                             torch::Tensor s_hi, torch::Tensor sc, torch::Tensor a, torch::Tensor gs,
                             int64_t rounds, c10::optional<torch::Tensor> rad) {
    TORCH_CHECK(H.device().is_cpu(), "qn_newton_step: CPU tensors only");
    const int64_t A = free.size(0), J = free.size(1), p = free.size(2), n = J * p;
    TORCH_CHECK(J <= 64, "qn_newton_step: at most 64 joints");
    TORCH_CHECK(H.sizes() == torch::IntArrayRef({A, n, n}) && g.sizes() == torch::IntArrayRef({A, n}),
                "qn_newton_step: H (A, n, n) and g (A, n) expected");
    H = H.contiguous(); g = g.contiguous().to(H.dtype());
    free = free.contiguous(); bind_s = bind_s.contiguous(); at_lo = at_lo.contiguous(); at_hi = at_hi.contiguous();
    auto dt = H.dtype();
    su = su.contiguous().to(dt); s_lo = s_lo.contiguous().to(dt); s_hi = s_hi.contiguous().to(dt);
    sc = sc.contiguous().to(dt); a = a.contiguous().to(dt); gs = gs.contiguous().to(dt);
    auto d = torch::empty({A, n}, H.options());
    torch::Tensor radc;
    if (rad.has_value()) {
        radc = rad->contiguous().to(dt);
        TORCH_CHECK(radc.numel() == A, "qn_newton_step: rad (A,) expected");
    }
    AT_DISPATCH_FLOATING_TYPES(H.scalar_type(), "qn_newton_step", [&] {
        const scalar_t* rp = rad.has_value() ? radc.data_ptr<scalar_t>() : nullptr;
        Shape<scalar_t> sh{n, J, p, a.data_ptr<scalar_t>(), gs.data_ptr<scalar_t>()};
        const scalar_t* Hp = H.data_ptr<scalar_t>();
        const scalar_t* gp = g.data_ptr<scalar_t>();
        const bool* fp = free.data_ptr<bool>();
        const bool* bp = bind_s.data_ptr<bool>();
        const bool* lp = at_lo.data_ptr<bool>();
        const bool* hp = at_hi.data_ptr<bool>();
        const scalar_t* sup = su.data_ptr<scalar_t>();
        const scalar_t* slp = s_lo.data_ptr<scalar_t>();
        const scalar_t* shp = s_hi.data_ptr<scalar_t>();
        const scalar_t* scp = sc.data_ptr<scalar_t>();
        scalar_t* dp = d.data_ptr<scalar_t>();
        at::parallel_for(0, A, 64, [&](int64_t b, int64_t e) {
            newton_rows(sh, Hp, gp, fp, bp, lp, hp, sup, slp, shp, scp, rounds, rp, dp, b, e);
        });
    });
    return d;
}

// quasi_newton._bfgs_update for one request: H (n x n) in place, with buffers Hs, rv (n each).
template <typename T>
void bfgs_one(T* Hr, const T* sr, const T* yr, bool upd0, bool rescale, int64_t n, T* Hs, T* rv) {
    T sy = 0, yy = 0, ss = 0;
    for (int64_t i = 0; i < n; ++i) {
        sy += sr[i] * yr[i];
        yy += yr[i] * yr[i];
        ss += sr[i] * sr[i];
    }
    if (rescale && sy > 0 && yy > 0) {   // initial matrix re-scaled to y'y / s'y
        const T scl = yy / sy;
        for (int64_t i = 0; i < n * n; ++i) Hr[i] = T(0);
        for (int64_t i = 0; i < n; ++i) Hr[i * n + i] = scl;
    }
    if (!upd0) return;
    T sHs = 0;
    for (int64_t i = 0; i < n; ++i) {
        T t = 0;
        for (int64_t k = 0; k < n; ++k) t += Hr[i * n + k] * sr[k];
        Hs[i] = t;
        sHs += sr[i] * t;
    }
    if (!(ss > 0 && sHs > 0)) return;
    T theta = T(1);
    if (!(sy >= T(0.2) * sHs)) {   // Powell damping keeps the matrix positive definite
        const T den = sHs - sy;
        theta = T(0.8) * sHs / (den != 0 ? den : T(1));
    }
    T sr_ = 0;
    for (int64_t i = 0; i < n; ++i) {
        rv[i] = theta * yr[i] + (1 - theta) * Hs[i];
        sr_ += sr[i] * rv[i];
    }
    if (!(sr_ > 0)) return;
    // by the reciprocals (no division per element; agrees with the PyTorch reference to rounding); the lower
    // triangle computed and mirrored, so H stays exactly symmetric (the Cholesky reads the lower triangle,
    // H s the rows: an (i, k) / (k, i) pair rounded apart would make the two disagree)
    const T ia = T(1) / sHs, ib = T(1) / sr_;
    for (int64_t i = 0; i < n; ++i) {
        for (int64_t k = 0; k <= i; ++k) {
            const T hh = Hs[i] * Hs[k], rr = rv[i] * rv[k];
            const T v = Hr[i * n + k] - hh * ia + rr * ib;
            Hr[i * n + k] = v;
            Hr[k * n + i] = v;
        }
    }
}

template <typename T>
void bfgs_rows(T* H, const T* s, const T* y, const bool* upd0, const bool* rescale, int64_t n, int64_t begin,
               int64_t end) {
    std::vector<T> Hs(n), rv(n);
    for (int64_t row = begin; row < end; ++row)
        bfgs_one(H + row * n * n, s + row * n, y + row * n, upd0[row], rescale[row], n, Hs.data(), rv.data());
}

torch::Tensor qn_bfgs_update(torch::Tensor H, torch::Tensor s, torch::Tensor y, torch::Tensor upd0,
                             torch::Tensor rescale) {
    TORCH_CHECK(H.device().is_cpu(), "qn_bfgs_update: CPU tensors only");
    const int64_t A = H.size(0), n = H.size(1);
    auto out = H.contiguous().clone();
    s = s.contiguous().to(H.dtype()); y = y.contiguous().to(H.dtype());
    upd0 = upd0.contiguous(); rescale = rescale.contiguous();
    AT_DISPATCH_FLOATING_TYPES(H.scalar_type(), "qn_bfgs_update", [&] {
        scalar_t* Hp = out.data_ptr<scalar_t>();
        const scalar_t* sp = s.data_ptr<scalar_t>();
        const scalar_t* yp = y.data_ptr<scalar_t>();
        const bool* up = upd0.data_ptr<bool>();
        const bool* rp = rescale.data_ptr<bool>();
        at::parallel_for(0, A, 64, [&](int64_t b, int64_t e) { bfgs_rows(Hp, sp, yp, up, rp, n, b, e); });
    });
    return out;
}

// kkt.active_set (no via-points) for rows [begin, end): writes free, bind_s, pg, at_lo, at_hi, su, sc.
template <typename T>
void active_rows(int64_t J, int64_t p, const T* u, const T* g, const T* lo, const T* hi, bool per_row_box,
                 const T* a, const T* gs, const T* s_lo, const T* s_hi, const T* eps, bool* fr, bool* bs, T* pg,
                 bool* at_lo, bool* at_hi, T* su, T* sc, int64_t begin, int64_t end) {
    const T tiny = std::numeric_limits<T>::min();
    const T meps = std::numeric_limits<T>::epsilon();
    const int64_t n = J * p;
    std::vector<T> x1(p), w(p), v(p);
    for (int64_t r = begin; r < end; ++r) {
        const T e = eps[r];
        const T* lor = lo + (per_row_box ? r * n : 0);
        const T* hir = hi + (per_row_box ? r * n : 0);
        for (int64_t j = 0; j < J; ++j) {
            const int64_t o = r * n + j * p;
            const T* uj = u + o;
            const T* gj = g + o;
            const T* aj = a + j * p;
            const T* sj = gs + j * p;
            bool* fj = fr + o;
            bool* lj = at_lo + o;
            bool* hj = at_hi + o;
            // binding bounds: within eps of a bound and the Lagrangian gradient pointing out of the box
            T n2 = 0, ag = 0;
            for (int64_t i = 0; i < p; ++i) {
                const T l = lor[j * p + i], h = hir[j * p + i];
                const bool slot = h > l;
                lj[i] = (uj[i] <= l + e) && slot;
                hj[i] = (uj[i] >= h - e) && slot;
                const bool f0 = slot && !lj[i] && !hj[i];
                fj[i] = f0;
                const T af = f0 ? aj[i] : T(0);
                n2 += af * af;
                ag += af * gj[i];
            }
            const T lam = n2 > tiny ? -ag / n2 : T(0);
            for (int64_t i = 0; i < p; ++i) {
                const T gl = gj[i] + lam * aj[i];
                fj[i] = fj[i] || (lj[i] && gl < 0) || (hj[i] && gl > 0);
            }
            // the slab: value, activity tolerance, reduced gradient without and (if it binds) with it
            T s = 0, sa = 0;
            for (int64_t i = 0; i < p; ++i) {
                s += sj[i] * uj[i];
                sa += std::abs(sj[i]);
            }
            const int64_t q = r * J + j;
            T shi = std::abs(s_hi[q]);
            if (!std::isfinite(shi)) shi = T(0);
            const T tol = T(64) * meps * (sa + shi + T(1)) + T(1e-12);
            su[q] = s;
            sc[q] = tol;
            T vv = 0;
            for (int64_t i = 0; i < p; ++i) {
                v[i] = fj[i] ? aj[i] : T(0);
                vv += v[i] * v[i];
            }
            const T vinv = vv > tiny ? T(1) / vv : T(0);
            T xv = 0, wv = 0;
            for (int64_t i = 0; i < p; ++i) {
                xv += (fj[i] ? gj[i] : T(0)) * v[i];
                wv += (fj[i] ? sj[i] : T(0)) * v[i];
            }
            T ds = 0, ww = 0, w0 = 0;
            for (int64_t i = 0; i < p; ++i) {
                x1[i] = (fj[i] ? gj[i] : T(0)) - xv * vinv * v[i];
                w[i] = (fj[i] ? sj[i] : T(0)) - wv * vinv * v[i];
                ds -= sj[i] * x1[i];
                ww += w[i] * w[i];
                w0 += (fj[i] ? sj[i] * sj[i] : T(0));
            }
            const bool b = ((s >= s_hi[q] - tol) && ds > 0) || ((s <= s_lo[q] + tol) && ds < 0);
            bs[q] = b;
            T* pj = pg + o;
            if (b) {
                const T winv = (ww > tiny && ww > T(1e-20) * w0) ? T(1) / ww : T(0);
                T xw = 0;
                for (int64_t i = 0; i < p; ++i) xw += x1[i] * w[i];
                for (int64_t i = 0; i < p; ++i) pj[i] = x1[i] - xw * winv * w[i];
            } else {
                for (int64_t i = 0; i < p; ++i) pj[i] = x1[i];
            }
        }
    }
}

std::vector<torch::Tensor> qn_active_set(torch::Tensor u, torch::Tensor g, torch::Tensor lo, torch::Tensor hi,
                                         torch::Tensor a, torch::Tensor gs, torch::Tensor s_lo, torch::Tensor s_hi,
                                         torch::Tensor eps) {
    TORCH_CHECK(u.device().is_cpu(), "qn_active_set: CPU tensors only");
    const int64_t A = u.size(0), J = u.size(1), p = u.size(2);
    auto dt = u.dtype();
    u = u.contiguous(); g = g.contiguous().to(dt);
    const bool per_row = lo.dim() == 3;
    lo = lo.contiguous().to(dt); hi = hi.contiguous().to(dt);
    a = a.contiguous().to(dt); gs = gs.contiguous().to(dt);
    s_lo = s_lo.contiguous().to(dt); s_hi = s_hi.contiguous().to(dt); eps = eps.contiguous().to(dt);
    auto bopt = u.options().dtype(torch::kBool);
    auto fr = torch::empty({A, J, p}, bopt), at_lo = torch::empty({A, J, p}, bopt), at_hi = torch::empty({A, J, p}, bopt);
    auto bs = torch::empty({A, J}, bopt);
    auto pg = torch::empty({A, J, p}, u.options());
    auto su = torch::empty({A, J}, u.options()), sc = torch::empty({A, J}, u.options());
    AT_DISPATCH_FLOATING_TYPES(u.scalar_type(), "qn_active_set", [&] {
        const scalar_t* up = u.data_ptr<scalar_t>();
        const scalar_t* gp = g.data_ptr<scalar_t>();
        const scalar_t* lp = lo.data_ptr<scalar_t>();
        const scalar_t* hp = hi.data_ptr<scalar_t>();
        const scalar_t* ap = a.data_ptr<scalar_t>();
        const scalar_t* sp = gs.data_ptr<scalar_t>();
        const scalar_t* slp = s_lo.data_ptr<scalar_t>();
        const scalar_t* shp = s_hi.data_ptr<scalar_t>();
        const scalar_t* ep = eps.data_ptr<scalar_t>();
        bool* frp = fr.data_ptr<bool>();
        bool* bsp = bs.data_ptr<bool>();
        bool* alp = at_lo.data_ptr<bool>();
        bool* ahp = at_hi.data_ptr<bool>();
        scalar_t* pgp = pg.data_ptr<scalar_t>();
        scalar_t* sup = su.data_ptr<scalar_t>();
        scalar_t* scp = sc.data_ptr<scalar_t>();
        at::parallel_for(0, A, 64, [&](int64_t b, int64_t e) {
            active_rows(J, p, up, gp, lp, hp, per_row, ap, sp, slp, shp, ep, frp, bsp, pgp, alp, ahp, sup, scp, b, e);
        });
    });
    return {fr, bs, pg, at_lo, at_hi, s_lo, s_hi, su, sc};
}

// projection._project_box_hyperplane for one vector (p): breakpoints of the multiplier sorted, the root of
// S(λ) = a·clip(y − λ a) located among them and solved on its linear piece, then polished twice on the free
// coordinates. Returns whether the set is empty (to tolerance).
template <typename T>
bool box_hyperplane(int64_t p, const T* y, const T* a, T r, const T* lo, const T* hi, T* x, T* bps, T* S) {
    const T tiny = std::numeric_limits<T>::min();
    const T tol0 = T(64) * std::numeric_limits<T>::epsilon();
    const int64_t K = 2 * p;
    for (int64_t i = 0; i < p; ++i) {
        const bool nz = a[i] != 0;
        bps[i] = nz ? (y[i] - hi[i]) / a[i] : T(0);
        bps[p + i] = nz ? (y[i] - lo[i]) / a[i] : T(0);
    }
    // NaN breakpoints (NaN input: the caller sends that pair to projection.py) sort last: std::sort needs a
    // strict weak order, and < alone is none with NaN (undefined behaviour)
    std::sort(bps, bps + K, [](T u, T v) { return u < v || (u == u && v != v); });
    T smin = 0, smax = 0, scale = 0;
    for (int64_t i = 0; i < p; ++i) {
        const T u = a[i] * lo[i], v = a[i] * hi[i];
        smin += std::min(u, v);
        smax += std::max(u, v);
        scale += std::abs(a[i]) * std::max(std::abs(lo[i]), std::abs(hi[i]));
    }
    scale += std::abs(r) + T(1);
    const T tol = tol0 * scale;
    const bool empty = (r > smax + tol) || (r < smin - tol);
    int64_t count = 0;
    for (int64_t k = 0; k < K; ++k) {
        T t = 0;
        for (int64_t i = 0; i < p; ++i) t += std::min(std::max(y[i] - bps[k] * a[i], lo[i]), hi[i]) * a[i];
        S[k] = t;
        count += t >= r;
    }
    const int64_t k = std::min(std::max(count - 1, int64_t(0)), K - 2);
    const T denom = S[k] - S[k + 1];
    T frac = denom > tiny ? (S[k] - r) / denom : T(0);
    frac = std::min(std::max(frac, T(0)), T(1));
    T lam = bps[k] + frac * (bps[k + 1] - bps[k]);
    if (count == 0) lam = bps[0];
    if (count == K) lam = bps[K - 1];
    for (int64_t i = 0; i < p; ++i) x[i] = std::min(std::max(y[i] - lam * a[i], lo[i]), hi[i]);
    for (int it = 0; it < 2; ++it) {
        T ax = 0, n2 = 0;
        for (int64_t i = 0; i < p; ++i) {
            ax += a[i] * x[i];
            if (a[i] != 0 && x[i] > lo[i] && x[i] < hi[i]) n2 += a[i] * a[i];
        }
        if (!(n2 > tiny) || empty) continue;
        const T step = (r - ax) / n2;
        for (int64_t i = 0; i < p; ++i)
            if (a[i] != 0 && x[i] > lo[i] && x[i] < hi[i]) x[i] = std::min(std::max(x[i] + step * a[i], lo[i]), hi[i]);
    }
    return empty;
}

// One pair of qn_project_pairs: x = the box ∩ hyperplane projection of y; true where the slab then needs
// the slab solve of projection.py (the slab violated, the set empty (best effort) or NaN input (its error)).
template <typename T>
bool project_pair(int64_t p, const T* y, const T* a, T r, const T* g, T s_lo, T s_hi, const T* lo, const T* hi,
                  T* x, T* bps, T* S) {
    const T tol0 = T(64) * std::numeric_limits<T>::epsilon();
    const bool empty = box_hyperplane<T>(p, y, a, r, lo, hi, x, bps, S);
    T gx = 0, sg = 0;
    bool nan = false;
    for (int64_t i = 0; i < p; ++i) {
        nan = nan || std::isnan(y[i]);
        gx += g[i] * x[i];
        sg += std::abs(g[i]) * std::max(std::abs(lo[i]), std::abs(hi[i]));
    }
    T sb = std::max(std::abs(s_lo), std::abs(s_hi));
    if (!std::isfinite(sb)) sb = T(0);
    const T tol = tol0 * (sg + sb + T(1));
    return nan || empty || gx > s_hi + tol || gx < s_lo - tol;
}

// The projection of R vectors y (R, p) onto box ∩ hyperplane where it meets the slab (need = false);
// need = true where it does not (those take the slab solve of projection.py).
std::vector<torch::Tensor> qn_project_pairs(torch::Tensor y, torch::Tensor a, torch::Tensor r, torch::Tensor g,
                                            torch::Tensor s_lo, torch::Tensor s_hi, torch::Tensor lo, torch::Tensor hi) {
    TORCH_CHECK(y.device().is_cpu() && y.dim() == 2, "qn_project_pairs: CPU (R, p) expected");
    const int64_t R = y.size(0), p = y.size(1);
    auto dt = y.dtype();
    y = y.contiguous(); a = a.contiguous().to(dt); r = r.contiguous().to(dt); g = g.contiguous().to(dt);
    s_lo = s_lo.contiguous().to(dt); s_hi = s_hi.contiguous().to(dt); lo = lo.contiguous().to(dt); hi = hi.contiguous().to(dt);
    auto x = torch::empty({R, p}, y.options());
    auto need = torch::empty({R}, y.options().dtype(torch::kBool));
    AT_DISPATCH_FLOATING_TYPES(y.scalar_type(), "qn_project_pairs", [&] {
        const scalar_t* yp = y.data_ptr<scalar_t>();
        const scalar_t* ap = a.data_ptr<scalar_t>();
        const scalar_t* rp = r.data_ptr<scalar_t>();
        const scalar_t* gp = g.data_ptr<scalar_t>();
        const scalar_t* slp = s_lo.data_ptr<scalar_t>();
        const scalar_t* shp = s_hi.data_ptr<scalar_t>();
        const scalar_t* lp = lo.data_ptr<scalar_t>();
        const scalar_t* hp = hi.data_ptr<scalar_t>();
        scalar_t* xp = x.data_ptr<scalar_t>();
        bool* np = need.data_ptr<bool>();
        at::parallel_for(0, R, 256, [&](int64_t b, int64_t e) {
            std::vector<scalar_t> bps(2 * p), S(2 * p);
            for (int64_t q = b; q < e; ++q) {
                const int64_t o = q * p;
                np[q] = project_pair<scalar_t>(p, yp + o, ap + o, rp[q], gp + o, slp[q], shp[q], lp + o, hp + o,
                                               xp + o, bps.data(), S.data());
            }
        });
    });
    return {x, need};
}

// limit_repair.qp_box_rows_ineq for one problem: min ½‖x − x0‖² s.t. E x = e (k rows), G x <= h (m rows),
// primal-dual interior point with Mehrotra's predictor-corrector, infeasible start at x0. A problem that
// cannot move (a failed factorisation, a non-finite step) stays where it is, as in the batched code.
template <typename T>
bool ipm_one(int64_t p, int64_t k, int64_t m, const T* x0, const T* E, const T* e, const T* G, const T* h,
             int64_t max_iter, T tol, T fraction, T* x) {
    const T tiny = std::numeric_limits<T>::min();
    const T inf = std::numeric_limits<T>::infinity();
    std::vector<T> s(m), z(m, T(1)), y(k, T(0)), rd(p), re(k), rp(m), W(m), H(p * p), HiEt(p * k), S(k * k);
    std::vector<T> rhs(p), tmp(m), dx(p), dy(k), ds(m), dz(m), dsa(m), dza(m), rc(m);
    std::vector<char> used(k);
    for (int64_t r = 0; r < k; ++r) {
        bool u = false;
        for (int64_t i = 0; i < p; ++i) u = u || E[r * p + i] != 0;
        used[r] = u;
    }
    T gmax = 0, hmax = 0;
    for (int64_t j = 0; j < m * p; ++j) gmax = std::max(gmax, std::abs(G[j]));
    for (int64_t j = 0; j < m; ++j) hmax = std::max(hmax, std::abs(h[j]));
    for (int64_t i = 0; i < p; ++i) x[i] = x0[i];
    for (int64_t j = 0; j < m; ++j) {
        T gx = 0;
        for (int64_t i = 0; i < p; ++i) gx += G[j * p + i] * x[i];
        s[j] = std::max(h[j] - gx, T(1));
    }
    auto max_step = [&](const std::vector<T>& v, const std::vector<T>& dv) {
        T a = inf;
        for (int64_t j = 0; j < m; ++j)
            if (dv[j] < 0) a = std::min(a, -v[j] / dv[j]);
        return std::min(a, T(1));
    };
    bool conv = false;
    for (int64_t it = 0; it < max_iter; ++it) {
        T rdmax = 0, remax = 0, rpmax = 0, mu = 0, dxmax = 0, zmax = 0;
        for (int64_t i = 0; i < p; ++i) {
            T t = x[i] - x0[i];
            dxmax = std::max(dxmax, std::abs(t));
            for (int64_t r = 0; r < k; ++r) t += E[r * p + i] * y[r];
            for (int64_t j = 0; j < m; ++j) t += G[j * p + i] * z[j];
            rd[i] = t;
            rdmax = std::max(rdmax, std::abs(t));
        }
        for (int64_t r = 0; r < k; ++r) {
            T t = 0;
            for (int64_t i = 0; i < p; ++i) t += E[r * p + i] * x[i];
            re[r] = t - e[r];
            remax = std::max(remax, std::abs(re[r]));
        }
        for (int64_t j = 0; j < m; ++j) {
            T t = 0;
            for (int64_t i = 0; i < p; ++i) t += G[j * p + i] * x[i];
            rp[j] = t + s[j] - h[j];
            rpmax = std::max(rpmax, std::abs(rp[j]));
            mu += s[j] * z[j];
            zmax = std::max(zmax, std::abs(z[j]));
        }
        mu /= T(m);
        const T scale = T(1) + hmax;
        const T dscale = T(1) + dxmax + zmax * gmax;
        if (rdmax <= tol * dscale && remax <= tol * scale && rpmax <= tol * scale && mu <= tol * dscale) {
            conv = true;
            break;
        }
        for (int64_t j = 0; j < m; ++j) W[j] = z[j] / s[j];
        for (int64_t a = 0; a < p; ++a)
            for (int64_t b = 0; b <= a; ++b) {
                T t = a == b ? T(1) : T(0);
                for (int64_t j = 0; j < m; ++j) t += G[j * p + a] * W[j] * G[j * p + b];
                H[a * p + b] = t;
            }
        if (!cholesky(H.data(), p)) break;   // cannot move: every later iteration would be the same
        for (int64_t r = 0; r < k; ++r) {    // HiEt column r = H^-1 E_r
            for (int64_t i = 0; i < p; ++i) rhs[i] = E[r * p + i];
            forward(H.data(), rhs.data(), p);
            backward(H.data(), rhs.data(), p);
            for (int64_t i = 0; i < p; ++i) HiEt[i * k + r] = rhs[i];
        }
        for (int64_t a = 0; a < k; ++a)
            for (int64_t b = 0; b <= a; ++b) {
                T t = 0;
                for (int64_t i = 0; i < p; ++i) t += E[a * p + i] * HiEt[i * k + b];
                S[a * k + b] = t + ((a == b && !used[a]) ? T(1) : T(0));
            }
        if (k > 0 && !cholesky(S.data(), k)) break;
        // the Newton step for the complementarity target rc (s∘z = rc after the step)
        auto solve = [&]() {
            for (int64_t j = 0; j < m; ++j) tmp[j] = (rc[j] - s[j] * z[j] + z[j] * rp[j]) / s[j];
            for (int64_t i = 0; i < p; ++i) {
                T t = -rd[i];
                for (int64_t j = 0; j < m; ++j) t -= G[j * p + i] * tmp[j];
                rhs[i] = t;
            }
            forward(H.data(), rhs.data(), p);
            backward(H.data(), rhs.data(), p);   // rhs = Hr
            for (int64_t r = 0; r < k; ++r) {
                T t = re[r];
                for (int64_t i = 0; i < p; ++i) t += E[r * p + i] * rhs[i];
                dy[r] = t;
            }
            if (k > 0) {
                forward(S.data(), dy.data(), k);
                backward(S.data(), dy.data(), k);
            }
            for (int64_t i = 0; i < p; ++i) {
                T t = rhs[i];
                for (int64_t r = 0; r < k; ++r) t -= HiEt[i * k + r] * dy[r];
                dx[i] = t;
            }
            for (int64_t j = 0; j < m; ++j) {
                T t = 0;
                for (int64_t i = 0; i < p; ++i) t += G[j * p + i] * dx[i];
                ds[j] = -rp[j] - t;
                dz[j] = (rc[j] - s[j] * z[j] - z[j] * ds[j]) / s[j];
            }
        };
        for (int64_t j = 0; j < m; ++j) rc[j] = 0;
        solve();
        const T a_aff = std::min(max_step(s, ds), max_step(z, dz));
        T mu_aff = 0;
        for (int64_t j = 0; j < m; ++j) mu_aff += (s[j] + a_aff * ds[j]) * (z[j] + a_aff * dz[j]);
        mu_aff /= T(m);
        T sigma = std::min(std::max(mu_aff / std::max(mu, tiny), T(0)), T(1));
        sigma = sigma * sigma * sigma;
        for (int64_t j = 0; j < m; ++j) rc[j] = sigma * mu - ds[j] * dz[j];
        solve();
        const T alpha = std::min(fraction * std::min(max_step(s, ds), max_step(z, dz)), T(1));
        bool fin = alpha > 0;
        for (int64_t i = 0; i < p && fin; ++i) fin = std::isfinite(dx[i]);
        for (int64_t r = 0; r < k && fin; ++r) fin = std::isfinite(dy[r]);
        for (int64_t j = 0; j < m && fin; ++j) fin = std::isfinite(ds[j]) && std::isfinite(dz[j]);
        if (!fin) break;
        for (int64_t i = 0; i < p; ++i) x[i] += alpha * dx[i];
        for (int64_t r = 0; r < k; ++r) y[r] += alpha * dy[r];
        for (int64_t j = 0; j < m; ++j) {
            s[j] += alpha * ds[j];
            z[j] += alpha * dz[j];
        }
    }
    return conv;
}

std::vector<torch::Tensor> qn_qp_box_rows_ineq(torch::Tensor x0, torch::Tensor E, torch::Tensor e, torch::Tensor G,
                                               torch::Tensor h, int64_t max_iter, double tol, double fraction) {
    TORCH_CHECK(x0.device().is_cpu() && x0.dim() == 2 && E.dim() == 3 && G.dim() == 3,
                "qn_qp_box_rows_ineq: CPU x0 (R, p), E (R, k, p), G (R, m, p) expected");
    const int64_t R = x0.size(0), p = x0.size(1), k = E.size(1), m = G.size(1);
    auto dt = x0.dtype();
    x0 = x0.contiguous(); E = E.contiguous().to(dt); e = e.contiguous().to(dt);
    G = G.contiguous().to(dt); h = h.contiguous().to(dt);
    auto x = torch::empty({R, p}, x0.options());
    auto conv = torch::empty({R}, x0.options().dtype(torch::kBool));
    AT_DISPATCH_FLOATING_TYPES(x0.scalar_type(), "qn_qp_box_rows_ineq", [&] {
        const scalar_t* xp0 = x0.data_ptr<scalar_t>();
        const scalar_t* Ep = E.data_ptr<scalar_t>();
        const scalar_t* ep = e.data_ptr<scalar_t>();
        const scalar_t* Gp = G.data_ptr<scalar_t>();
        const scalar_t* hp = h.data_ptr<scalar_t>();
        scalar_t* xp = x.data_ptr<scalar_t>();
        bool* cp = conv.data_ptr<bool>();
        at::parallel_for(0, R, 1, [&](int64_t b, int64_t en) {
            for (int64_t q = b; q < en; ++q)
                cp[q] = ipm_one<scalar_t>(p, k, m, xp0 + q * p, Ep + q * k * p, ep + q * k, Gp + q * m * p, hp + q * m,
                                          max_iter, scalar_t(tol), scalar_t(fraction), xp + q * p);
        });
    });
    return {x, conv};
}

// ---------------------------------------------------------------------------------------------------------
// The per-iteration bookkeeping of quasi_newton.optimise_qn (its kernel loop, _kernel_iteration): two calls
// per iteration working per request, in place on the full-B state tensors, on the rows idx. See
// quasi_newton.py for the reference (the PyTorch loop) and the order of the state list.
//
//   qn_loop_a: counts the evaluation, offers it to the best iterate, line-search decision, BFGS update,
//              accept, the inner-convergence tests, the ε-active set at the new point, the first matrix of
//              a fresh start, the radius update (per-row flags F_* in the state; returns nothing).
//   qn_loop_b: the multiplier-update decision (and the update with the step at the new multipliers), the
//              Newton step (with the penalty's exact Hessian where there is a penalty term), the next trial
//              with its projection and the descent fallback, the no-move test, done. A trial whose offset slab
//              needs projection.py's slab solve is left to Python (flagged F_PY). Returns (rows still
//              running, #multiplier updates, #rows left to Python).

enum Flag : int64_t { F_ACCEPT = 0, F_FRESH, F_FINITE, F_INNER, F_HR, F_INIT, F_INFEAS, F_FINISH, F_GAVEUP,
                      F_ALUPD, F_PY, NFLAGS };
enum Val : int64_t { V_AL = 0, V_TOTAL, V_FA, V_DP, V_VIOL, V_EPS, V_WA, NVALS };
enum St : int64_t { S_U = 0, S_F, S_FO, S_G, S_GO, S_H, S_D, S_ALPHA, S_RADIUS, S_PGLAST, S_DPHI, S_FRESH, S_NACC,
                    S_SLOW, S_SINCE, S_VIOL, S_FMARK, S_MODELLED, S_CUROBJ, S_UTRY, S_REQSTEPS, S_CONV, S_DONE,
                    S_BU, S_BOBJ, S_BVIOL, S_BFEAS, S_PW, S_PLAST, S_PNUANY, S_FLAGS, S_VALS, S_AFREE, S_ALO,
                    S_AHI, S_ABS, S_ASU, S_ASC, NSTATE };

constexpr double ARMIJO = 1e-4, XTOL = 1e-9, GTOL = 1e-10, ALPHA_MIN = 1e-6, FLOOR = 1e-14, ACTIVE_EPS = 1e-10,
                 ACTIVE_EPS_MAX = 1e-3, WINDOW_FACTOR = 1.0, RADIUS_MAX = 1.0, RADIUS_MIN = 1e-3,
                 RADIUS_GROWTH = 4.0, AL_STALL = 0.9, PENALTY_GROWTH = 10.0, PENALTY_MAX = 1e10;
constexpr int64_t WINDOW = 10, INNER_MAX = 25, SLOW_STEPS = 1;

void check_state(const std::vector<torch::Tensor>& S, int64_t B, int64_t J, int64_t p) {
    TORCH_CHECK((int64_t)S.size() == NSTATE, "qn_loop: ", NSTATE, " state tensors expected, got ", S.size());
    const int64_t n = J * p;
    auto dt = S[S_U].scalar_type();
    struct Spec { int64_t i; c10::ScalarType t; int64_t numel; };
    const auto L = torch::kLong, Bo = torch::kBool;
    const Spec specs[] = {
        {S_U, dt, B * n}, {S_F, dt, B}, {S_FO, dt, B}, {S_G, dt, B * n}, {S_GO, dt, B * n}, {S_H, dt, B * n * n},
        {S_D, dt, B * n}, {S_ALPHA, dt, B}, {S_RADIUS, dt, B}, {S_PGLAST, dt, B}, {S_DPHI, dt, B}, {S_FRESH, Bo, B},
        {S_NACC, L, B}, {S_SLOW, L, B}, {S_SINCE, L, B}, {S_VIOL, dt, B}, {S_FMARK, dt, B}, {S_MODELLED, Bo, B},
        {S_CUROBJ, dt, B}, {S_UTRY, dt, B * n}, {S_REQSTEPS, L, B}, {S_CONV, Bo, B}, {S_DONE, Bo, B},
        {S_BU, dt, B * n}, {S_BOBJ, dt, B}, {S_BVIOL, dt, B}, {S_BFEAS, Bo, B}, {S_PW, dt, B}, {S_PLAST, dt, B},
        {S_PNUANY, Bo, B}, {S_FLAGS, Bo, B * NFLAGS}, {S_VALS, dt, B * NVALS}, {S_AFREE, Bo, B * n},
        {S_ALO, Bo, B * n}, {S_AHI, Bo, B * n}, {S_ABS, Bo, B * J}, {S_ASU, dt, B * J}, {S_ASC, dt, B * J}};
    for (const auto& s : specs) {
        const auto& t = S[s.i];
        TORCH_CHECK(t.device().is_cpu() && t.is_contiguous() && t.scalar_type() == s.t && t.numel() == s.numel,
                    "qn_loop: state tensor ", s.i, " must be a contiguous CPU tensor of ", s.numel, " elements of ",
                    c10::toString(s.t), ", got ", t.sizes(), " ", c10::toString(t.scalar_type()));
    }
}

// the (per-request) weight box: lo_u, hi_u (J, p) times the request's box scale (if widened)
template <typename T>
void box_of(int64_t n, const T* lo_u, const T* hi_u, const T* scale, int64_t b, T* lo, T* hi) {
    if (scale == nullptr) {
        for (int64_t i = 0; i < n; ++i) { lo[i] = lo_u[i]; hi[i] = hi_u[i]; }
    } else {
        const T s = scale[b];
        for (int64_t i = 0; i < n; ++i) { lo[i] = lo_u[i] * s; hi[i] = hi_u[i] * s; }
    }
}

// The running rows idx: each in [0, B) and none twice (a repeated row would be updated twice, and by two
// threads at once under parallel_for); O(A + B), next to the iteration's O(A n^3).
void check_rows(const torch::Tensor& idx, int64_t B, const char* name) {
    const int64_t A = idx.numel();
    const int64_t* ip = idx.data_ptr<int64_t>();
    std::vector<char> seen((size_t)B, 0);
    for (int64_t i = 0; i < A; ++i) {
        TORCH_CHECK(ip[i] >= 0 && ip[i] < B, name, ": row ", ip[i], " of idx is outside [0, ", B, ")");
        TORCH_CHECK(!seen[(size_t)ip[i]], name, ": row ", ip[i], " appears twice in idx");
        seen[(size_t)ip[i]] = 1;
    }
}

void qn_loop_a(torch::Tensor idx, torch::Tensor ut, torch::Tensor obj, torch::Tensor gobj, torch::Tensor total,
                  torch::Tensor gt, torch::Tensor viol, std::vector<torch::Tensor> S, torch::Tensor lo_u,
                  torch::Tensor hi_u, c10::optional<torch::Tensor> box_scale, torch::Tensor a_u, torch::Tensor g_u,
                  torch::Tensor s_lo, torch::Tensor s_hi, double lr, double tol, double ftol, double feas_tol) {
    const int64_t A = idx.numel(), J = a_u.size(0), p = a_u.size(1), n = J * p, B = S[S_F].numel();
    TORCH_CHECK(J <= 64, "qn_loop_a: at most 64 joints");
    check_state(S, B, J, p);
    auto dt = S[S_U].scalar_type();
    idx = idx.contiguous().to(torch::kLong);
    check_rows(idx, B, "qn_loop_a");
    auto cv = [&](torch::Tensor t, int64_t numel, const char* name) {
        t = t.contiguous().to(dt);
        TORCH_CHECK(t.numel() == numel, "qn_loop_a: ", name, " has ", t.numel(), " elements, expected ", numel);
        return t;
    };
    ut = cv(ut, A * n, "ut"); obj = cv(obj, A, "obj"); gobj = cv(gobj, A * n, "gobj"); total = cv(total, A, "total");
    gt = cv(gt, A * n, "gt"); viol = cv(viol, A, "viol");
    lo_u = cv(lo_u, n, "lo_u"); hi_u = cv(hi_u, n, "hi_u"); a_u = cv(a_u, n, "a_u"); g_u = cv(g_u, n, "g_u");
    s_lo = cv(s_lo, B * J, "s_lo"); s_hi = cv(s_hi, B * J, "s_hi");
    torch::Tensor bsc;
    if (box_scale.has_value()) bsc = cv(*box_scale, B, "box_scale");
    AT_DISPATCH_FLOATING_TYPES(S[S_U].scalar_type(), "qn_loop_a", [&] {
        using T = scalar_t;
        const int64_t* ip = idx.data_ptr<int64_t>();
        const T *utp = ut.data_ptr<T>(), *objp = obj.data_ptr<T>(), *gobp = gobj.data_ptr<T>(),
                *totp = total.data_ptr<T>(), *gtp = gt.data_ptr<T>(), *vip = viol.data_ptr<T>();
        const T *lop = lo_u.data_ptr<T>(), *hip = hi_u.data_ptr<T>(), *ap = a_u.data_ptr<T>(), *gsp = g_u.data_ptr<T>();
        const T *slp = s_lo.data_ptr<T>(), *shp = s_hi.data_ptr<T>();
        const T* scp = box_scale.has_value() ? bsc.data_ptr<T>() : nullptr;
        T *u = S[S_U].data_ptr<T>(), *f = S[S_F].data_ptr<T>(), *fo = S[S_FO].data_ptr<T>(), *g = S[S_G].data_ptr<T>(),
          *go = S[S_GO].data_ptr<T>(), *H = S[S_H].data_ptr<T>(), *d = S[S_D].data_ptr<T>(),
          *alpha = S[S_ALPHA].data_ptr<T>(), *radius = S[S_RADIUS].data_ptr<T>(), *pglast = S[S_PGLAST].data_ptr<T>(),
          *dphi = S[S_DPHI].data_ptr<T>(), *vst = S[S_VIOL].data_ptr<T>(), *fmark = S[S_FMARK].data_ptr<T>(),
          *bu = S[S_BU].data_ptr<T>(), *bobj = S[S_BOBJ].data_ptr<T>(), *bviol = S[S_BVIOL].data_ptr<T>(),
          *pw = S[S_PW].data_ptr<T>(), *vals = S[S_VALS].data_ptr<T>(), *asu = S[S_ASU].data_ptr<T>(),
          *asc = S[S_ASC].data_ptr<T>();
        bool *fresh = S[S_FRESH].data_ptr<bool>(), *modelled = S[S_MODELLED].data_ptr<bool>(),
             *bfeas = S[S_BFEAS].data_ptr<bool>(), *nuany = S[S_PNUANY].data_ptr<bool>(),
             *flags = S[S_FLAGS].data_ptr<bool>(), *afree = S[S_AFREE].data_ptr<bool>(),
             *alo = S[S_ALO].data_ptr<bool>(), *ahi = S[S_AHI].data_ptr<bool>(), *abs_ = S[S_ABS].data_ptr<bool>();
        int64_t *nacc = S[S_NACC].data_ptr<int64_t>(), *slow = S[S_SLOW].data_ptr<int64_t>(),
                *reqs = S[S_REQSTEPS].data_ptr<int64_t>();
        const T ft = T(feas_tol), tl = T(tol), fl = T(ftol), lrt = T(lr);
        at::parallel_for(0, A, 64, [&](int64_t beg, int64_t end) {
            std::vector<T> sv(n), yv(n), Hs(n), rv(n), lo(n), hi(n);
            for (int64_t i = beg; i < end; ++i) {
                const int64_t b = ip[i];
                bool* fl_b = flags + b * NFLAGS;
                T* va = vals + b * NVALS;
                const T* ut_i = utp + i * n;
                const T ob = objp[i], tot = totp[i], vi = vip[i];
                reqs[b] += 1;
                // best iterate (BestIterate.update): feasible first, then the objective; else the violation
                {
                    const bool feas_now = vi <= ft && std::isfinite(ob);
                    const bool hf = bfeas[b];
                    const bool better = (feas_now && (!hf || ob < bobj[b])) || (!feas_now && !hf && vi < bviol[b]);
                    if (better) {
                        for (int64_t k = 0; k < n; ++k) bu[b * n + k] = ut_i[k];
                        bobj[b] = ob;
                        bviol[b] = vi;
                    }
                    bfeas[b] = hf || (better && feas_now);
                }
                // line-search decision
                const bool finite = std::isfinite(tot);
                const T fa = f[b], al = alpha[b], dp = dphi[b];
                const bool fr = fresh[b];
                const bool accept = fr || (finite && tot <= fa + T(ARMIJO) * dp);
                // BFGS update on accepted (non-fresh-start) steps
                T* ub = u + b * n;
                T smax = 0;
                for (int64_t k = 0; k < n; ++k) {
                    sv[k] = ut_i[k] - ub[k];
                    yv[k] = gobp[i * n + k] - go[b * n + k];
                    smax = amax_abs(smax, sv[k]);
                }
                const int64_t na = nacc[b];
                const bool moved = accept && !fr;
                T* Hb = H + b * n * n;
                bfgs_one(Hb, sv.data(), yv.data(), moved, moved && na == 0 && !modelled[b], n, Hs.data(), rv.data());
                // accept
                const T dec = fa - tot;
                if (accept) {
                    for (int64_t k = 0; k < n; ++k) {
                        ub[k] = ut_i[k];
                        g[b * n + k] = gtp[i * n + k];
                        go[b * n + k] = gobp[i * n + k];
                    }
                    f[b] = tot;
                    fo[b] = ob;
                }
                const T fnew = accept ? tot : fa;
                // inner convergence: slow steps, the window test, a small step, the line search at its floor
                if (moved) slow[b] = dec <= fl * (1 + std::abs(tot)) ? slow[b] + 1 : 0;
                const bool mark = reqs[b] % WINDOW == 0;
                const bool stalled = mark && (fmark[b] - fnew <= T(WINDOW_FACTOR) * tl * (1 + std::abs(fnew))) && !fr;
                if (mark) fmark[b] = fnew;
                const bool small_step = moved && (smax <= T(XTOL) || slow[b] >= SLOW_STEPS);
                const bool ls_fail = !accept && (al <= T(ALPHA_MIN) || std::abs(dp) <= T(FLOOR) * (1 + std::abs(fa)));
                // ε-active set at the (new) current point
                const T eps = std::min(std::max(pglast[b], T(ACTIVE_EPS)), T(ACTIVE_EPS_MAX));
                box_of(n, lop, hip, scp, b, lo.data(), hi.data());
                T* pgb = yv.data();   // (y is no longer needed)
                active_rows<T>(J, p, ub, g + b * n, lo.data(), hi.data(), false, ap, gsp, slp + b * J, shp + b * J,
                               &eps, afree + b * n, abs_ + b * J, pgb, alo + b * n, ahi + b * n, asu + b * J,
                               asc + b * J, 0, 1);
                T gm = 0;
                for (int64_t k = 0; k < n; ++k) gm = amax_abs(gm, pgb[k]);
                pglast[b] = gm;
                const bool gsmall = gm <= T(GTOL) * (1 + std::abs(fnew));
                // the first matrix of a fresh start of a request that has no curvature yet
                const bool init = accept && fr && na == 0;
                if (init) {
                    const T c0 = gm > 0 ? gm / lrt : T(1);
                    for (int64_t k = 0; k < n * n; ++k) Hb[k] = T(0);
                    for (int64_t k = 0; k < n; ++k) Hb[k * n + k] = c0;
                }
                const T vcur = accept ? vi : vst[b];
                vst[b] = vcur;
                const bool hr = vcur > 0 || nuany[b];
                // step radius
                T rad = radius[b];
                T dmax = 0;
                for (int64_t k = 0; k < n; ++k) dmax = amax_abs(dmax, d[b * n + k]);
                const bool was_cut = dmax >= rad * (1 - T(1e-9));
                if (moved && al < 1) rad = std::min(std::max(smax, T(RADIUS_MIN)), rad);
                if (moved && al >= 1 && was_cut) rad = std::min(rad * T(RADIUS_GROWTH), T(RADIUS_MAX));
                radius[b] = rad;
                const bool inner = (accept && (small_step || gsmall)) || ls_fail || stalled;
                fl_b[F_ACCEPT] = accept; fl_b[F_FRESH] = fr; fl_b[F_FINITE] = finite; fl_b[F_INNER] = inner;
                fl_b[F_HR] = hr; fl_b[F_INIT] = init;
                va[V_AL] = al; va[V_TOTAL] = tot; va[V_FA] = fa; va[V_DP] = dp; va[V_VIOL] = vcur; va[V_EPS] = eps;
                va[V_WA] = pw[b];
            }
        });
    });
}

// _project_trial without via-points for one request: trial (n) = Proj(y); false where a pair needs the slab
// solve of projection.py (the row is then left to Python).
template <typename T>
bool project_row(int64_t J, int64_t p, const T* y, const T* lo, const T* hi, const T* a, const T* gs, const T* r,
                 const T* s_lo, const T* s_hi, T* x, T* bps, T* Sb) {
    const T tol = T(8) * std::numeric_limits<T>::epsilon();
    for (int64_t j = 0; j < J; ++j) {
        const int64_t o = j * p;
        bool inbox = true;
        T ay = 0, gy = 0, aay = 0;
        for (int64_t i = 0; i < p; ++i) {
            inbox = inbox && y[o + i] >= lo[o + i] && y[o + i] <= hi[o + i];
            ay += a[o + i] * y[o + i];
            gy += gs[o + i] * y[o + i];
            aay += std::abs(a[o + i] * y[o + i]);
        }
        const bool ok = inbox && gy >= s_lo[j] && gy <= s_hi[j] && std::abs(ay - r[j]) <= tol * (aay + std::abs(r[j]) + 1);
        if (ok) {
            for (int64_t i = 0; i < p; ++i) x[o + i] = y[o + i];
        } else if (project_pair<T>(p, y + o, a + o, r[j], gs + o, s_lo[j], s_hi[j], lo + o, hi + o, x + o, bps, Sb)) {
            return false;
        }
    }
    return true;
}

// The joint-limit penalty of one request (penalty.LimitPenalty, problem.q / constraint): trajectory q (M x J)
// of the weights u, constraint values gc (M x J x 2) = (q - high, low - q).
template <typename T>
void limits_of(int64_t M, int64_t J, int64_t p, const T* u, const T* D, const T* base, const T* qs, const T* low,
               const T* high, T* q, T* gc) {
    for (int64_t t = 0; t < M; ++t)
        for (int64_t j = 0; j < J; ++j) {
            const T* Dt = D + (t * J + j) * p;
            T acc = u[j * p] * Dt[0];
            for (int64_t i = 1; i < p; ++i) acc = acc + u[j * p + i] * Dt[i];
            const T qv = (qs[j] + base[t * J + j]) + acc;
            q[t * J + j] = qv;
            gc[(t * J + j) * 2] = qv - high[j];
            gc[(t * J + j) * 2 + 1] = low[j] - qv;
        }
}

// Ht = H + the penalty's exact Hessian (w/M) Σ_{active (t, j, side)} D_tj D_tjᵀ (block diagonal per joint)
template <typename T>
void penalty_hessian(int64_t M, int64_t J, int64_t p, const T* H, const T* gc, T w, const T* nu, const T* D, T* Ht,
                     T* blk) {
    const int64_t n = J * p;
    for (int64_t k = 0; k < n * n; ++k) Ht[k] = H[k];
    const T wm = w / T(M);
    for (int64_t j = 0; j < J; ++j) {
        for (int64_t k = 0; k < p * p; ++k) blk[k] = T(0);
        for (int64_t t = 0; t < M; ++t) {
            const int64_t e = (t * J + j) * 2;
            const T act = T((nu[e] / w + gc[e]) > 0) + T((nu[e + 1] / w + gc[e + 1]) > 0);
            if (act == T(0)) continue;
            const T* Dt = D + (t * J + j) * p;
            for (int64_t a = 0; a < p; ++a)
                for (int64_t c = 0; c < p; ++c) blk[a * p + c] += act * (Dt[a] * Dt[c]);
        }
        for (int64_t a = 0; a < p; ++a)
            for (int64_t c = 0; c < p; ++c) Ht[(j * p + a) * n + j * p + c] += blk[a * p + c] * wm;
    }
}

std::tuple<torch::Tensor, int64_t, int64_t> qn_loop_b(torch::Tensor idx, std::vector<torch::Tensor> S,
                                                      torch::Tensor nu, torch::Tensor lo_u, torch::Tensor hi_u,
                                                      c10::optional<torch::Tensor> box_scale, torch::Tensor a_u,
                                                      torch::Tensor g_u, torch::Tensor r, torch::Tensor s_lo,
                                                      torch::Tensor s_hi, torch::Tensor D, torch::Tensor base,
                                                      torch::Tensor q_start, torch::Tensor low, torch::Tensor high,
                                                      double feas_tol, double target) {
    const int64_t A = idx.numel(), J = a_u.size(0), p = a_u.size(1), n = J * p, B = S[S_F].numel();
    const int64_t M = D.size(0);
    TORCH_CHECK(J <= 64, "qn_loop_b: at most 64 joints");
    check_state(S, B, J, p);
    auto dt = S[S_U].scalar_type();
    TORCH_CHECK(nu.is_contiguous() && nu.scalar_type() == dt && nu.numel() == B * M * J * 2,
                "qn_loop_b: the multipliers must be a contiguous (B, M, J, 2) tensor of the state's dtype");
    idx = idx.contiguous().to(torch::kLong);
    check_rows(idx, B, "qn_loop_b");
    auto cv = [&](torch::Tensor t, int64_t numel, const char* name) {
        t = t.contiguous().to(dt);
        TORCH_CHECK(t.numel() == numel, "qn_loop_b: ", name, " has ", t.numel(), " elements, expected ", numel);
        return t;
    };
    lo_u = cv(lo_u, n, "lo_u"); hi_u = cv(hi_u, n, "hi_u"); a_u = cv(a_u, n, "a_u"); g_u = cv(g_u, n, "g_u");
    r = cv(r, B * J, "r"); s_lo = cv(s_lo, B * J, "s_lo"); s_hi = cv(s_hi, B * J, "s_hi");
    D = cv(D, M * n, "D"); base = cv(base, M * J, "base"); q_start = cv(q_start, B * J, "q_start");
    low = cv(low, B * J, "low"); high = cv(high, B * J, "high");
    torch::Tensor bsc;
    if (box_scale.has_value()) bsc = cv(*box_scale, B, "box_scale");
    int64_t n_al = 0, n_py = 0, n_run = 0;
    AT_DISPATCH_FLOATING_TYPES(S[S_U].scalar_type(), "qn_loop_b", [&] {
        using T = scalar_t;
        const int64_t* ip = idx.data_ptr<int64_t>();
        const T *lop = lo_u.data_ptr<T>(), *hip = hi_u.data_ptr<T>(), *ap = a_u.data_ptr<T>(), *gsp = g_u.data_ptr<T>();
        const T *rp = r.data_ptr<T>(), *slp = s_lo.data_ptr<T>(), *shp = s_hi.data_ptr<T>();
        const T *Dp = D.data_ptr<T>(), *basep = base.data_ptr<T>(), *qsp = q_start.data_ptr<T>(),
                *lowp = low.data_ptr<T>(), *highp = high.data_ptr<T>();
        const T* scp = box_scale.has_value() ? bsc.data_ptr<T>() : nullptr;
        T *u = S[S_U].data_ptr<T>(), *f = S[S_F].data_ptr<T>(), *fo = S[S_FO].data_ptr<T>(), *g = S[S_G].data_ptr<T>(),
          *go = S[S_GO].data_ptr<T>(), *H = S[S_H].data_ptr<T>(), *d = S[S_D].data_ptr<T>(),
          *alpha = S[S_ALPHA].data_ptr<T>(), *radius = S[S_RADIUS].data_ptr<T>(), *dphi = S[S_DPHI].data_ptr<T>(),
          *curobj = S[S_CUROBJ].data_ptr<T>(), *utry = S[S_UTRY].data_ptr<T>(), *fmark = S[S_FMARK].data_ptr<T>(),
          *pw = S[S_PW].data_ptr<T>(), *plast = S[S_PLAST].data_ptr<T>(), *vals = S[S_VALS].data_ptr<T>(),
          *asu = S[S_ASU].data_ptr<T>(), *asc = S[S_ASC].data_ptr<T>(), *nup = nu.data_ptr<T>();
        bool *fresh = S[S_FRESH].data_ptr<bool>(), *conv = S[S_CONV].data_ptr<bool>(), *done = S[S_DONE].data_ptr<bool>(),
             *flags = S[S_FLAGS].data_ptr<bool>(), *afree = S[S_AFREE].data_ptr<bool>(),
             *alo = S[S_ALO].data_ptr<bool>(), *ahi = S[S_AHI].data_ptr<bool>(), *abs_ = S[S_ABS].data_ptr<bool>(),
             *nuany = S[S_PNUANY].data_ptr<bool>();
        int64_t *nacc = S[S_NACC].data_ptr<int64_t>(), *since_al = S[S_SINCE].data_ptr<int64_t>(),
                *slow = S[S_SLOW].data_ptr<int64_t>();
        const T ft = T(feas_tol), tg = T(target);
        Shape<T> sh{n, J, p, ap, gsp};
        at::parallel_for(0, A, 64, [&](int64_t beg, int64_t end) {
            Work<T> wk(n, J);
            std::vector<char> frb(n), bsb(J);
            std::vector<T> Ht(n * n), blk(p * p), dn(n), dnext(n), y(n), trial(n), lo(n), hi(n), bps(2 * p), Sb(2 * p),
                qb(M * J), gcb(M * J * 2), pgb(n), su2(J), sc2(J);
            std::vector<char> fr2(n), lo2(n), hi2(n), bs2(J);
            for (int64_t i = beg; i < end; ++i) {
                const int64_t b = ip[i];
                bool* fl_b = flags + b * NFLAGS;
                const T* va = vals + b * NVALS;
                const bool accept = fl_b[F_ACCEPT], fr = fl_b[F_FRESH], finite = fl_b[F_FINITE], inner = fl_b[F_INNER];
                const bool hr = fl_b[F_HR];
                const T al = va[V_AL], tot = va[V_TOTAL], fa = va[V_FA], dp = va[V_DP], vcur = va[V_VIOL], wa = va[V_WA];
                T* ub = u + b * n;
                T* gb = g + b * n;
                T* nub = nup + b * M * J * 2;
                // each request's state: inner converged -> multiplier update or finish
                const int64_t since = since_al[b] + 1;
                const T last = plast[b];
                const bool stalled_al = vcur <= ft && vcur > T(AL_STALL) * last;
                const bool infeas = vcur > tg && !stalled_al;
                const bool al_upd = (inner || since >= INNER_MAX) && infeas && wa < T(PENALTY_MAX);
                since_al[b] = al_upd ? 0 : since;
                const T wnew = (al_upd && vcur > T(0.25) * last) ? std::min(wa * T(PENALTY_GROWTH), T(PENALTY_MAX)) : wa;
                pw[b] = wnew;
                if (al_upd) plast[b] = vcur;
                bool finish = inner && !al_upd;
                conv[b] = finish && !infeas;
                const T rad = radius[b];
                if (hr || al_upd)
                    limits_of<T>(M, J, p, ub, Dp, basep, qsp + b * J, lowp + b * J, highp + b * J, qb.data(), gcb.data());
                // next trial: the new step after an accepted one, a backtracked one after a rejection
                T al_next = T(1);
                T* db = d + b * n;
                const bool gave_up = inner && infeas && wa >= T(PENALTY_MAX);
                if (finish || gave_up) {   // done whatever its next trial: none is computed (nothing reads it)
                    alpha[b] = al_next;
                    fresh[b] = false;
                    nacc[b] += (accept && !fr) ? 1 : 0;
                    curobj[b] = fo[b];
                    fl_b[F_INFEAS] = infeas; fl_b[F_FINISH] = finish; fl_b[F_GAVEUP] = gave_up; fl_b[F_ALUPD] = false;
                    fl_b[F_PY] = false;
                    done[b] = true;
                    continue;
                }
                if (!al_upd) {
                    if (accept) {   // the Newton step, with the penalty's exact Hessian where there is a penalty term
                        const T* Hb = H + b * n * n;
                        if (hr) {
                            penalty_hessian<T>(M, J, p, Hb, gcb.data(), wa, nub, Dp, Ht.data(), blk.data());
                            Hb = Ht.data();
                        }
                        newton_one(sh, Hb, gb, afree + b * n, abs_ + b * J, alo + b * n, ahi + b * n, asu + b * J,
                                   slp + b * J, shp + b * J, asc + b * J, 2, &rad, db, wk, frb.data(), bsb.data());
                    } else {
                        const T curv = tot - fa - dp;
                        T a_q = curv > 0 ? -dp * T(0.5) / curv : T(0.5);
                        if (!finite) a_q = T(0.1);
                        al_next = al * std::min(std::max(a_q, T(0.1)), T(0.5));
                    }
                } else {
                    // multiplier update: new multipliers, then the penalised objective, its gradient and the step
                    // at the current point in closed form (the objective part is unchanged)
                    bool any = false;
                    for (int64_t e = 0; e < M * J * 2; ++e) {
                        const T v = std::max(nub[e] + wa * gcb[e], T(0));
                        nub[e] = v;
                        any = any || v > 0;
                    }
                    nuany[b] = any;
                    const T* lw = lowp + b * J;
                    const T* hg = highp + b * J;
                    T val = 0;
                    for (int64_t k = 0; k < n; ++k) gb[k] = T(0);
                    for (int64_t t = 0; t < M; ++t)
                        for (int64_t j = 0; j < J; ++j) {
                            const int64_t e = (t * J + j) * 2;
                            const T s0 = nub[e] / wnew, s1 = nub[e + 1] / wnew;
                            const T upv = std::max(s0 + qb[t * J + j] - hg[j], T(0));
                            const T dnv = std::max(s1 + lw[j] - qb[t * J + j], T(0));
                            val += wnew / 2 * (upv * upv + dnv * dnv - (s0 * s0 + s1 * s1));
                            qb[t * J + j] = wnew * (upv - dnv) / T(M);   // (q is no longer needed)
                        }
                    for (int64_t j = 0; j < J; ++j)
                        for (int64_t c = 0; c < p; ++c) {
                            T t_ = 0;
                            for (int64_t t = 0; t < M; ++t) t_ += qb[t * J + j] * Dp[(t * J + j) * p + c];
                            gb[j * p + c] = go[b * n + j * p + c] + t_;
                        }
                    f[b] = fo[b] + val / T(M);
                    penalty_hessian<T>(M, J, p, H + b * n * n, gcb.data(), wnew, nub, Dp, Ht.data(), blk.data());
                    const T eps = va[V_EPS];
                    box_of(n, lop, hip, scp, b, lo.data(), hi.data());
                    bool* f2 = reinterpret_cast<bool*>(fr2.data());
                    bool* l2 = reinterpret_cast<bool*>(lo2.data());
                    bool* h2 = reinterpret_cast<bool*>(hi2.data());
                    bool* b2 = reinterpret_cast<bool*>(bs2.data());
                    active_rows<T>(J, p, ub, gb, lo.data(), hi.data(), false, ap, gsp, slp + b * J, shp + b * J, &eps,
                                   f2, b2, pgb.data(), l2, h2, su2.data(), sc2.data(), 0, 1);
                    newton_one(sh, Ht.data(), gb, f2, b2, l2, h2, su2.data(), slp + b * J, shp + b * J, sc2.data(), 2,
                               &rad, db, wk, frb.data(), bsb.data());
                    fmark[b] = std::numeric_limits<T>::infinity();   // the window test restarts with the new penalty
                    slow[b] = 0;
                }
                alpha[b] = al_next;
                fresh[b] = false;
                nacc[b] += (accept && !fr) ? 1 : 0;
                curobj[b] = fo[b];
                fl_b[F_INFEAS] = infeas; fl_b[F_FINISH] = finish; fl_b[F_GAVEUP] = gave_up; fl_b[F_ALUPD] = al_upd;
                fl_b[F_PY] = false;
                done[b] = false;
                const bool check = accept || al_upd;
                box_of(n, lop, hip, scp, b, lo.data(), hi.data());
                for (int64_t k = 0; k < n; ++k) y[k] = ub[k] + al_next * db[k];
                const T* rb = rp + b * J;
                if (!project_row<T>(J, p, y.data(), lo.data(), hi.data(), ap, gsp, rb, slp + b * J, shp + b * J,
                                    trial.data(), bps.data(), Sb.data())) {
                    fl_b[F_PY] = true;   // the slab solve of projection.py (Python)
                    continue;
                }
                T dph = 0;
                for (int64_t k = 0; k < n; ++k) dph += gb[k] * (trial[k] - ub[k]);
                const T* dout = db;
                if (check && dph >= 0) {   // _fallback_step: d up to the first bound or slab, else steepest descent
                    const T tiny = std::numeric_limits<T>::min();
                    const T inf = std::numeric_limits<T>::infinity();
                    T a_box = inf, a_sl = inf, gd = 0, gmax = 0;
                    for (int64_t k = 0; k < n; ++k) {
                        T ak = inf;
                        if (db[k] > tiny) ak = (hi[k] - ub[k]) / db[k];
                        else if (db[k] < -tiny) ak = (lo[k] - ub[k]) / db[k];
                        a_box = std::min(a_box, std::max(ak, T(0)));
                        gd += gb[k] * db[k];
                        gmax = amax_abs(gmax, gb[k]);
                    }
                    for (int64_t j = 0; j < J; ++j) {
                        T sd = 0, su = 0;
                        for (int64_t q = 0; q < p; ++q) {
                            sd += gsp[j * p + q] * db[j * p + q];
                            su += gsp[j * p + q] * ub[j * p + q];
                        }
                        T as = inf;
                        if (sd > tiny) as = (shp[b * J + j] - su) / sd;
                        else if (sd < -tiny) as = (slp[b * J + j] - su) / sd;
                        a_sl = std::min(a_sl, std::max(as, T(0)));
                    }
                    const T alpha_f = std::min(std::min(a_box, a_sl), T(1));
                    if (gd < 0 && alpha_f > 0) {
                        for (int64_t k = 0; k < n; ++k) dnext[k] = db[k] * alpha_f;
                    } else {
                        const T fct = rad / (gmax > 0 ? gmax : T(1));
                        for (int64_t k = 0; k < n; ++k) dnext[k] = -gb[k] * fct;
                    }
                    for (int64_t k = 0; k < n; ++k) y[k] = ub[k] + dnext[k];
                    if (!project_row<T>(J, p, y.data(), lo.data(), hi.data(), ap, gsp, rb, slp + b * J, shp + b * J,
                                        trial.data(), bps.data(), Sb.data())) {
                        fl_b[F_PY] = true;
                        continue;
                    }
                    dph = 0;
                    for (int64_t k = 0; k < n; ++k) dph += gb[k] * (trial[k] - ub[k]);
                    dout = dnext.data();
                }
                T mv = 0;
                for (int64_t k = 0; k < n; ++k) {
                    db[k] = dout[k];
                    utry[b * n + k] = trial[k];
                    mv = amax_abs(mv, trial[k] - ub[k]);
                }
                dphi[b] = dph;
                // a trial that does not move (direction ~ 0 after projection) ends the inner iteration
                const bool nomove = !al_upd && mv == 0;
                finish = finish || (nomove && !infeas);
                conv[b] = conv[b] || (nomove && !infeas);
                done[b] = finish || gave_up || (nomove && infeas && wa >= T(PENALTY_MAX));
            }
        });
        for (int64_t i = 0; i < A; ++i) {
            const int64_t b = ip[i];
            n_al += flags[b * NFLAGS + F_ALUPD];
            n_py += flags[b * NFLAGS + F_PY];
            n_run += !done[b];
        }
    });
    auto keep = torch::empty({n_run}, idx.options());
    {
        const int64_t* ip = idx.data_ptr<int64_t>();
        const bool* done = S[S_DONE].data_ptr<bool>();
        int64_t* kp = keep.data_ptr<int64_t>();
        int64_t m = 0;
        for (int64_t i = 0; i < A; ++i)
            if (!done[ip[i]]) kp[m++] = ip[i];
    }
    return std::make_tuple(keep, n_al, n_py);
}
// quasi_newton._evaluate's bookkeeping after the fused objective (layout (J, M, A)): the joint-limit
// violation (A,) of each trajectory (Problem.violation_T), and on the rows with a violated limit or a
// multiplier the penalised objective and its gradient (LimitPenalty.value_and_grad + Problem.grad_u of the
// objective's and the penalty's gradients in q); the other rows keep obj and gobj (their penalty is exactly 0).
std::vector<torch::Tensor> qn_eval_penalty(torch::Tensor qT, torch::Tensor gqT, torch::Tensor obj, torch::Tensor gobj,
                                           torch::Tensor idx, torch::Tensor w, torch::Tensor nu, torch::Tensor nu_any,
                                           torch::Tensor low, torch::Tensor high, torch::Tensor D) {
    TORCH_CHECK(qT.device().is_cpu() && qT.dim() == 3, "qn_eval_penalty: CPU trajectories (J, M, A) expected");
    const int64_t J = qT.size(0), M = qT.size(1), A = qT.size(2), p = D.size(2), n = J * p;
    const int64_t B = nu_any.numel();
    auto dt = qT.scalar_type();
    auto cv = [&](torch::Tensor t, int64_t numel, const char* name) {
        t = t.contiguous().to(dt);
        TORCH_CHECK(t.numel() == numel, "qn_eval_penalty: ", name, " has ", t.numel(), " elements, expected ", numel);
        return t;
    };
    qT = qT.contiguous(); gqT = cv(gqT, J * M * A, "gqT"); obj = cv(obj, A, "obj"); gobj = cv(gobj, A * n, "gobj");
    w = cv(w, A, "w"); nu = cv(nu, B * M * J * 2, "nu"); low = cv(low, B * J, "low"); high = cv(high, B * J, "high");
    D = cv(D, M * n, "D");
    idx = idx.contiguous().to(torch::kLong);
    nu_any = nu_any.contiguous().to(torch::kBool);
    TORCH_CHECK(idx.numel() == A, "qn_eval_penalty: idx (A,) expected");
    check_rows(idx, B, "qn_eval_penalty");
    auto total = obj.clone();
    auto gt = gobj.clone();
    auto viol = torch::empty({A}, obj.options());
    AT_DISPATCH_FLOATING_TYPES(dt, "qn_eval_penalty", [&] {
        using T = scalar_t;
        const T *q = qT.data_ptr<T>(), *gq = gqT.data_ptr<T>(), *op = obj.data_ptr<T>(), *wp = w.data_ptr<T>(),
                *nup = nu.data_ptr<T>(), *lop = low.data_ptr<T>(), *hip = high.data_ptr<T>(), *Dp = D.data_ptr<T>();
        const int64_t* ip = idx.data_ptr<int64_t>();
        const bool* nap = nu_any.data_ptr<bool>();
        T *tp = total.data_ptr<T>(), *gtp = gt.data_ptr<T>(), *vp = viol.data_ptr<T>();
        // the violation: the extremes over time first, then the bounds (as violation_T; max is exact)
        // (branch-free over the requests, so that it vectorises; a NaN anywhere in a trajectory makes its
        // violation NaN, as torch's amax / amin propagate it)
        std::vector<T> mx(A), mn(A), nn(A, T(0));
        for (int64_t i = 0; i < A; ++i) vp[i] = T(0);
        for (int64_t j = 0; j < J; ++j) {
            const T* qj = q + j * M * A;
            for (int64_t i = 0; i < A; ++i) { mx[i] = qj[i]; mn[i] = qj[i]; }
            for (int64_t t = 0; t < M; ++t) {
                const T* qt = qj + t * A;
                for (int64_t i = 0; i < A; ++i) {
                    const T v = qt[i];
                    mx[i] = v > mx[i] ? v : mx[i];
                    mn[i] = v < mn[i] ? v : mn[i];
                    nn[i] = v != v ? T(1) : nn[i];
                }
            }
            for (int64_t i = 0; i < A; ++i) {
                const int64_t b = ip[i];
                const T up = std::max(mx[i] - hip[b * J + j], T(0)), dn = std::max(lop[b * J + j] - mn[i], T(0));
                vp[i] = std::max(vp[i], std::max(up, dn));
            }
        }
        for (int64_t i = 0; i < A; ++i)
            if (nn[i] != T(0)) vp[i] = std::numeric_limits<T>::quiet_NaN();
        std::vector<T> gs(M * J);
        for (int64_t i = 0; i < A; ++i) {
            const int64_t b = ip[i];
            if (!(vp[i] > 0 || nap[b])) continue;
            const T wb = wp[i];
            const T* nub = nup + b * M * J * 2;
            T val = 0;
            for (int64_t t = 0; t < M; ++t)
                for (int64_t j = 0; j < J; ++j) {
                    const int64_t e = (t * J + j) * 2;
                    const T qv = q[(j * M + t) * A + i];
                    const T s0 = nub[e] / wb, s1 = nub[e + 1] / wb;
                    const T up = std::max(s0 + qv - hip[b * J + j], T(0));
                    const T dn = std::max(s1 + lop[b * J + j] - qv, T(0));
                    val += wb / 2 * (up * up + dn * dn - (s0 * s0 + s1 * s1));
                    gs[t * J + j] = gq[(j * M + t) * A + i] + wb * (up - dn) / T(M);
                }
            tp[i] = op[i] + val / T(M);
            for (int64_t j = 0; j < J; ++j)
                for (int64_t c = 0; c < p; ++c) {
                    T s = 0;
                    for (int64_t t = 0; t < M; ++t) s += gs[t * J + j] * Dp[(t * J + j) * p + c];
                    gtp[i * n + j * p + c] = s;
                }
        }
    });
    return {total, gt, viol};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
    m.def("qn_newton_step", &qn_newton_step, "projected-Newton KKT step per request (kkt.newton_step)",
          py::arg("H"), py::arg("g"), py::arg("free"), py::arg("bind_s"), py::arg("at_lo"), py::arg("at_hi"),
          py::arg("su"), py::arg("s_lo"), py::arg("s_hi"), py::arg("sc"), py::arg("a"), py::arg("gs"),
          py::arg("rounds"), py::arg("rad") = py::none());
    m.def("qn_active_set", &qn_active_set, "binding set and reduced gradient per request (kkt.active_set)");
    m.def("qn_project_pairs", &qn_project_pairs, "box-hyperplane projection per (request, joint) pair");
    m.def("qn_qp_box_rows_ineq", &qn_qp_box_rows_ineq, "interior-point QP per pair (limit_repair.qp_box_rows_ineq)");
    m.def("qn_loop_a", &qn_loop_a, "optimise_qn's per-iteration bookkeeping before the Newton step, per request");
    m.def("qn_loop_b", &qn_loop_b, "optimise_qn's Newton step, next trial and state tests, per request");
    m.def("qn_eval_penalty", &qn_eval_penalty, "violation and penalised objective / gradient after the fused objective");
    m.def("qn_bfgs_update", &qn_bfgs_update, "Powell-damped BFGS update per request (quasi_newton._bfgs_update)");
}
