"""Run a frozen network with onnxruntime: three times torch's CPU speed for EfficientNet-Lite0, same numbers.

Why: the RGB backbone runs on every rendered frame, in demonstration encoding and in every closed-loop
evaluation step. Measured on this machine (`scripts/bench_encode.py`): torch channels-last encodes
EfficientNet-Lite0's 15-block trunk at 128 px on one thread slower than lavapipe renders, onnxruntime about
three times faster than torch, with outputs within 1e-4 of torch's on the same inputs (checked by `OnnxTrunk.verify`
on the first batch it runs, or earlier by its owner: `EfficientNetRGB` checks a seeded random batch when it picks
the runtime; and by `tests/test_onnx_trunk.py`).

The network is exported once (torch's TorchScript-based exporter, opset 17, dynamic batch) into the asset
cache (`cnav_sapien.assets.cache_root() / "onnx"`), keyed by a digest of its state dict, its configuration and
the torch version, and written atomically; sessions are made lazily, per torch thread count (so
`torch.set_num_threads` keeps working), and are not pickled (evaluation workers make their own).
"""

from __future__ import annotations

import hashlib
import os
import warnings
from pathlib import Path

import torch
from torch import nn

TOLERANCE = 1e-4
"""the largest difference to torch's output `verify` accepts"""


def onnxruntime_available() -> bool:
    try:
        import onnx  # noqa: F401  (the exporter needs it)
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


class OnnxTrunkError(RuntimeError):
    """The export failed or the runtime disagrees with torch; the message says which."""


class OnnxTrunk:
    """`module` (float [N, C, H, W] -> [N, D], frozen) run by onnxruntime; call it like the module."""

    def __init__(self, module: nn.Module, example: torch.Tensor, key: str, cache_dir: Path | None = None):
        from cnav_sapien.assets import cache_root

        self.module = module.eval()
        digest = hashlib.sha256(f"{key}|{torch.__version__}|{tuple(example.shape[1:])}".encode())
        for name, value in sorted(module.state_dict().items()):
            digest.update(name.encode())
            digest.update(value.detach().cpu().contiguous().numpy().tobytes())
        self.path = Path(cache_dir or cache_root() / "onnx") / f"{digest.hexdigest()[:16]}.onnx"
        self.example_shape = tuple(example.shape)
        self._sessions: dict[int, object] = {}
        self.verified = False

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_sessions": {}}

    def _export(self) -> None:
        if self.path.is_file():
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        example = torch.zeros(self.example_shape)
        try:
            with warnings.catch_warnings():  # the tracer warns that padding sizes become constants: they are,
                warnings.simplefilter("ignore", torch.jit.TracerWarning)  # for the image size in the key
                torch.onnx.export(self.module, (example,), str(tmp), dynamo=False, input_names=["x"],
                                  output_names=["y"], dynamic_axes={"x": {0: "n"}, "y": {0: "n"}}, opset_version=17)
        except Exception as e:  # noqa: BLE001 - any exporter failure is one line
            tmp.unlink(missing_ok=True)
            raise OnnxTrunkError(f"ONNX export failed ({type(e).__name__}: {str(e).splitlines()[0][:200]})") from None
        os.replace(tmp, self.path)

    def _session(self):
        threads = torch.get_num_threads()
        if threads not in self._sessions:
            import onnxruntime as ort

            self._export()
            options = ort.SessionOptions()
            options.intra_op_num_threads = threads
            options.inter_op_num_threads = 1
            self._sessions[threads] = ort.InferenceSession(str(self.path), options,
                                                           providers=["CPUExecutionProvider"])
        return self._sessions[threads]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        out = torch.from_numpy(self._session().run(None, {"x": x.detach().float().contiguous().numpy()})[0])
        if not self.verified:
            self.verify(x, out)
        return out

    def verify(self, x: torch.Tensor, out: torch.Tensor | None = None) -> float:
        """The largest difference to torch on `x`; raises `OnnxTrunkError` above `TOLERANCE`."""
        if out is None:
            out = torch.from_numpy(self._session().run(None, {"x": x.detach().float().contiguous().numpy()})[0])
        with torch.inference_mode():
            ref = self.module(x.float())
        diff = float((out - ref).abs().max()) if out.numel() else 0.0
        if diff > TOLERANCE:
            raise OnnxTrunkError(f"onnxruntime differs from torch by {diff:.2e} (> {TOLERANCE}) on {self.path.name}; "
                                 "delete it or run with torch")
        self.verified = True
        return diff
