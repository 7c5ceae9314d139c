"""Untrusted primitive files (issue 12 item 3): metadata checked against the tensors before anything is
allocated, internally inconsistent files refused at load with the field named, clear save/load errors.

Each tampered file gets a *recomputed* checksum (the checksum is unkeyed: anyone can recompute it), so the
checks under test are the load-time validations, not the checksum.
"""
from __future__ import annotations

import json
import math
import os
import time

import pytest
import torch

import torchmove as tm
from torchmove.errors import DataFormatError, IncompatibleError, ParameterError
from torchmove.primitive import MovementPrimitive, _checksum

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def payload():
    demos = tm.data.synthetic("hand_raise", n=8, seed=0).resample(20)
    prim = MovementPrimitive.learn(demos, tm.robots.load("human_arm"), n_states=3, M=20, n_components=3)
    return prim._payload()


def _md(f):
    def tamper(p):
        md = json.loads(p["metadata"])
        f(md)
        p["metadata"] = json.dumps(md)
    return tamper


def _t(name, f):
    def tamper(p):
        p["tensors"][name] = f(p["tensors"][name].clone())
    return tamper


def _set(d, *path_value):
    *path, value = path_value
    for k in path[:-1]:
        d = d[k]
    d[path[-1]] = value


def _covar_not_pd(c):
    c[0] = -c[0]
    return c


def _covar_asym(c):
    c[0, 0, 1] += 1.0
    return c


def _transmat_rows(a):
    a[0, 0] = math.log(0.9) if a[0, 0] > math.log(0.95) else a[0, 0] + 0.5
    return a


CASES = {
    "n_states_huge": (_md(lambda md: _set(md, "hmm", "n_states", 40000)), "n_states"),
    "n_states_zero": (_md(lambda md: _set(md, "hmm", "n_states", 0)), "n_states"),
    "n_states_string": (_md(lambda md: _set(md, "hmm", "n_states", "5")), "n_states"),
    "n_features": (_md(lambda md: _set(md, "hmm", "n_features", 7)), "n_features"),
    "n_mix": (_md(lambda md: _set(md, "hmm", "n_mix", 3)), "n_mix"),
    "covariance_type": (_md(lambda md: _set(md, "hmm", "covariance_type", "banana")), "covariance_type"),
    "hmm_config_missing": (_md(lambda md: md.pop("hmm")), "metadata.hmm"),
    "M_huge": (_md(lambda md: _set(md, "M", 10 ** 9)), "M=1000000000"),
    "M_one": (_md(lambda md: _set(md, "M", 1)), "metadata.M"),
    "joint_names_extra": (_md(lambda md: md["joint_names"].append("wrist")), "J=5"),
    "joint_names_not_list": (_md(lambda md: _set(md, "joint_names", "elbow")), "joint_names"),
    "joint_names_duplicate": (_md(lambda md: _set(md, "joint_names", ["a", "a", "b", "c"])), "joint_names"),
    "duration_negative": (_md(lambda md: _set(md, "duration", -1.0)), "duration"),
    "duration_nan": (_md(lambda md: _set(md, "duration", float("nan"))), "duration"),
    "basis_n_joints": (_md(lambda md: _set(md, "basis", "metadata", "n_joints", 3)), "n_joints"),
    "metadata_not_object": (lambda p: p.update(metadata="[1, 2]"), "metadata"),
    "metadata_not_json": (lambda p: p.update(metadata="{not json"), "metadata"),
    "means_nan": (_t("hmm.means", lambda t: t.fill_(float("nan"))), "hmm.means"),
    "means_inf": (_t("hmm.means", lambda t: t.fill_(float("inf"))), "hmm.means"),
    "means_int": (_t("hmm.means", lambda t: t.to(torch.int64)), "hmm.means"),
    "covars_not_pd": (_t("hmm.covars", _covar_not_pd), "hmm.covars"),
    "covars_asymmetric": (_t("hmm.covars", _covar_asym), "hmm.covars"),
    "covars_shape": (_t("hmm.covars", lambda t: t[:, :5, :5].contiguous()), "hmm.covars"),
    "transmat_not_stochastic": (_t("hmm.log_transmat", _transmat_rows), "log_transmat"),
    "transmat_nan": (_t("hmm.log_transmat", lambda t: t.fill_(float("nan"))), "log_transmat"),
    "startprob_sum": (_t("hmm.log_startprob", lambda t: t + 1.0), "log_startprob"),
    "transmat_mask_float": (_t("hmm.transmat_mask", lambda t: t.double()), "transmat_mask"),
    "projection_max_inf": (_t("basis.projection_max_", lambda t: t.fill_(float("inf"))), "projection_max_"),
    "projection_max_negative": (_t("basis.projection_max_", lambda t: -t - 1.0), "projection_max_"),
    "component_coef_nan": (_t("basis.component_coef_", lambda t: t.fill_(float("nan"))), "component_coef_"),
    "basis_mean_inf": (_t("basis.mean_", lambda t: t.fill_(float("-inf"))), "basis.mean_"),
    "training_ll_nan": (_t("training_log_likelihood", lambda t: t.fill_(float("nan"))), "training_log_likelihood"),
    "demonstrations_shape": (_t("demonstrations", lambda t: t[:, :, :3].contiguous()), "demonstrations"),
    "demonstrations_nan": (_t("demonstrations", lambda t: t.fill_(float("nan"))), "demonstrations"),
    "tensor_missing": (lambda p: p["tensors"].pop("hmm.covars"), "hmm.covars"),
}


def _write(tmp_path, payload, tamper, name, recompute=True):
    p = {k: (dict(v) if isinstance(v, dict) else v) for k, v in payload.items()}
    p["tensors"] = {k: v.clone() for k, v in payload["tensors"].items()}
    tamper(p)
    if recompute:
        p["checksum"] = _checksum(p["metadata"], p["tensors"])
    path = tmp_path / f"{name}.pt"
    torch.save(p, path)
    return path


def test_untampered_file_loads(payload, tmp_path):
    path = _write(tmp_path, payload, lambda p: None, "ok")
    prim = MovementPrimitive.load(path)
    assert prim.hmm.n_states == 3 and prim.demonstrations.shape == (8, 20, 4)


@pytest.mark.parametrize("case", sorted(CASES))
def test_tampered_file_refused_with_field_named(payload, tmp_path, case):
    tamper, field = CASES[case]
    path = _write(tmp_path, payload, tamper, case)
    t0 = time.perf_counter()
    with pytest.raises(DataFormatError) as ei:
        MovementPrimitive.load(path)
    assert field in str(ei.value), str(ei.value)
    assert time.perf_counter() - t0 < 5.0      # refused before anything large is allocated


def test_checksum_and_version(payload, tmp_path):
    path = _write(tmp_path, payload, _md(lambda md: _set(md, "duration", 2.0)), "nochk", recompute=False)
    with pytest.raises(DataFormatError, match="checksum"):
        MovementPrimitive.load(path)
    path = _write(tmp_path, payload, lambda p: p.update(format_version=99), "v99")
    with pytest.raises(DataFormatError, match="format_version"):
        MovementPrimitive.load(path)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error of a CPU-only build")
def test_map_location_cuda_on_cpu_build(payload, tmp_path):
    path = _write(tmp_path, payload, lambda p: None, "ok")
    with pytest.raises(IncompatibleError, match="map_location"):
        MovementPrimitive.load(path, map_location="cuda")
    with pytest.raises(ParameterError, match="map_location"):
        MovementPrimitive.load(path, map_location="nowhere")


def test_save_errors_before_any_work(payload, tmp_path):
    prim = MovementPrimitive.load(_write(tmp_path, payload, lambda p: None, "ok"))
    with pytest.raises(ParameterError, match="does not exist"):
        prim.save(tmp_path / "missing" / "p.pt")
    with pytest.raises(ParameterError, match="folder"):
        prim.save(tmp_path)
    if os.geteuid() != 0:   # root may write anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        try:
            with pytest.raises(ParameterError, match="not writable"):
                prim.save(ro / "p.pt")
        finally:
            ro.chmod(0o700)
