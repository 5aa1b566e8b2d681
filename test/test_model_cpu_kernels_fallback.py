"""Where the fused CPU kernels cannot be had (no compiler, an architecture they are not checked
on), the loader says so once and inference runs the eager path with the same depth; the oneDNN
fused convolutions likewise off x86-64. Run on x86 by ``make test`` and on aarch64 by
``make check-aarch64``."""
from __future__ import annotations

import functools
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.pipeline import DepthEstimator
from zipmvs_ros.model import cpu_kernels as ck
from zipmvs_ros.model import onednn_fused
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.zipmvs import ZipMVS


def _frames(h: int = 48, w: int = 64) -> list[Frame]:
    """Three textured views on a sideways baseline."""
    g = np.random.default_rng(0)
    K = np.array([[70.0, 0.0, (w - 1) / 2], [0.0, 70.0, (h - 1) / 2], [0.0, 0.0, 1.0]])
    frames = []
    for i in range(3):
        pose = np.eye(4)
        pose[0, 3] = 0.08 * i
        frames.append(Frame(g.integers(0, 256, (h, w, 3), dtype=np.uint8), K, pose))
    return frames


def _fresh_loader(monkeypatch: pytest.MonkeyPatch) -> None:
    """The real loader with its own cache, so this test's environment decides what it returns."""
    monkeypatch.setattr(ck, "load_cpu_kernels", functools.lru_cache(maxsize=1)(ck.load_cpu_kernels.__wrapped__))


def _warnings(caplog: pytest.LogCaptureFixture, logger: str = ck.__name__) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == logger and r.levelno == logging.WARNING]


def test_without_a_compiler_the_estimator_warns_once_and_runs_eager(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    # No C++ compiler where torch looks for one, and no earlier build to fall back on.
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-c++"))
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path / "extensions"))
    _fresh_loader(monkeypatch)
    # torch 2.10's own warning about the missing compiler has a broken format string, which
    # pytest's log capture would turn into an error: keep torch's extension logger out of it.
    monkeypatch.setattr(logging.getLogger("torch.utils.cpp_extension"), "propagate", False)
    torch.manual_seed(0)
    model = ZipMVS(ZipMVSConfig()).eval()
    frames = _frames()
    with caplog.at_level(logging.WARNING):
        estimator = DepthEstimator(model, inference_hw=(48, 64))
        assert not estimator.model.use_cpu_kernels
        depth = estimator.estimate(frames[0], frames[1:], 0.5, 6.0).depth
        assert DepthEstimator(model, inference_hw=(48, 64)).model.use_cpu_kernels is False
    warnings = _warnings(caplog)
    assert len(warnings) == 1 and "eager" in warnings[0]
    eager = DepthEstimator(model, inference_hw=(48, 64), cpu_kernels=False)
    expected = eager.estimate(frames[0], frames[1:], 0.5, 6.0).depth
    assert np.isfinite(depth).mean() > 0.9
    np.testing.assert_array_equal(depth, expected)


def test_an_unchecked_architecture_gets_no_kernels(monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    from torch.utils import cpp_extension

    def must_not_build(*args: object, **kwargs: object) -> None:
        raise AssertionError("the kernels were built on an architecture they are not checked on")

    monkeypatch.setattr(cpp_extension, "load", must_not_build)
    monkeypatch.setattr(ck.platform, "machine", lambda: "riscv64")
    with caplog.at_level(logging.WARNING):
        assert ck.load_cpu_kernels.__wrapped__() is None
    warnings = _warnings(caplog)
    assert len(warnings) == 1 and "riscv64" in warnings[0] and "eager" in warnings[0]


@pytest.mark.parametrize("machine", sorted(ck.CHECKED_MACHINES))
def test_checked_architectures_go_on_to_build(machine: str, monkeypatch: pytest.MonkeyPatch) -> None:
    from torch.utils import cpp_extension

    calls = []

    def record(**kwargs: object) -> None:
        calls.append(kwargs["name"])
        raise RuntimeError("stop after the call")

    monkeypatch.setattr(cpp_extension, "load", record)
    monkeypatch.setattr(ck.platform, "machine", lambda: machine)
    assert ck.load_cpu_kernels.__wrapped__() is None
    assert calls == [ck.library_name()]


@pytest.mark.parametrize("machine", ["aarch64", "riscv64"])
def test_onednn_fused_convolutions_only_on_x86(machine: str, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(onednn_fused.platform, "machine", lambda: machine)
    fresh = functools.lru_cache(maxsize=1)(onednn_fused.available.__wrapped__)
    monkeypatch.setattr(onednn_fused, "available", fresh)
    x = torch.randn(1, 8, 6, 7)
    layer = torch.nn.Conv2d(8, 8, 3, padding=1).eval()
    with caplog.at_level(logging.WARNING), torch.inference_mode():
        assert not onednn_fused.applies(x, layer) and not onednn_fused.applies(x, layer)
    warnings = _warnings(caplog, onednn_fused.__name__)
    assert len(warnings) == 1 and machine in warnings[0]
