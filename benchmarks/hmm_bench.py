"""GaussianHMM benchmark: torchmove vs hmmlearn 0.3.3, pomegranate 1.x and dynamax (issue 2).

Workload: 10,000 sequences x T = 100 x D = 6, K = 7 left-right, full covariance.
  - log_prob float64 vs hmmlearn ``score`` (timed on a subset, scaled per sequence) and pomegranate
    DenseHMM ``log_probability`` (float64, subset);
  - log_prob float32 vs dynamax ``hmm_filter`` (jitted, vmapped, float32, compile excluded);
  - log_prob + backward to the observations (float32) vs ``jax.grad`` of the dynamax filter;
  - torchmove's default path (the fused C++ kernel, torchmove/hmm/_fused.cpp, where it builds) and its
    eager PyTorch path (``fused.eager_only()``) side by side in the same process, with the floor
    ratio and log_prob+grad / log_prob of each;
  - fit: 50 x 100 x 6, K = 7 full, 100 EM iterations from the same start vs hmmlearn.
Each thread setting runs in its own process (the peers read their thread settings from the
environment at import): torch.set_num_threads(n) and OMP/MKL/OPENBLAS_NUM_THREADS=n,
XLA_FLAGS intra-op threads = n. Times are medians of repeated runs: wall clock and process CPU
time (the latter is the fairer one on a shared, loaded machine). pomegranate's time moves a lot
from process to process, so torchmove's and pomegranate's log_prob are measured in ``--rounds``
alternating processes (torchmove, pomegranate, torchmove, ...) and the table shows the medians over
the rounds together with the range of the per-round ratios.

The floor: the FLOPs of the dense emission product and recursion (2 N T K D^2 + 2 N T K^2) at the
measured peak of a 1024^3 matmul, or the bytes of the observations at the measured copy bandwidth,
whichever is larger. The breakdown line compares it with the minimum an exact method must do
(triangular factors: N T K D (D + 1) flops plus the squares, banded left-right recursion, one exp per
state and frame) and with the measured rate of the mandatory emission product, a (K D + 1, D + 1)
by (D + 1, n) matmul, in this torch's BLAS.

    python benchmarks/hmm_bench.py            # full run, threads 1 and 2 (~3 min on a quiet machine)
    python benchmarks/hmm_bench.py --quick    # small smoke run
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

K, D, T = 7, 6, 100


def _median(xs):
    xs = sorted(xs)
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def _time(fn, repeat, warmup=1):
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return _median(wall), _median(cpu)


def _model(torch, GaussianHMM, dtype):
    """K = 7 left-right model, movement-like durations (~T/K frames per state)."""
    import numpy as np
    rng = np.random.default_rng(0)
    m = GaussianHMM(K, D, topology="left-right", covariance_type="full", dtype=dtype)
    A = np.zeros((K, K))
    for k in range(K):
        stay = 1 - K / T * rng.uniform(0.8, 1.2)
        A[k, k] = stay if k < K - 1 else 1.0
        if k < K - 1:
            A[k, k + 1] = 1 - stay
    m.transmat_ = A
    m.startprob_ = np.eye(K)[0]
    m.means_ = np.cumsum(rng.normal(size=(K, D)), 0)
    B = rng.normal(size=(K, D, D)) * 0.3
    m.covars_ = B @ B.transpose(0, 2, 1) + 0.2 * np.eye(D)
    return m


def _emission_gemm_rate(torch, dtype, n=1524):
    """GFLOP/s of the emission product's shape ((K D + 1) x (D + 1) by (D + 1) x n) in this BLAS."""
    W = torch.randn(K * D + 1, D + 1, dtype=dtype)
    X = torch.randn(D + 1, n, dtype=dtype)
    Y = torch.empty(K * D + 1, n, dtype=dtype)
    w, _ = _time(lambda: [torch.mm(W, X, out=Y) for _ in range(50)], 5)
    return 50 * 2 * (K * D + 1) * (D + 1) * n / w


def child(threads: int, quick: bool, part: str) -> dict:
    """Measure one library (``part``) in this process: every library runs in a fresh process so
    that none can disturb another's state (thread pools, allocator, FP flags)."""
    import numpy as np
    import torch
    torch.set_num_threads(threads)
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
    from torchmove.hmm import GaussianHMM

    N = 1000 if quick else 10_000
    n_hl = 100 if quick else 500
    n_pg = 500 if quick else 2000
    rep = 3 if quick else 7
    nf = 20 if quick else 50
    n_iter = 20 if quick else 100
    res = {"threads": threads, "N": N, "T": T, "D": D, "K": K, "rows": {}, "notes": [],
           "n_iter": n_iter, "n_fit": nf}
    rows = res["rows"]

    m64 = _model(torch, GaussianHMM, torch.float64)
    m32 = _model(torch, GaussianHMM, torch.float32)
    x64, _ = m64.sample(N, T, generator=torch.Generator().manual_seed(1))
    x32 = x64.float()
    xf, _ = m64.sample(nf, T, generator=torch.Generator().manual_seed(2))
    start = GaussianHMM(K, D).fit(xf, n_iter=1)       # init="auto" + 1 EM step: the common start

    if part == "torchmove-lp":
        with torch.no_grad():
            rows["log_prob f64"] = {"torchmove": _time(lambda: m64.log_prob(x64), rep)}
        return res

    if part == "torchmove":
        def peak(dtype):
            a = torch.randn(1024, 1024, dtype=dtype)
            w, c = _time(lambda: a @ a, 5)
            flops = 2 * 1024 ** 3 / w
            big = torch.randn(16 * 2 ** 20 // (8 if dtype == torch.float64 else 4), dtype=dtype)
            out = torch.empty_like(big)
            wb, _ = _time(lambda: out.copy_(big), 5)
            bw = 2 * big.numel() * big.element_size() / wb
            return flops, bw
        fl = 2 * N * T * K * D * D + 2 * N * T * K * K       # emission matmul + recursion
        for name, dt in (("float64", torch.float64), ("float32", torch.float32)):
            pf, bw = peak(dt)
            nbytes = N * T * D * (8 if dt == torch.float64 else 4)
            res[f"floor_{name}"] = max(fl / pf, nbytes / bw)
            res[f"floor_{name}_detail"] = dict(gflop=fl / 1e9, mbytes=nbytes / 1e6,
                                               peak_gflops=pf / 1e9, bw_gbs=bw / 1e9,
                                               gemm_gflops=_emission_gemm_rate(torch, dt) / 1e9)
        # the default path (the fused C++ kernel where it is built) and the eager PyTorch path, timed
        # alternately in this process
        from torchmove.hmm import _ext, fused
        res["kernel"] = "loaded" if _ext.get() is not None else _ext.status()
        for p in list(m32.parameters()) + list(m64.parameters()):
            p.requires_grad_(False)
        xg = x32.clone().requires_grad_(True)
        xg64 = x64.clone().requires_grad_(True)

        def grad32():
            xg.grad = None
            m32.log_prob(xg).sum().backward()

        def grad64():
            xg64.grad = None
            m64.log_prob(xg64).sum().backward()

        def lp64():
            with torch.no_grad():
                m64.log_prob(x64)

        def lp32():
            with torch.no_grad():
                m32.log_prob(x32)

        def eager(fn):
            def run():
                with fused.eager_only():
                    fn()
            return run
        for name, fn in (("log_prob f64", lp64), ("log_prob f32", lp32),
                         ("log_prob+grad f32", grad32), ("log_prob+grad f64", grad64)):
            rows[name] = {"torchmove": _time(fn, rep)}
            rows[name + " eager"] = {"torchmove": _time(eager(fn), rep)}
        assert torch.isfinite(xg.grad).all() and torch.isfinite(xg64.grad).all()
        with torch.no_grad():
            a = m64.log_prob(x64)
            with fused.eager_only():
                b = m64.log_prob(x64)
        res["notes"].append(f"kernel vs eager log_prob f64 max rel diff: "
                            f"{float(((a - b).abs() / b.abs()).max()):.1e}")
        sd = start.state_dict()

        def ours():
            mm = GaussianHMM(K, D)
            mm.load_state_dict(sd)
            mm.fit(xf, n_iter=n_iter, tol=-float("inf"), init=None)
            return mm
        rows["fit"] = {"torchmove": _time(ours, 1 if quick else 3, warmup=0 if quick else 1)}
        res["fit_ll"] = ours().monitor_.history[-1]

    elif part == "hmmlearn":
        from test_hmm_common import hmmlearn_fit_model
        h = m64.to_hmmlearn()
        Xs = x64[:n_hl].reshape(-1, D).numpy()
        lens = [T] * n_hl
        w, c = _time(lambda: h.score(Xs, lens), max(3, rep // 2))
        rows["log_prob f64"] = {"hmmlearn": (w * N / n_hl, c * N / n_hl)}

        def theirs():
            hh = hmmlearn_fit_model(start, n_iter)
            hh.fit(xf.reshape(-1, D).numpy(), [T] * nf)
            return hh
        rows["fit"] = {"hmmlearn": _time(theirs, 1 if quick else 3, warmup=0)}
        res["fit_ll"] = theirs().monitor_.history[-1]
        ref = np.array([h.score(x64[i].numpy()) for i in range(5)])
        lp = m64.log_prob(x64[:5]).detach().numpy()
        res["notes"].append(f"hmmlearn vs torchmove log_prob max rel diff (5 seqs): "
                            f"{np.max(np.abs(lp / ref - 1)):.2e}")

    elif part == "pomegranate":
        from pomegranate.distributions import Normal
        from pomegranate.hmm import DenseHMM
        dists = [Normal(means=m64.means_[k].clone(), covs=m64.covars_[k].clone(),
                        covariance_type="full") for k in range(K)]
        pg = DenseHMM(dists, edges=m64.transmat_.clone(), starts=m64.startprob_.clone(),
                      ends=torch.ones(K, dtype=torch.float64)).double()
        Xp = x64[:n_pg].clone()
        with torch.no_grad():
            w, c = _time(lambda: pg.log_probability(Xp), max(3, rep // 2))
            lpp = pg.log_probability(Xp[:5])
        rows["log_prob f64"] = {"pomegranate": (w * N / n_pg, c * N / n_pg)}
        lp = m64.log_prob(x64[:5]).detach()
        res["notes"].append(f"pomegranate vs torchmove log_prob max rel diff (5 seqs): "
                            f"{float((lpp / lp - 1).abs().max()):.2e}")

    elif part == "dynamax":
        import jax
        from jax.scipy.stats import multivariate_normal as mvn
        import jax.numpy as jnp
        from dynamax.hidden_markov_model.inference import hmm_filter
        pi = jnp.asarray(m32.startprob_.numpy())
        A = jnp.asarray(m32.transmat_.numpy())
        mu = jnp.asarray(m32.means_.numpy())
        cov = jnp.asarray(m32.covars_.numpy())
        X = jnp.asarray(x32.numpy())

        def seq_ll(x):
            ll = jax.vmap(lambda mk, ck: mvn.logpdf(x, mk, ck), out_axes=1)(mu, cov)  # (T, K)
            return hmm_filter(pi, A, ll).marginal_loglik

        f = jax.jit(jax.vmap(seq_ll))
        g = jax.jit(jax.grad(lambda X: jax.vmap(seq_ll)(X).sum()))
        ll_d = f(X).block_until_ready()          # compile (excluded)
        gd = g(X).block_until_ready()
        rows["log_prob f32"] = {"dynamax": _time(lambda: f(X).block_until_ready(), rep)}
        rows["log_prob+grad f32"] = {"dynamax": _time(lambda: g(X).block_until_ready(), rep)}
        lp = m64.log_prob(x64).detach().numpy()
        for p in m32.parameters():
            p.requires_grad_(False)
        xg = x32.clone().requires_grad_(True)
        m32.log_prob(xg).sum().backward()
        res["notes"].append(
            f"dynamax f32 vs torchmove f64 log_prob max rel diff: "
            f"{np.max(np.abs(np.asarray(ll_d) / lp - 1)):.2e}; dynamax grad finite: "
            f"{bool(np.isfinite(np.asarray(gd)).all())}; max|grad diff|/max|grad| vs torchmove "
            f"f32: {float(np.abs(np.asarray(gd) - xg.grad.numpy()).max() / np.abs(xg.grad.numpy()).max()):.2e}")
    return res


PARTS = ("torchmove", "hmmlearn", "pomegranate", "dynamax")


TARGETS = {("log_prob f64", "hmmlearn"): 25, ("log_prob f64", "pomegranate"): 4,
           ("log_prob f32", "dynamax"): 2.5, ("log_prob+grad f32", "dynamax"): 3,
           ("fit", "hmmlearn"): 3}


def report(results, cmd):
    print(f"command: {cmd}")
    for r in results:
        th = r["threads"]
        print(f"\n== threads = {th} (torch.set_num_threads({th}); OMP/MKL/OPENBLAS_NUM_THREADS={th}; "
              f"XLA intra-op threads {th}) ==  workload N={r['N']} x T={r['T']} x D={r['D']}, "
              f"K={r['K']} left-right full")
        hdr = (f"{'workload':<20} {'peer':<12} {'torchmove ms':>13} {'peer ms':>10} {'ratio':>7}"
               f" {'cpu ms (tm/peer)':>20} {'cpu ratio':>9} {'target':>7}")
        print(hdr)
        print("-" * len(hdr))
        for wl, d in r["rows"].items():
            tw, tc = d["torchmove"]
            peers = [p for p in d if p != "torchmove"] or [None]
            for p in peers:
                if p is None:
                    print(f"{wl:<20} {'-':<12} {tw * 1e3:>13.1f}")
                    continue
                pw, pc = d[p]
                tgt = TARGETS.get((wl, p))
                print(f"{wl:<20} {p:<12} {tw * 1e3:>13.1f} {pw * 1e3:>10.1f} {pw / tw:>6.1f}x"
                      f" {tc * 1e3:>9.1f}/{pc * 1e3:<10.1f} {pc / tc:>8.1f}x"
                      f" {('>=' + str(tgt) + 'x') if tgt else '':>7}")
        print(f"fused C++ kernel: {r.get('kernel', 'not measured')} (rows without 'eager': the default "
              f"path; 'eager': fused.eager_only(), same process)")
        for name in ("float64", "float32"):
            fl = r[f"floor_{name}"]
            det = r[f"floor_{name}_detail"]
            key = "log_prob f64" if name == "float64" else "log_prob f32"
            tw = r["rows"][key]["torchmove"][0]
            ew = r["rows"].get(key + " eager", {}).get("torchmove", (float("nan"),))[0]
            tc = r["rows"][key]["torchmove"][1]
            ec = r["rows"].get(key + " eager", {}).get("torchmove", (0, float("nan")))[1]
            print(f"floor {name}: {fl * 1e3:.2f} ms ({det['gflop']:.2f} GFLOP at "
                  f"{det['peak_gflops']:.1f} GFLOP/s, {det['mbytes']:.0f} MB at {det['bw_gbs']:.1f} GB/s)"
                  f"; torchmove log_prob {name} = {tw / fl:.1f}x the floor (eager path {ew / fl:.1f}x; "
                  f"target <= 6x); kernel / eager {tw / ew:.2f} wall, {tc / ec:.2f} cpu")
        rd = r.get("rounds", {}).get("log_prob f64", {})
        if len(rd.get("pomegranate", [])) > 1 and len(rd.get("torchmove", [])) > 1:
            pairs = list(zip(rd["torchmove"], rd["pomegranate"]))
            print(f"pomegranate / torchmove log_prob f64 per round ({len(pairs)} alternating process "
                  f"pairs): wall " + ", ".join(f"{p[0] / t[0]:.1f}x" for t, p in pairs)
                  + "; cpu " + ", ".join(f"{p[1] / t[1]:.1f}x" for t, p in pairs)
                  + f"; torchmove ms {', '.join(f'{t[0] * 1e3:.1f}' for t, _ in pairs)}, "
                  f"pomegranate ms {', '.join(f'{p[0] * 1e3:.1f}' for _, p in pairs)}")
        for name in ("f32", "f64"):
            for sfx in ("", " eager"):
                g = r["rows"].get(f"log_prob+grad {name}{sfx}", {}).get("torchmove")
                lp = r["rows"].get(f"log_prob {name}{sfx}", {}).get("torchmove")
                if g and lp:
                    print(f"log_prob+grad / log_prob {name}{sfx or ' (default path)'}: "
                          f"{g[0] / lp[0]:.2f}x wall, {g[1] / lp[1]:.2f}x cpu (target <= 2.5x)")
        N_, T_, K_, D_ = r["N"], r["T"], r["K"], r["D"]
        dense = 2 * N_ * T_ * K_ * D_ * D_ + 2 * N_ * T_ * K_ * K_
        minimal = N_ * T_ * K_ * (D_ * (D_ + 1) + 2 * D_) + N_ * T_ * (4 * K_ + 2 * K_)
        for name in ("float64", "float32"):
            det = r[f"floor_{name}_detail"]
            if "gemm_gflops" not in det:
                continue
            em = 2 * N_ * T_ * (K_ * D_ + 1) * (D_ + 1)
            print(f"floor breakdown {name}: counted {dense / 1e9:.3f} GFLOP (dense factors, dense "
                  f"transitions); an exact method's minimum {minimal / 1e9:.3f} GFLOP (triangular factors, "
                  f"banded left-right recursion) + {N_ * T_ * K_ / 1e6:.0f} M exp; the emission "
                  f"product's shape runs at {det['gemm_gflops']:.1f} GFLOP/s here (peak "
                  f"{det['peak_gflops']:.1f}): {em / 1e9:.3f} GFLOP of it alone take "
                  f"{em / det['gemm_gflops'] / 1e6:.1f} ms = "
                  f"{em / det['gemm_gflops'] / 1e9 / r[f'floor_{name}']:.1f}x the floor")
        fl_ = {k: v for k, v in r.get("fit_ll", {}).items() if v is not None}
        if len(fl_) == 2:
            a_, b_ = fl_["torchmove"], fl_["hmmlearn"]
            print(f"fit ({r['n_fit']} x {r['T']} x {r['D']}, K={r['K']}, {r['n_iter']} EM iterations from "
                  f"the same start): final log-likelihood torchmove {a_:.6f}, hmmlearn {b_:.6f} "
                  f"(rel diff {abs(a_ / b_ - 1):.1e})")
        for n in dict.fromkeys(r["notes"]):
            print("note:", n)
        print(f"per sequence: torchmove log_prob f64 "
              f"{r['rows']['log_prob f64']['torchmove'][0] / r['N'] * 1e6:.1f} us, f32 "
              f"{r['rows']['log_prob f32']['torchmove'][0] / r['N'] * 1e6:.1f} us")


def _run_parts(th, parts, quick):
    """Run each part in a fresh process with the thread settings of ``th``; returns the merged
    results with every (wall, cpu) kept per round: rows[workload][library] = [(wall, cpu), ...]."""
    env = dict(os.environ)
    for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[v] = str(th)
    env["XLA_FLAGS"] = (f"--xla_cpu_multi_thread_eigen={'true' if th > 1 else 'false'} "
                        f"intra_op_parallelism_threads={th}")
    env["JAX_PLATFORMS"] = "cpu"
    merged = None
    for part in parts:
        out = subprocess.run([sys.executable, os.path.abspath(__file__), "--_child", str(th),
                              "--_part", part] + (["--quick"] if quick else []), env=env,
                             capture_output=True, text=True)
        line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
        if out.returncode != 0 or not line:
            print(f"[{part}, threads={th}] failed:\n", out.stdout[-2000:], out.stderr[-2000:],
                  file=sys.stderr)
            continue
        r = json.loads(line[0][7:])
        lib = part.split("-")[0]
        rows = {wl: {k: [v] for k, v in d.items()} for wl, d in r.pop("rows").items()}
        if merged is None:
            merged = dict(r, rows={}, notes=[], fit_ll={})
        elif "floor_float64" in r:
            merged.update({k: v for k, v in r.items() if k.startswith("floor_")})
        for wl, d in rows.items():
            for k, v in d.items():
                merged["rows"].setdefault(wl, {}).setdefault(k, []).extend(v)
        merged["notes"] += r.get("notes", [])
        if r.get("fit_ll") is not None:
            merged["fit_ll"][lib] = r["fit_ll"]
    if merged is None:
        return None
    merged["rounds"] = {wl: {k: list(v) for k, v in d.items()} for wl, d in merged["rows"].items()}
    merged["rows"] = {wl: {k: (_median([w for w, _ in v]), _median([c for _, c in v]))
                           for k, v in d.items()} for wl, d in merged["rows"].items()}
    return merged


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small smoke run")
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts (default 1,2)")
    ap.add_argument("--rounds", type=int, default=3,
                    help="alternating torchmove / pomegranate log_prob processes (default 3)")
    ap.add_argument("--json", default=None, help="also write the raw results here")
    ap.add_argument("--_child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_part", default="torchmove", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._child is not None:
        print("RESULT " + json.dumps(child(a._child, a.quick, a._part)))
        return
    if a.rounds < 1:
        ap.error("--rounds must be >= 1")
    cmd = " ".join([os.path.basename(sys.executable)] + sys.argv)
    parts = ["torchmove", "pomegranate"]
    for _ in range(a.rounds - 1):
        parts += ["torchmove-lp", "pomegranate"]
    parts += ["hmmlearn", "dynamax"]
    results = [r for r in (_run_parts(int(t), parts, a.quick) for t in a.threads.split(","))
               if r is not None]
    report(results, cmd)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
