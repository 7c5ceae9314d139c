"""Distributed generation throughput: 1 process vs W gloo processes (Trainer.predict + ShardWriter).

    OMP_NUM_THREADS=1 python benchmarks/lightning_scaling.py --n 2000 --processes 2      # ~4 min quiet, 2 cores

Runs ``train/generate.py --config train/configs/generate_hand_raise.yaml`` once with ``--trainer.devices=1``
and once with ``--trainer.devices=W --trainer.strategy=ddp`` (CPU: gloo) on the same ``--n`` sampled
requests, one thread per process, each into its own fresh output folder; reads ``predict_seconds`` from
each ``index.json`` (the predict loop, not the process start-up) and the wall time of each run, checks
that every result array is bitwise equal request for request, and prints requests/s and the ratio as JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))   # this checkout's torchmove


def _run(n, devices, out, extra):
    cmd = [sys.executable, str(ROOT / "train" / "generate.py"), "--config",
           str(ROOT / "train" / "configs" / "generate_hand_raise.yaml"), f"--data.n={n}",
           f"--trainer.devices={devices}", f"--trainer.callbacks.output_dir={out}", *extra]
    if devices > 1:
        cmd.append("--trainer.strategy=ddp")
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    t = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=str(ROOT), env=env, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t
    index = json.loads((Path(out) / "index.json").read_text())
    return index, wall


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=2000)
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--extra", nargs="*", default=[], help="more overrides, e.g. --model.steps=10")
    args = p.parse_args(argv)
    from torchmove.lightning import read_results

    with tempfile.TemporaryDirectory() as tmp:
        runs = {}
        for w in (1, args.processes):
            out = os.path.join(tmp, f"w{w}")
            index, wall = _run(args.n, w, out, args.extra)
            runs[w] = {"predict_seconds": index["last_run"]["predict_seconds"],
                       "wall_seconds": wall, "results": read_results(out)}
        a, b = runs[1]["results"], runs[args.processes]["results"]
        identical = all(np.array_equal(np.asarray(a[k]), np.asarray(b[k])) for k in a)
    out = {"n": args.n, "identical": identical}
    for w, r in runs.items():
        out[f"{w}_process"] = {"predict_seconds": r["predict_seconds"], "wall_seconds": r["wall_seconds"],
                               "requests_per_s": args.n / r["predict_seconds"]}
    out["throughput_ratio"] = runs[1]["predict_seconds"] / runs[args.processes]["predict_seconds"]
    out["wall_ratio"] = runs[1]["wall_seconds"] / runs[args.processes]["wall_seconds"]
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
