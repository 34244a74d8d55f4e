"""The learner on a GPU (RLlib's ``num_gpus_per_learner``; ``--num-gpus-per-learner`` of ``train.py``,
``sweep.py`` and ``benchmark.py``).

Everywhere (no GPU needed, no training): a trial's placement group asks for the GPUs in its
learner's bundle (the trial's own process), ``check_resources`` refuses a cluster without them,
``build_config`` passes the option to RLlib, and ``train.py`` refuses it where torch sees no CUDA
device, naming the flag.

On a CUDA machine only (``skipif`` otherwise): one learner update on a fixed batch gives the CPU's
loss and gradients (MLP; attention, whose native kernel is CPU-only, so the GPU takes the
pure-torch path); a short Spread training with the learner on the GPU trains, evaluates greedily
on the learner's module (on the GPU), and its checkpoint evaluates on the CPU; a one-run benchmark
trial gets the GPU.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

from pathlib import Path
from typing import Any

import pytest
import torch
from conftest import TINY_OVERRIDES, load_script

from rllib_ff.experiment import build_config
from rllib_ff.sweep import check_resources, trial_resources

CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="needs a CUDA GPU (torch.cuda.is_available() is False)")


# ---------------------------------------------------------------------------- everywhere
def test_trial_resources_put_the_gpus_in_the_learner_bundle() -> None:
    pg = trial_resources(num_env_runners=2, num_gpus_per_learner=0.5)
    assert pg.bundles == [{"CPU": 1, "GPU": 0.5}, {"CPU": 1}, {"CPU": 1}]
    assert trial_resources(num_env_runners=1).bundles == [{"CPU": 1}, {"CPU": 1}]


def test_check_resources_refuses_a_cluster_without_the_gpus(monkeypatch: pytest.MonkeyPatch) -> None:
    import ray

    monkeypatch.setattr(ray, "cluster_resources", lambda: {"CPU": 8.0})
    check_resources(num_env_runners=1)
    with pytest.raises(ValueError, match=r"needs 1 GPU\(s\) \(--num-gpus-per-learner\) but the Ray cluster has 0"):
        check_resources(num_env_runners=1, num_gpus_per_learner=1)
    monkeypatch.setattr(ray, "cluster_resources", lambda: {"CPU": 8.0, "GPU": 1.0})
    check_resources(num_env_runners=1, num_gpus_per_learner=0.5)


def test_build_config_passes_num_gpus_per_learner() -> None:
    assert build_config("spread", "qmix_mlp").num_gpus_per_learner == 0
    config = build_config("spread", "qmix_mlp", num_gpus_per_learner=0.5)
    assert config.num_gpus_per_learner == 0.5 and config.num_learners == 0  # the one local learner


@pytest.mark.skipif(CUDA, reason="checks the refusal where there is no CUDA device")
def test_train_refuses_a_gpu_learner_without_cuda(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    argv = ["--env", "spread", "--method", "qmix_mlp", "--out", str(tmp_path / "run"), "--num-gpus-per-learner", "1"]
    with pytest.raises(SystemExit) as info:
        load_script("train").main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--num-gpus-per-learner 1" in err and "no CUDA device" in err and "allowed without one: 0" in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("script", ["train", "sweep", "benchmark"])
def test_negative_gpus_are_refused_naming_the_flag(script: str, capsys: pytest.CaptureFixture) -> None:
    first = {"train": ["--env", "spread", "--method", "qmix_mlp", "--out", "x"], "sweep": ["c.yaml"]}
    argv = [*first.get(script, ["plan.yaml"]), "--num-gpus-per-learner", "-1"]
    with pytest.raises(SystemExit) as info:
        load_script(script).main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--num-gpus-per-learner" in err and "'-1'" in err


# ---------------------------------------------------------------------------- on a CUDA GPU
@needs_cuda
@pytest.mark.parametrize("backbone", ["mlp", "attention"])
def test_update_on_the_gpu_equals_the_cpu(backbone: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The same weights and batch: the GPU learner's loss and gradients are the CPU's (1e-4)."""
    import test_qmix_learner as tql

    from rllib_ff.modules import native
    from rllib_ff.qmix.constants import AGENT_MODULE

    monkeypatch.setattr(native, "ENABLED", False)  # the CPU side on the same pure-torch path as the GPU
    widths: dict[str, Any] = {"backbone": backbone, "rnn_input_dim": 16, "rnn_hidden_dim": 16, "attn_embed_dim": 16}
    cpu = tql.make_learner(n_heads=4, **widths)
    gpu = tql.make_config(n_heads=4, **widths).learners(num_gpus_per_learner=1).build_learner()
    assert next(gpu.module[AGENT_MODULE].parameters()).device.type == "cuda"
    gpu.module.set_state(cpu.module.get_state())
    dims = tql.batch_dims(tql.make_config().env_info())
    long = tql.make_episode(dims, tql.presence(dims, 6, {0: (0, 6), 1: (2, 6), 2: (0, 3), 3: (5, 6)}), seed=31)
    short = tql.make_episode(dims, tql.presence(dims, 3, {0: (0, 3), 4: (1, 3)}), terminated=True, seed=32)
    batch = tql.stack_episodes([long, short, long])
    loss, grads = tql.loss_and_grads(cpu, batch)
    gpu_loss, gpu_grads = tql.loss_and_grads(gpu, batch)
    assert gpu_loss == pytest.approx(loss, rel=1e-4, abs=1e-5)
    assert len(grads) == len(gpu_grads)
    for g, g_gpu in zip(grads.values(), gpu_grads.values(), strict=True):
        assert g_gpu.device.type == "cuda"
        scale = float(g.abs().max())
        torch.testing.assert_close(g_gpu.cpu(), g, rtol=1e-4, atol=1e-4 * max(scale, 1e-6))


@needs_cuda
@pytest.mark.slow
@pytest.mark.parametrize(
    ("method", "overrides"),
    [("qmix_mlp", {"absent_agents": "reference"}), ("ff_attention", {"attn_embed_dim": 16, "n_heads": 4})],
)
def test_short_training_with_the_learner_on_the_gpu(
    ray_session: None, tmp_path: Path, method: str, overrides: dict[str, Any]
) -> None:
    """Spread trains with the learner on the GPU; the periodic greedy evaluation (on the learner's
    module, entering agents' states included) runs there; the checkpoint evaluates on the CPU."""
    from rllib_ff.evaluation import evaluate
    from rllib_ff.experiment import run
    from rllib_ff.qmix.constants import AGENT_MODULE
    from rllib_ff.run_folder import CHECKPOINT_DIR

    config = build_config("spread", method, overrides={**TINY_OVERRIDES, **overrides}, num_gpus_per_learner=1)
    algo, rows = run(
        config, total_env_steps=400, test_interval=200, out_dir=tmp_path, eval_domains=("in_domain", "ood1")
    )
    try:
        devices = algo._on_learners(lambda learner: str(next(learner.module[AGENT_MODULE].parameters()).device))
        assert devices == ["cuda:0"]
        assert len(rows) == 3 and rows[-1]["env_steps"] >= 400
    finally:
        algo.stop()
    res = evaluate(tmp_path / CHECKPOINT_DIR, "spread", "ood1", episodes=2, seed=0)
    assert len(res.returns) == 2


@needs_cuda
@pytest.mark.slow
def test_benchmark_trial_gets_the_gpu(ray_session: None, tmp_path: Path) -> None:
    """A one-run benchmark with ``num_gpus_per_learner=1``: the trial is placed with the GPU and finishes."""
    import json

    from test_benchmark import TINY_PLAN

    import rllib_ff.benchmark as bm

    plan = bm.parse_plan({**TINY_PLAN, "name": "gpu", "envs": ["spread"], "methods": ["qmix_mlp"]})
    bench = bm.run_benchmark(plan, tmp_path, num_gpus_per_learner=1, log=lambda line: None)
    record = json.loads((bm.run_dir(bench, "spread", "qmix_mlp", 0) / bm.TRIAL_RECORD).read_text())
    assert record["num_gpus_per_learner"] == 1 and record["trained"]
    assert (bench / bm.RESULTS_CSV).is_file()
