"""OOD detector: nearest-neighbour cosine score, conformal calibration, and the service over Zenoh."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from aba_domain.embedding_bank import EmbeddingBank
from aba_proto import Embedding, OODVerdict, decode
from aba_runtime.clients import ServiceError, query, take_service_s
from aba_runtime.transport import client_config, open_session

from ..conftest import make_launcher
from ..support import EMBED_DIM as D
from ..support import id_embeddings


@pytest.fixture(scope="module")
def id_data() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return id_embeddings()


def test_detector_service_over_zenoh(id_data: tuple, tmp_path: Path) -> None:
    z, ep, _centre = id_data
    task_dir = tmp_path / "sweep-trash"
    task_dir.mkdir()
    steps = np.concatenate([np.arange((ep == e).sum()) for e in np.unique(ep)]).astype(np.int32)
    EmbeddingBank(z=z, episode=ep, step=steps, proprio=np.zeros((len(z), 10), np.float32),
                  action=np.zeros((len(z), 10), np.float32),
                  meta={"task": "sweep-trash", "obs_horizon": 2, "embed_dim": D, "model_sha256": "abc"}).save(
        task_dir / "embedding_bank.npz")
    with make_launcher(extra={"detector": ["--checkpoints", str(tmp_path)]}) as launcher:
        launcher.wait_ready(60)
        session = open_session(client_config(launcher.endpoint))
        published: list[OODVerdict] = []
        try:
            k = launcher.keys
            sub = session.declare_subscriber(k.detector_verdict,
                                             lambda s: published.append(decode(s.payload.to_bytes(), OODVerdict)))
            time.sleep(0.5)  # the subscription reaches the hub
            take_service_s()
            t0 = time.perf_counter()
            v = query(session, k.detector_score, Embedding("e", 3, z=z[5], task="sweep-trash"), OODVerdict)
            round_trip = time.perf_counter() - t0
            # the reply carried its server timing: the service's own part of this round trip
            served = take_service_s()
            assert served is not None and 0 < served < round_trip and take_service_s() is None
            assert not v.is_ood and v.score == pytest.approx(1.0, abs=1e-5) and (v.nearest_traj, v.nearest_step) == (0, 5)
            far = np.random.default_rng(1).normal(0, 1, D).astype(np.float32)
            assert query(session, k.detector_score, Embedding("e", 4, z=far, task="sweep-trash"), OODVerdict).is_ood
            cal = json.loads((task_dir / "ood_calibration.json").read_text())
            assert cal["alpha"] == 0.05 and cal["threshold"] == pytest.approx(v.threshold)
            with pytest.raises(ServiceError) as info:
                query(session, k.detector_score, Embedding("e", 5, z=far[:5], task="sweep-trash"), OODVerdict)
            assert info.value.code == "bad-embedding" and take_service_s() is None  # a refusal: no timing
            with pytest.raises(ServiceError) as info:
                query(session, k.detector_score, Embedding("e", 5, z=far, task="object-in-cup"), OODVerdict)
            assert info.value.code == "no-bank"
            # monitors get every verdict (published once the reply is out); refusals publish none
            deadline = time.monotonic() + 10
            while len(published) < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert [(m.step, m.is_ood) for m in published] == [(3, False), (4, True)]
            sub.undeclare()
            # the status reports how many queries were served and the mean time serving one
            (st,) = [s for s in launcher.statuses() if s.service == "detector"]
            assert st.stats["served:score"] == 2 and 0 < st.stats["served_mean_ms:score"] < 1000
        finally:
            session.close()
