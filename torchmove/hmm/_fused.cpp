// PyTorch binding of the fused Gaussian-HMM kernel (the math is in _fused_core.h).
// ATen + the pybind11 tensor casters only (torch/extension.h takes minutes to compile under load)
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/csrc/utils/pybind.h>

#include <cstdlib>
#include <mutex>
#include <new>

#include "_fused_core.h"

namespace tmtraj { void bind(pybind11::module& m); }   // _traj.cpp: the generation objective's trajectory passes

namespace {
using namespace tmhmm;

// The gradient output of a large batch (N T D values, 48 MB at N = 10,000, T = 100, D = 6 in float64) is
// above glibc's largest mmap threshold (32 MB), so every call would get fresh pages from the OS and fault
// them in one by one (on this machine that cost more than the whole backward recursion). The memory of the
// last freed gradient is therefore kept (one block, the most recently freed one, at least 4 MiB;
// release_cache() frees it) and reused by the next call of a size within a factor 2. Smaller outputs come from torch's allocator as before.
struct BlockCache {
    std::mutex mu;
    void* p = nullptr;
    size_t n = 0;
};
constexpr size_t CACHE_MIN = size_t(1) << 22;
BlockCache& block_cache() {
    static BlockCache* c = new BlockCache();   // never destroyed: tensors may be freed at exit
    return *c;
}

void* block_take(size_t bytes, size_t* got) {
    BlockCache& c = block_cache();
    {
        std::lock_guard<std::mutex> lk(c.mu);
        if (c.p && c.n >= bytes && c.n / 2 <= bytes) {
            void* p = c.p;
            *got = c.n;
            c.p = nullptr;
            c.n = 0;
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
    BlockCache& c = block_cache();
    {
        std::lock_guard<std::mutex> lk(c.mu);
        if (!c.p) { c.p = p; c.n = n; return; }
        // keep the most recently freed block: it matches the current batch size, whereas keeping the
        // largest would hold one huge block that later, smaller gradients never reuse
        std::swap(p, c.p); std::swap(n, c.n);
    }
    std::free(p);
}

int64_t release_cache() {
    BlockCache& c = block_cache();
    void* p;
    size_t n;
    {
        std::lock_guard<std::mutex> lk(c.mu);
        p = c.p; n = c.n; c.p = nullptr; c.n = 0;
    }
    std::free(p);
    return (int64_t)n;
}

// An uninitialised tensor like x (x's strides when x is dense and non-overlapping, else contiguous):
// from the block cache when it is large, else from torch's allocator.
at::Tensor grad_like(const at::Tensor& x) {
    const size_t bytes = (size_t)x.numel() * x.element_size();
    if (bytes < CACHE_MIN) return at::empty_like(x);
    std::vector<int64_t> strides = x.strides().vec();
    if (!x.is_non_overlapping_and_dense()) {
        int64_t s = 1;
        for (int64_t i = x.dim() - 1; i >= 0; --i) { strides[i] = s; s *= x.size(i); }
    }
    size_t got = 0;
    void* p = block_take(bytes, &got);
    return at::from_blob(p, x.sizes(), strides, [got](void* q) { block_give(q, got); }, x.options());
}

template <typename S>
Model<S> model_of(const at::Tensor& means, const at::Tensor& U, const at::Tensor& cst,
                  const at::Tensor& pi, const at::Tensor& A, double floor, double thresh) {
    auto mu_ = means.contiguous(); auto U_ = U.contiguous(); auto c_ = cst.contiguous();
    auto p_ = pi.contiguous(); auto A_ = A.contiguous();
    return make_model<S>((int)means.size(0), (int)means.size(1), mu_.data_ptr<S>(), U_.data_ptr<S>(),
                         c_.data_ptr<S>(), p_.data_ptr<S>(), A_.data_ptr<S>(), floor, thresh);
}

void check_inputs(const at::Tensor& x, const at::Tensor& lengths, const at::Tensor& means,
                  const at::Tensor& U) {
    TORCH_CHECK(x.device().is_cpu(), "x must be a CPU tensor");
    TORCH_CHECK(x.dim() == 3, "x must be (N, T, D)");
    TORCH_CHECK(lengths.scalar_type() == at::kLong && lengths.dim() == 1 &&
                lengths.size(0) == x.size(0), "lengths must be (N,) int64");
    TORCH_CHECK(means.dim() == 2 && means.size(1) == x.size(2), "means must be (K, D)");
    TORCH_CHECK(means.size(0) <= KMAX && means.size(1) <= DMAX, "K or D too large");
    TORCH_CHECK(U.dim() == 3, "U must be (K, D, D)");
}

template <typename S, int DC>
std::vector<at::Tensor> forward_impl(const at::Tensor& x, const at::Tensor& lengths_,
                                     const Model<S>& md) {
    constexpr int W = VT<S>::W;
    const int64_t N = x.size(0);
    const int T = (int)x.size(1), D = (int)x.size(2);
    auto lengths = lengths_.contiguous();
    const int64_t* len = lengths.data_ptr<int64_t>();
    const int64_t nb = (N + W - 1) / W;
    auto opt = x.options();
    at::Tensor ln = at::empty({N}, opt);
    at::Tensor flag = at::zeros({N}, opt.dtype(at::kByte));
    const S* xp = x.data_ptr<S>();
    const int64_t sN = x.stride(0), sT = x.stride(1), sD = x.stride(2);
    S* lnp = ln.data_ptr<S>();
    uint8_t* fp = flag.data_ptr<uint8_t>();
    at::parallel_for(0, nb, 8, [&](int64_t b0, int64_t b1) {
        FtzGuard ftz;
        std::vector<typename VT<S>::V> buf((size_t)T * D);
        for (int64_t b = b0; b < b1; ++b) {
            pack_block<S>(xp, sN, sT, sD, b * W, N, T, D, len, buf.data());
            forward_block<S, DC, 0>(md, buf.data(), T, len, b * W, N, lnp, fp, nullptr, nullptr);
        }
    });
    return {ln, flag};
}

template <typename S, int DC>
std::vector<at::Tensor> forward_grad_impl(const at::Tensor& x, const at::Tensor& lengths_,
                                          const Model<S>& md) {
    constexpr int W = VT<S>::W;
    const int64_t N = x.size(0);
    const int T = (int)x.size(1), D = (int)x.size(2), K = md.K;
    auto lengths = lengths_.contiguous();
    const int64_t* len = lengths.data_ptr<int64_t>();
    const int64_t nb = (N + W - 1) / W;
    at::Tensor ln = at::empty({N}, x.options());
    at::Tensor flag = at::zeros({N}, x.options().dtype(at::kByte));
    at::Tensor gx = grad_like(x);
    const S* xp = x.data_ptr<S>();
    const int64_t sN = x.stride(0), sT = x.stride(1), sD = x.stride(2);
    S* gp = gx.data_ptr<S>();
    const int64_t gN = gx.stride(0), gT = gx.stride(1), gD = gx.stride(2);
    S* lnp = ln.data_ptr<S>();
    uint8_t* fp = flag.data_ptr<uint8_t>();
    at::parallel_for(0, nb, 8, [&](int64_t b0, int64_t b1) {
        FtzGuard ftz;
        std::vector<typename VT<S>::V> buf((size_t)T * D), gbuf((size_t)T * D);
        std::vector<S> alpha((size_t)T * K * W), c((size_t)T * W);
        std::vector<typename VT<S>::V> zs((size_t)T * K * D), es((size_t)T * K);
        for (int64_t b = b0; b < b1; ++b) {
            const int64_t n0 = b * W;
            pack_block<S>(xp, sN, sT, sD, n0, N, T, D, len, buf.data());
            forward_block<S, DC, 0>(md, buf.data(), T, len, n0, N, lnp, fp, alpha.data(), c.data(),
                                    zs.data(), es.data());
            backward_block<S, DC, 0>(md, buf.data(), T, len, n0, N, nullptr, alpha.data(), c.data(),
                                     gbuf.data(), fp, zs.data(), es.data());
            unpack_block<S>(gbuf.data(), gp, gN, gT, gD, n0, N, T, D, len);
        }
    });
    return {ln, flag, gx};
}

template <typename S>
std::vector<at::Tensor> forward_grad_t(const at::Tensor& x, const at::Tensor& lengths,
                                       const at::Tensor& means, const at::Tensor& U,
                                       const at::Tensor& cst, const at::Tensor& pi,
                                       const at::Tensor& A, double floor, double thresh) {
    Model<S> md = model_of<S>(means, U, cst, pi, A, floor, thresh);
    if (md.D == 6) return forward_grad_impl<S, 6>(x, lengths, md);
    if (md.D == 3) return forward_grad_impl<S, 3>(x, lengths, md);
    return forward_grad_impl<S, 0>(x, lengths, md);
}

template <typename S>
std::vector<at::Tensor> forward_t(const at::Tensor& x, const at::Tensor& lengths,
                                  const at::Tensor& means, const at::Tensor& U, const at::Tensor& cst,
                                  const at::Tensor& pi, const at::Tensor& A, double floor,
                                  double thresh) {
    Model<S> md = model_of<S>(means, U, cst, pi, A, floor, thresh);
    if (md.D == 6) return forward_impl<S, 6>(x, lengths, md);
    if (md.D == 3) return forward_impl<S, 3>(x, lengths, md);
    return forward_impl<S, 0>(x, lengths, md);
}

}  // namespace

// x (N, T, D) any strides; lengths (N,) int64 in [1, T]; means (K, D); U (K, D, D) upper triangular
// precision factors; cst (K,) log-normalising constants; pi (K,) start probabilities; A (K, K)
// transition probabilities (all in x's dtype). Returns [log P (N,), flag (N,) uint8 (1 = recompute
// that sequence: a scale below thresh, or non-finite values)].
std::vector<at::Tensor> hmm_forward(const at::Tensor& x, const at::Tensor& lengths,
                                    const at::Tensor& means, const at::Tensor& U,
                                    const at::Tensor& cst, const at::Tensor& pi, const at::Tensor& A,
                                    double floor, double thresh) {
    check_inputs(x, lengths, means, U);
    if (x.scalar_type() == at::kDouble)
        return forward_t<double>(x, lengths, means, U, cst, pi, A, floor, thresh);
    TORCH_CHECK(x.scalar_type() == at::kFloat, "x must be float32 or float64");
    return forward_t<float>(x, lengths, means, U, cst, pi, A, floor, thresh);
}

// log P (N,), flag (N,) uint8 (1 = recompute that sequence: underflow or non-finite values or
// posteriors) and d log P_n / dx_n (same shape and strides as x), in one pass per block.
std::vector<at::Tensor> hmm_forward_grad(const at::Tensor& x, const at::Tensor& lengths,
                                         const at::Tensor& means, const at::Tensor& U,
                                         const at::Tensor& cst, const at::Tensor& pi,
                                         const at::Tensor& A, double floor, double thresh) {
    check_inputs(x, lengths, means, U);
    if (x.scalar_type() == at::kDouble)
        return forward_grad_t<double>(x, lengths, means, U, cst, pi, A, floor, thresh);
    TORCH_CHECK(x.scalar_type() == at::kFloat, "x must be float32 or float64");
    return forward_grad_t<float>(x, lengths, means, U, cst, pi, A, floor, thresh);
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
    m.def("hmm_forward", &hmm_forward, "fused Gaussian-HMM log normaliser");
    m.def("hmm_forward_grad", &hmm_forward_grad, "log normaliser and its gradient in one pass");
    m.def("release_cache", &release_cache, "free the kept gradient block; returns its size in bytes");
    tmtraj::bind(m);
}
