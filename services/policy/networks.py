"""An exported network run by an ONNX runtime, numpy in and out, without torch.

:class:`NetworkSession` runs one ONNX file on ``onnxruntime`` (ONNX Runtime) or ``openvino``
(OpenVINO, which compiles the same file). Safe to call from several threads at once (the policy
service serves queries on a pool): an ONNX Runtime session is, and runs concurrent calls in
parallel; OpenVINO gets one infer request per calling thread, on one stream of ``threads``
threads, which runs one request at a time: concurrent calls of one network queue there. Measured:
one stream per core ran two threads' calls in parallel, but a single chunk took longer (``aba
bench policy``: the idle streams' threads compete for the 2 cores), and the closed loop asks for
one chunk at a time.
"""

from __future__ import annotations

import importlib
import threading
from pathlib import Path

import numpy as np

#: the runtimes that run the exported models (the policy service's ``--inference`` names them
#: ``onnx`` and ``openvino``)
RUNTIMES = ("onnxruntime", "openvino")
#: the policy's inference backend names (``--inference``, ``aba bench policy --backend``) → runtime
RUNTIME_OF_BACKEND = {"onnx": "onnxruntime", "openvino": "openvino"}


def available(runtime: str = "onnxruntime") -> bool:
    """Is ``runtime`` (one of :data:`RUNTIMES`) importable here?"""
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime must be one of {', '.join(RUNTIMES)}, not {runtime!r}")
    try:
        importlib.import_module(runtime)
    except ImportError:
        return False
    return True


class NetworkSession:
    """``path`` (ONNX) on ``runtime``; ``session(*arrays)`` feeds them to ``inputs`` in order and
    returns the first output, float32."""

    def __init__(self, path: Path, inputs: list[str], threads: int = 1, runtime: str = "onnxruntime") -> None:
        if runtime not in RUNTIMES:
            raise ValueError(f"runtime must be one of {', '.join(RUNTIMES)}, not {runtime!r}")
        self.inputs, self.path, self.runtime = inputs, Path(path), runtime
        if runtime == "openvino":
            import openvino as ov

            self.compiled = ov.Core().compile_model(str(path), "CPU", {
                "NUM_STREAMS": 1, "INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY",
                "INFERENCE_PRECISION_HINT": "f32"})  # f32: the same numbers as torch, not bf16's
            self._requests = threading.local()
        else:
            import onnxruntime as ort

            opts = ort.SessionOptions()
            opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
            opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])

    def __call__(self, *arrays: np.ndarray) -> np.ndarray:
        feeds = {name: _c_float32(a) for name, a in zip(self.inputs, arrays, strict=True)}
        if self.runtime == "openvino":
            request = getattr(self._requests, "r", None)
            if request is None:
                request = self._requests.r = self.compiled.create_infer_request()
            return request.infer(feeds)[0]  # a copy (share_outputs=False): ours to keep
        return self.session.run(None, feeds)[0]


def _c_float32(a: np.ndarray) -> np.ndarray:
    """``a`` as C-contiguous float32, its shape kept (``np.ascontiguousarray`` makes a 0-d
    timestep 1-d, which OpenVINO refuses)."""
    a = np.asarray(a)
    return np.ascontiguousarray(a, dtype=np.float32).reshape(a.shape)
