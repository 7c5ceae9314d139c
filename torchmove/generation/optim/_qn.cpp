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
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

namespace {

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
    std::vector<int64_t> fi;
    Work(int64_t n, int64_t J) : pg(n), v(n), w(n), M(n * n), Y((1 + 2 * J) * n), S(4 * J * J), b(2 * J), fi(n) {}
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
            int64_t m = 0;
            for (int64_t s = 0; s < 2; ++s) {
                for (int64_t j = 0; j < J; ++j) {
                    if (!(s == 0 ? vused[j] : wused[j])) continue;
                    const T* src = (s == 0 ? v : w);
                    T* col = Y + (1 + m) * nf;
                    for (int64_t r = 0; r < nf; ++r) {
                        const int64_t i = fi[r];
                        col[r] = (i / p == j) ? src[i] : T(0);
                    }
                    forward(M, col, nf);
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
                        for (int64_t k = 0; k < nf; ++k) t += cr[k] * cc[k];
                        S[r * m + c] = t;
                    }
                    T t = 0;
                    for (int64_t k = 0; k < nf; ++k) t += cr[k] * Y[k];
                    b[r] = t;
                }
                ok = cholesky(S, m);
                if (ok) {
                    forward(S, b, m);
                    backward(S, b, m);   // b = S^-1 Y_C^T y; mu = -b
                    for (int64_t r = 0; r < m; ++r) {
                        const T* cr = Y + (1 + r) * nf;
                        const T mu = -b[r];
                        for (int64_t k = 0; k < nf; ++k) z[k] += cr[k] * mu;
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

template <typename T>
void newton_rows(const Shape<T>& sh, const T* H, const T* g, const bool* free0, const bool* bind0,
                 const bool* at_lo, const bool* at_hi, const T* su, const T* s_lo, const T* s_hi, const T* sc,
                 int64_t rounds, const T* rad, T* d, int64_t begin, int64_t end) {
    const int64_t n = sh.n, J = sh.J, p = sh.p;
    Work<T> wk(n, J);
    std::vector<char> fr(n), bs(J);
    for (int64_t r = begin; r < end; ++r) {
        const T* Hr = H + r * n * n;
        const T* gr = g + r * n;
        T* dr = d + r * n;
        for (int64_t i = 0; i < n; ++i) fr[i] = free0[r * n + i];
        for (int64_t j = 0; j < J; ++j) bs[j] = bind0[r * J + j];
        kkt_one(sh, Hr, gr, reinterpret_cast<const bool*>(fr.data()), reinterpret_cast<const bool*>(bs.data()),
                dr, wk);
        for (int64_t it = 0; it < rounds; ++it) {
            bool any = false;
            for (int64_t i = 0; i < n; ++i) {
                const bool out = fr[i] && ((at_lo[r * n + i] && dr[i] < 0) || (at_hi[r * n + i] && dr[i] > 0));
                if (out) { fr[i] = 0; any = true; }
            }
            for (int64_t j = 0; j < J; ++j) {
                T ds = 0;
                for (int64_t i = 0; i < p; ++i) ds += sh.gs[j * p + i] * dr[j * p + i];
                const int64_t q = r * J + j;
                const bool s_out = !bs[j] && (((su[q] >= s_hi[q] - sc[q]) && ds > 0) ||
                                              ((su[q] <= s_lo[q] + sc[q]) && ds < 0));
                if (s_out) { bs[j] = 1; any = true; }
            }
            if (!any) break;
            kkt_one(sh, Hr, gr, reinterpret_cast<const bool*>(fr.data()), reinterpret_cast<const bool*>(bs.data()),
                    dr, wk);
        }
        if (rad != nullptr) {   // kkt.cap: shortened to the radius in the max norm
            T dmax = 0;
            for (int64_t i = 0; i < n; ++i) dmax = std::max(dmax, std::abs(dr[i]));
            if (dmax > rad[r]) {
                const T f = rad[r] / dmax;
                for (int64_t i = 0; i < n; ++i) dr[i] = dr[i] * f;
            }
        }
    }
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

template <typename T>
void bfgs_rows(T* H, const T* s, const T* y, const bool* upd0, const bool* rescale, int64_t n, int64_t begin,
               int64_t end) {
    std::vector<T> Hs(n), rv(n);
    for (int64_t row = begin; row < end; ++row) {
        T* Hr = H + row * n * n;
        const T* sr = s + row * n;
        const T* yr = y + row * n;
        T sy = 0, yy = 0, ss = 0;
        for (int64_t i = 0; i < n; ++i) {
            sy += sr[i] * yr[i];
            yy += yr[i] * yr[i];
            ss += sr[i] * sr[i];
        }
        if (rescale[row] && sy > 0 && yy > 0) {   // initial matrix re-scaled to y'y / s'y
            const T scl = yy / sy;
            for (int64_t i = 0; i < n * n; ++i) Hr[i] = T(0);
            for (int64_t i = 0; i < n; ++i) Hr[i * n + i] = scl;
        }
        if (!upd0[row]) continue;
        T sHs = 0;
        for (int64_t i = 0; i < n; ++i) {
            T t = 0;
            for (int64_t k = 0; k < n; ++k) t += Hr[i * n + k] * sr[k];
            Hs[i] = t;
            sHs += sr[i] * t;
        }
        if (!(ss > 0 && sHs > 0)) continue;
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
        if (!(sr_ > 0)) continue;
        for (int64_t i = 0; i < n; ++i)
            for (int64_t k = 0; k < n; ++k)
                Hr[i * n + k] = Hr[i * n + k] - Hs[i] * Hs[k] / sHs + rv[i] * rv[k] / sr_;
    }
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
        const scalar_t tol0 = scalar_t(64) * std::numeric_limits<scalar_t>::epsilon();
        at::parallel_for(0, R, 256, [&](int64_t b, int64_t e) {
            std::vector<scalar_t> bps(2 * p), S(2 * p);
            for (int64_t q = b; q < e; ++q) {
                const int64_t o = q * p;
                const bool empty = box_hyperplane<scalar_t>(p, yp + o, ap + o, rp[q], lp + o, hp + o, xp + o,
                                                            bps.data(), S.data());
                scalar_t gx = 0, sg = 0;
                bool nan = false;
                for (int64_t i = 0; i < p; ++i) {
                    nan = nan || std::isnan(yp[o + i]);
                    gx += gp[o + i] * xp[o + i];
                    sg += std::abs(gp[o + i]) * std::max(std::abs(lp[o + i]), std::abs(hp[o + i]));
                }
                scalar_t sb = std::max(std::abs(slp[q]), std::abs(shp[q]));
                if (!std::isfinite(sb)) sb = scalar_t(0);
                const scalar_t tol = tol0 * (sg + sb + scalar_t(1));
                // the slab violated, the set empty (best effort) or NaN input (its error) -> projection.py
                np[q] = nan || empty || gx > shp[q] + tol || gx < slp[q] - tol;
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

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
    m.def("qn_newton_step", &qn_newton_step, "projected-Newton KKT step per request (kkt.newton_step)",
          py::arg("H"), py::arg("g"), py::arg("free"), py::arg("bind_s"), py::arg("at_lo"), py::arg("at_hi"),
          py::arg("su"), py::arg("s_lo"), py::arg("s_hi"), py::arg("sc"), py::arg("a"), py::arg("gs"),
          py::arg("rounds"), py::arg("rad") = py::none());
    m.def("qn_active_set", &qn_active_set, "binding set and reduced gradient per request (kkt.active_set)");
    m.def("qn_project_pairs", &qn_project_pairs, "box-hyperplane projection per (request, joint) pair");
    m.def("qn_qp_box_rows_ineq", &qn_qp_box_rows_ineq, "interior-point QP per pair (limit_repair.qp_box_rows_ineq)");
    m.def("qn_bfgs_update", &qn_bfgs_update, "Powell-damped BFGS update per request (quasi_newton._bfgs_update)");
}
