"""The control loop's execution horizon: how many actions of a plan run before the next plan."""

from __future__ import annotations

import dataclasses

import pytest

from aba.loop.episode import AbaConfig
from aba.loop.rollout import actions_to_execute
from aba_lab.eval.protocol import RECORDED_LOOP_SETTINGS


def test_chunks_acted_on_z_hat_replan_after_execute_intervened_actions() -> None:
    cfg = AbaConfig()
    assert actions_to_execute(8, cfg, intervened=True) == 4  # the default: re-grounded twice per Ta
    assert actions_to_execute(8, cfg, intervened=False) == 8  # nominal chunks and Vanilla: the trained Ta


@pytest.mark.parametrize(("execute", "intervened_n", "nominal", "intervened"),
                         [(None, None, 8, 8), (2, None, 2, 2), (None, 6, 8, 6), (3, 5, 3, 5), (None, 20, 8, 8)])
def test_execute_settings_and_their_cap(execute: int | None, intervened_n: int | None, nominal: int,
                                        intervened: int) -> None:
    cfg = AbaConfig(execute=execute, execute_intervened=intervened_n)
    assert actions_to_execute(8, cfg, intervened=False) == nominal
    assert actions_to_execute(8, cfg, intervened=True) == intervened  # never more than Ta


def test_eval_records_name_loop_settings_that_exist() -> None:
    fields = {f.name for f in dataclasses.fields(AbaConfig)}
    assert set(RECORDED_LOOP_SETTINGS) <= fields
