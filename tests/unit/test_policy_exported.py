"""The policy served without torch: the shipped checkpoints' pinned outputs
(``tests/fixtures/checkpoint_outputs.npz``, see test_checkpoint_regression) reproduced on both
runtimes; a serving process that never imports torch; an export that is not this checkpoint's,
changed, or not checked on a runtime is not used."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.policy import networks
from services.policy.checkpoint_info import read_checkpoint_info
from services.policy.exported import MANIFEST, ExportedPolicy, ExportError, check_export, export_folder
from services.policy.runtime import PolicyRuntime

from ..conftest import CKPT, ROOT
from .test_checkpoint_regression import ACTION_ATOL, EMBED_ATOL, FIXTURE, NOISE_SEED

RUNTIMES = [pytest.param(r, marks=pytest.mark.skipif(not networks.available(r), reason=f"{r} is not installed"))
            for r in networks.RUNTIMES]
TASKS = ("sweep-trash", "object-in-cup")


@pytest.fixture(scope="module")
def exports() -> dict[str, Path]:
    """Each shipped checkpoint's export folder (made once per machine, in a child process)."""
    return {t: export_folder(CKPT / t, read_checkpoint_info(CKPT / t).model_sha256) for t in TASKS}


@pytest.mark.parametrize("runtime", RUNTIMES)
@pytest.mark.parametrize("task", TASKS)
def test_the_pinned_embeddings_and_actions_come_back_without_torch(exports: dict[str, Path], task: str,
                                                                   runtime: str) -> None:
    fx = np.load(FIXTURE)
    policy = ExportedPolicy(CKPT / task, exports[task], runtime)
    images = {cam: fx[f"{task}/{cam}"] for cam in policy.config.cameras}
    z = policy.encode_history(images, fx[f"{task}/proprio"])
    assert float(np.abs(z - fx[f"{task}/z"]).max()) <= EMBED_ATOL
    for row in range(z.shape[0]):  # one history per call, as the service calls it
        actions = policy.act_from_embeddings(z[row:row + 1], NOISE_SEED + row)
        assert float(np.abs(actions[0] - fx[f"{task}/actions"][row]).max()) <= ACTION_ATOL
    plans = policy.act_from_embeddings(np.repeat(z[:1], 5, axis=0), 3, shared_noise=True)  # a plan batch
    assert plans.shape == (5, policy.config.pred_horizon, 10) and np.allclose(plans, plans[:1], atol=1e-5)


_SERVE = """
import sys
import numpy as np
from pathlib import Path
from services.policy.runtime import PolicyRuntime
rt = PolicyRuntime(Path(sys.argv[1]))
z = rt.act("object-in-cup", {c: np.zeros((2, 96, 96, 3), np.uint8) for c in ("front", "wrist")},
           np.zeros((2, 10), np.float32), seed=5)[1]
print(rt.backend("object-in-cup"), "torch" in sys.modules, z.shape)
"""


def test_a_serving_process_never_imports_torch(exports: dict[str, Path]) -> None:
    out = subprocess.run([sys.executable, "-c", _SERVE, str(CKPT)], cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    backend, torch_loaded, shape = out.stdout.split(maxsplit=2)
    assert backend in ("openvino", "onnx") and torch_loaded == "False" and shape.strip() == "(1, 2, 138)"


def test_an_export_that_is_not_this_checkpoints_is_refused(exports: dict[str, Path], tmp_path: Path) -> None:
    sha = read_checkpoint_info(CKPT / "object-in-cup").model_sha256
    other = tmp_path / "other"
    shutil.copytree(exports["sweep-trash"], other)  # sweep-trash's networks offered for object-in-cup
    with pytest.raises(ExportError, match="not this checkpoint's"):
        check_export(other, sha)
    changed = tmp_path / "changed"
    shutil.copytree(exports["object-in-cup"], changed)
    (changed / "unet.onnx").write_bytes(b"not a network")
    with pytest.raises(ExportError, match="changed since the export"):
        check_export(changed, sha)
    with pytest.raises(ExportError, match="no exported networks"):
        check_export(tmp_path / "nothing", sha)


def test_a_runtime_the_export_was_not_checked_on_is_not_used(exports: dict[str, Path], tmp_path: Path) -> None:
    ckpt = tmp_path / "object-in-cup"
    shutil.copytree(CKPT / "object-in-cup", ckpt, ignore=shutil.ignore_patterns("*.npz", "*.png", "onnx"))
    shutil.copytree(exports["object-in-cup"], ckpt / "onnx")
    manifest = json.loads((ckpt / "onnx" / MANIFEST).read_text())
    manifest["checked_on"] = ["onnxruntime"]
    manifest["failed"] = {"openvino": "the U-Net on openvino differs from torch's by 1.0e+00"}
    (ckpt / "onnx" / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(ExportError, match="not checked against torch on openvino"):
        ExportedPolicy(ckpt, ckpt / "onnx", "openvino")
    runtime = PolicyRuntime(tmp_path, inference="openvino")
    runtime.get("object-in-cup")
    assert runtime.backend("object-in-cup") == "onnx"  # the next backend, on the export in the checkpoint
