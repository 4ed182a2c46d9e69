"""Every entry point takes ``device=`` and ``dtype=``: a device this machine cannot use is one line
(exit code 2) before any work; where CUDA is usable, a short run on it finishes."""

from __future__ import annotations

import json

import pytest
import torch

from .conftest import TINY, load_entry_point, main_in_process, run_entry_point

ENTRY_POINTS = {
    "discrete": [*TINY, "episodes=2"],
    "continuous": ["quick=true"],
    "desirability": ["quick=true"],
}


@pytest.mark.parametrize("name", ENTRY_POINTS)
@pytest.mark.parametrize("device", ["cuda:7", "tpu"])
def test_an_unusable_device_is_one_line(name, device, tmp_path, capsys):
    if device.startswith("cuda") and torch.cuda.device_count() > 7:
        pytest.skip(f"{device} is usable here")
    code = main_in_process(name, *ENTRY_POINTS[name], f"device={device}", "progress=false", f"hydra.run.dir={tmp_path}")
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith(f"error: device: {device!r} is not usable here (") and err.count("\n") == 1, err
    assert not (tmp_path / "results.json").exists()


@pytest.mark.parametrize("name", ENTRY_POINTS)
def test_every_entry_point_has_device_and_dtype(name):
    schema = {"discrete": "DiscreteConfig", "continuous": "ContinuousConfig", "desirability": "DesirabilityConfig"}[name]
    config = getattr(load_entry_point(name), schema)()
    assert config.device == "cpu" and config.dtype.value == "float64"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("name", ENTRY_POINTS)
def test_a_short_run_on_cuda_finishes(name, tmp_path):
    done = run_entry_point(name, *ENTRY_POINTS[name], "device=cuda", "progress=false", f"hydra.run.dir={tmp_path}", timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads((tmp_path / "results.json").read_text())["config"]["device"] == "cuda"
