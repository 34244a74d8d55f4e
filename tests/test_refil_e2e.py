"""REFIL end to end (``refil`` and ``ff_refil``): a few training iterations with the imagined loss,
the checkpoint evaluated in every domain with ``rllib_ff.evaluate``, and ``scripts/attention.py``
on those checkpoints (the figure, the weights it plots, its errors).

The ray tests are ``slow`` (about a minute on 2 busy CPUs).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import math
from pathlib import Path

import mpev2
import numpy as np
import pytest
from ray.rllib.utils.metrics import ALL_MODULES, LEARNER_RESULTS
from test_scripts_env import load_script

import rllib_ff
from rllib_ff.attention_maps import attention_snapshot
from rllib_ff.configs import METHODS
from rllib_ff.experiment import build_config
from rllib_ff.qmix.constants import LOSS, REFIL_IM_LOSS, TD_LOSS

TINY = {
    "rnn_input_dim": 16,
    "rnn_hidden_dim": 16,
    "attn_embed_dim": 16,
    "num_envs_per_env_runner": 2,
    "train_batch_size": 2,
    "mixing_embed_dim": 8,
    "hypernet_embed_dim": 16,
    "epsilon": [[0, 1.0], [1000, 0.05]],
}
ITERATIONS = 3


def test_refil_methods_registered() -> None:
    for method, ff in (("refil", False), ("ff_refil", True)):
        cfg = build_config("spread", method, overrides=TINY, num_env_runners=0)
        cfg.validate()
        assert cfg.backbone == "attention" and cfg.refil_lambda == 0.5
        assert cfg.hypernet_activation == "softmax" and cfg.n_heads == 4
        assert cfg.flicker_fusion_config["enabled"] is ff
    assert build_config("spread", "qmix_attention").refil_lambda is None
    assert {"refil", "ff_refil"} <= set(METHODS)


@pytest.fixture(scope="module")
def checkpoints(ray_session, tmp_path_factory) -> dict[str, Path]:
    """``refil`` and ``ff_refil`` trained ``ITERATIONS`` iterations, and an untrained ``qmix_mlp``."""
    root = tmp_path_factory.mktemp("refil")
    out: dict[str, Path] = {}
    for method, iterations in (("refil", ITERATIONS), ("ff_refil", ITERATIONS), ("qmix_mlp", 0)):
        algo = build_config("spread", method, seed=0, overrides=TINY, num_env_runners=1).build_algo()
        try:
            for _ in range(iterations):
                result = algo.train()
            if iterations:
                learner = result[LEARNER_RESULTS][ALL_MODULES]
                assert all(math.isfinite(learner[k]) for k in (LOSS, TD_LOSS, REFIL_IM_LOSS)), learner
                assert learner[LOSS] == pytest.approx(0.5 * learner[TD_LOSS] + 0.5 * learner[REFIL_IM_LOSS])
            out[method] = root / method / "checkpoint"
            algo.save_to_path(str(out[method]))
        finally:
            algo.stop()
    return out


@pytest.mark.slow
@pytest.mark.parametrize("method", ["refil", "ff_refil"])
def test_refil_trains_and_evaluates_everywhere(checkpoints: dict[str, Path], method: str) -> None:
    results = {d: rllib_ff.evaluate(checkpoints[method], "spread", d, episodes=2, seed=7) for d in mpev2.DOMAINS}
    assert len({r.n_params for r in results.values()}) == 1  # one network for every domain
    for r in results.values():
        assert len(r.returns) == 2 and all(np.isfinite(r.returns))


@pytest.mark.slow
@pytest.mark.parametrize(("method", "domain"), [("refil", "ood2"), ("ff_refil", "ood1")])
def test_attention_weights_sum_to_one_and_dropped_get_none(
    checkpoints: dict[str, Path], method: str, domain: str
) -> None:
    snap = attention_snapshot(checkpoints[method], "spread", domain, seed=3)
    assert snap.step == 50 and snap.label.startswith(method)
    np.testing.assert_allclose(snap.weights.sum(1), 1.0, rtol=1e-5)
    assert (snap.weights >= 0).all()
    assert (snap.weights[snap.dropped] == 0).all()
    if method == "ff_refil":  # OOD1 has more agents than in-domain: domain-aware dropout hides the excess
        assert snap.dropped.any()
    else:
        assert not snap.dropped.any()
    types = snap.entity_types
    assert [snap.entity_labels[k] for k in np.flatnonzero(types == 1)][:1] == ["target 0"]


@pytest.mark.slow
def test_attention_script_writes_side_by_side_figure(checkpoints: dict[str, Path], tmp_path: Path, capsys) -> None:
    script = load_script("attention")
    out = tmp_path / "fig.png"
    args = [str(checkpoints["refil"]), str(checkpoints["ff_refil"]), "--env", "spread", "--domain", "ood1"]
    assert script.main([*args, "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000 and out.read_bytes()[:4] == b"\x89PNG"
    assert "wrote" in capsys.readouterr().out


@pytest.mark.slow
def test_attention_script_bad_input(checkpoints: dict[str, Path], tmp_path: Path, capsys) -> None:
    script = load_script("attention")
    out = str(tmp_path / "fig.png")
    assert script.main([str(tmp_path / "nothing"), "--env", "spread", "--domain", "ood1", "--out", out]) == 1
    assert "does not exist" in capsys.readouterr().err
    assert script.main([str(checkpoints["qmix_mlp"]), "--env", "spread", "--domain", "ood1", "--out", out]) == 1
    err = capsys.readouterr().err
    assert "backbone='mlp'" in err and "['attention']" in err
    for bad, words in (
        (["--domain", "ood3"], ["--domain", "ood3", "in_domain"]),
        (["--env", "spreadd", "--domain", "ood1"], ["--env", "spreadd", "spread"]),
    ):
        argv = [str(checkpoints["refil"]), "--env", "spread", *bad, "--out", out]
        with pytest.raises(SystemExit) as e:
            script.main(argv)
        assert e.value.code == 2
        msg = capsys.readouterr().err
        assert all(w in msg for w in words), msg
    assert not Path(out).exists()
