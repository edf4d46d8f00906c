"""EfficientNet run by onnxruntime: same features as torch within 1e-4, exported once, per-thread sessions."""

from __future__ import annotations

import pickle

import pytest
import torch

from agents.backbones import BackboneError, EfficientNetConfig, EfficientNetRGB
from agents.onnx_trunk import TOLERANCE, OnnxTrunk, OnnxTrunkError, onnxruntime_available

pytestmark = [pytest.mark.usefixtures("one_thread"),
              pytest.mark.skipif(not onnxruntime_available(), reason="onnx / onnxruntime not installed")]


@pytest.fixture(scope="module")
def nets():
    config = EfficientNetConfig(image_size=64)
    return EfficientNetRGB(config, runtime="torch"), EfficientNetRGB(config, runtime="onnxruntime")


def test_onnxruntime_features_equal_torch_on_rendered_like_inputs(nets):
    torch_net, ort_net = nets
    assert torch_net.runtime == "torch" and ort_net.runtime == "onnxruntime"
    rgb = torch.randint(0, 256, (5, 48, 48, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        a, b = torch_net(rgb), ort_net(rgb)
    assert a.shape == b.shape == (5, 192)
    assert float((a - b).abs().max()) <= TOLERANCE
    assert ort_net.onnx.verified and ort_net.onnx.path.is_file()


def test_sessions_follow_the_thread_count_and_are_not_pickled(nets):
    _, ort_net = nets
    rgb = torch.zeros(2, 64, 64, 3, dtype=torch.uint8)
    threads = torch.get_num_threads()
    ort_net(rgb)
    torch.set_num_threads(2)
    try:
        ort_net(rgb)
        assert {threads, 2} <= set(ort_net.onnx._sessions)
    finally:
        torch.set_num_threads(threads)
    clone = pickle.loads(pickle.dumps(ort_net))
    assert clone.onnx._sessions == {}
    torch.testing.assert_close(clone(rgb), ort_net(rgb))


def test_disagreement_with_torch_is_refused(tmp_path):
    class Doubler(torch.nn.Module):
        def forward(self, x):
            return x.flatten(1) * 2

    trunk = OnnxTrunk(Doubler(), torch.zeros(1, 3, 2, 2), key="doubler", cache_dir=tmp_path)
    x = torch.ones(1, 3, 2, 2)
    assert trunk.verify(x) == 0.0
    with pytest.raises(OnnxTrunkError, match="differs from torch"):
        trunk.verify(x, torch.zeros(1, 12))


def test_unknown_runtime_is_one_line():
    with pytest.raises(BackboneError, match="unknown runtime 'tensorrt'"):
        EfficientNetRGB(EfficientNetConfig(image_size=32), runtime="tensorrt")
