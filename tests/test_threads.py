"""The toolkit's own thread choices (datagen.threads): what is chosen, that explicit counts win, that
the previous counts come back, and that the DDPM controller and training use them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from datagen import InputError
from datagen import threads as th


def test_automatic_torch_threads_follow_batch_and_cores(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(th, "available_cores", lambda: 8)
    assert th.torch_threads_for(5 * 16 * 8 * 8) == 1          # a controller's batch: one thread
    assert th.torch_threads_for(th.PARALLEL_ELEMENTS) == 4     # large batches: half the cores
    monkeypatch.setattr(th, "available_cores", lambda: 2)
    assert th.torch_threads_for(10**7) == 1                    # a 2-core machine: always one
    monkeypatch.setattr(th, "available_cores", lambda: 64)
    assert th.torch_threads_for(10**7) == th.MAX_TORCH_THREADS
    monkeypatch.setenv("OMP_NUM_THREADS", "2")                 # a user's OMP_NUM_THREADS caps the choice
    assert th.torch_threads_for(10**7) == 2


def test_explicit_threads_win_and_bad_values_are_refused():
    assert th.resolve_threads(3, 1) == 3
    assert th.resolve_threads("auto", 1) == 1
    for bad in (0, -1, 1.5):
        with pytest.raises(InputError, match="threads"):
            th.resolve_threads(bad, 1)


def test_torch_threads_restores_the_previous_count():
    before = torch.get_num_threads()
    with th.torch_threads(before + 1):
        assert torch.get_num_threads() == before + 1
    assert torch.get_num_threads() == before


def test_one_blas_thread_limits_blas_and_restores_it():
    from threadpoolctl import threadpool_info, threadpool_limits

    with threadpool_limits(limits=2, user_api="blas"):
        with th.one_blas_thread():
            assert {p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"} == {1}
        assert {p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"} == {2}


def test_thread_settings_name_env_cores_and_pools():
    info = th.thread_settings()
    assert info["env"]["OMP_NUM_THREADS"] == "1"  # tests/conftest.py
    assert info["available_cores"] >= 1 and info["torch_default_threads"] >= 1
    assert any(p["api"] == "openblas" or p["api"] == "mkl" for p in info["blas_pools"])


def test_controller_samples_with_its_thread_count_and_restores(tmp_path):
    from diffusion import DiffusionController
    from diffusion.bench_control import random_run

    run_dir = random_run(tmp_path / "tiny", "tiny", 8)
    seen = []
    ctl = DiffusionController.from_pretrained(run_dir, sampler="ddim", steps=2, threads=2)
    ctl.unet.register_forward_pre_hook(lambda *_: seen.append(torch.get_num_threads()))
    before = torch.get_num_threads()
    z = np.zeros((2, 8, 8), np.float32)
    a = ctl.act(z, z, z, z + 0.1)
    assert a.shape == (2, 8, 8) and seen == [2, 2]
    assert torch.get_num_threads() == before
    auto = DiffusionController.from_pretrained(run_dir, sampler="ddim", steps=1)
    seen.clear()
    auto.unet.register_forward_pre_hook(lambda *_: seen.append(torch.get_num_threads()))
    auto.act(z, z, z, z)
    assert seen == [1]  # 2 x 8 x 8 pixels: one thread
    with pytest.raises(InputError, match="threads"):
        DiffusionController.from_pretrained(run_dir, threads=0)
