"""End to end QMIX: the two-step game, checkpoints (save -> restore -> evaluate / resume), OOD
evaluation of the agent module alone, and ``scripts/evaluate.py``.

- The QMIX paper's two-step game (``rllib_ff.examples.TwoStepGame``): with uniform exploration
  (epsilon held at 1), QMIX's greedy policy finds the optimum 8 and VDN's settles for 7 (its
  additive fit values state 2B at about 6.5). Both held on seeds 0-9 while tuning; the test
  runs seed 0.
- A small QMIX run on ``"mpev2/spread"`` (2 iterations, one remote env runner) is saved once
  per module; the tests restore it and evaluate it in several ways.

Two restore bugs found here stay pinned: target-network updates must go on after a restore, and
the env runners must hold the restored weights right after ``from_checkpoint``.

The ray tests are ``slow`` (the whole module: about 30 s on 2 busy CPUs).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before ray starts its worker processes

import mpev2
import torch
from conftest import TINY_OVERRIDES, load_script
from ray.rllib.algorithms.algorithm import Algorithm
from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME

import rllib_ff
from rllib_ff import QMIX, QMIXConfig
from rllib_ff.contract import inspect_env
from rllib_ff.examples import TwoStepGame
from rllib_ff.examples.coop_env import OPTIMAL_RETURN, PAYOFF_2B, REWARD_2A
from rllib_ff.experiment import build_config
from rllib_ff.qmix.constants import AGENT_MODULE, EPSILON, NUM_TARGET_UPDATES
from rllib_ff.qmix.qmix import TEAM_RETURNS, piecewise_linear
from rllib_ff.rollout import EVAL_SEED_OFFSET, RecurrentModulePolicy, run_episodes
from rllib_ff.run_folder import save_checkpoint

NUM_CPUS = 2
SEED = 0

# ---------------------------------------------------------------------- the two-step game
#: 200 iterations x 8 episodes x 2 steps = 3200 env steps (about 5 s per run).
TWO_STEP_ITERATIONS = 200
TWO_STEP_TRAINING = {
    # Uniform exploration: the replay holds every joint action of state 2B equally often.
    "epsilon": [[0, 1.0]],
    "lr": 5e-3,
    "train_batch_size": 32,
    "num_updates_per_iteration": 1,
    "target_network_update_freq": 40,  # episodes (5 iterations)
    "replay_buffer_config": {"capacity": 500},
    "rnn_input_dim": 32,
    "rnn_hidden_dim": 32,
    "mixing_embed_dim": 8,
    "hypernet_embed_dim": 32,
}

# ---------------------------------------------------------------------- the spread checkpoint
SPREAD = "spread"
ITERATIONS = 2
EVAL_SEED = 123
EVAL_EPISODES = 3
SPREAD_OVERRIDES = {
    **TINY_OVERRIDES,
    "target_network_update_freq": 2,  # episodes: a target update in every iteration
}


def eval_returns(algo: Any, **kwargs: Any) -> list[float]:
    return list(algo.evaluate(**kwargs)[ENV_RUNNER_RESULTS][TEAM_RETURNS])


def steps_lifetime(result: dict[str, Any]) -> int:
    return int(result[ENV_RUNNER_RESULTS][NUM_ENV_STEPS_SAMPLED_LIFETIME])


def agent_weights(module: Any) -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(np.asarray(v)).clone() for k, v in module.state_dict().items()}


# ====================================================================== (a) the two-step game
def play(env: TwoStepGame, a0: tuple[int, int], a1: tuple[int, int]) -> tuple[float, list[Any]]:
    outs = [env.reset(seed=0)]
    for t in range(2):
        outs.append(env.step({"agent_0": a0[t], "agent_1": a1[t]}))
    return outs[-1][4]["agent_0"]["team_return"], outs


def test_two_step_game_follows_contract_and_pays_the_matrix() -> None:
    env = TwoStepGame()
    info = inspect_env(env)
    assert info.agent_ids == ("agent_0", "agent_1")
    assert info.type_caps == (2, 1) and info.n_train == (2, 1) and info.n_actions == 2
    assert info.type_names == ("agent", "state")
    for first in (0, 1):
        for b0 in (0, 1):
            for b1 in (0, 1):
                ret, outs = play(env, (first, b0), (1 - first, b1))
                assert ret == (REWARD_2A if first == 0 else PAYOFF_2B[b0][b1])
                for obs in [o[0] for o in outs]:
                    assert set(obs) == {"agent_0", "agent_1"}
                    assert all(env.observation_spaces[a].contains(o) for a, o in obs.items())
                _, _, terms, truncs, _ = outs[-1]
                assert terms["__all__"] and not truncs["__all__"] and not env.agents
                # The game state shows in the state row; each agent sees its own row first.
                last = outs[-1][0]
                assert last["agent_0"]["state"][2, 4 + (1 if first == 0 else 2)] == 1.0
                assert last["agent_1"]["entities"][0, 3] == 1.0 and last["agent_1"]["entities"][1, 2] == 1.0
                assert last["agent_1"]["last_action"].tolist() == [1.0 - b1, float(b1)]
    assert max(play(env, (a, b), (c, d))[0] for a in (0, 1) for b in (0, 1) for c in (0, 1) for d in (0, 1)) == 8
    with pytest.raises(ValueError, match="unknown key"):
        TwoStepGame({"payoff": 1})
    with pytest.raises(ValueError, match=r"'domain'='ood3' is not allowed; allowed: \['in_domain', 'swapped'\]"):
        TwoStepGame({"domain": "ood3"})
    # The swapped domain: agent 0's first choice leads to the other state.
    swapped = TwoStepGame({"domain": "swapped"})
    assert play(swapped, (0, 1), (0, 1))[0] == 8 and play(swapped, (1, 1), (0, 1))[0] == REWARD_2A
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"agent_0": 0, "agent_1": 0})


class _NoTeamReturnGame(TwoStepGame):
    def step(self, action_dict: Any) -> tuple[dict, dict, dict, dict, dict]:
        obs, rewards, terms, truncs, _ = super().step(action_dict)
        return obs, rewards, terms, truncs, {aid: {} for aid in obs}


def test_run_episodes_on_a_custom_env() -> None:
    module = QMIXConfig().environment(TwoStepGame).get_multi_rl_module_spec(inference_only=True).build()[AGENT_MODULE]
    policy = RecurrentModulePolicy(module)
    returns = run_episodes(policy, TwoStepGame(), episodes=2, seed=0)
    assert len(returns) == 2 and all(r in (0.0, 1.0, REWARD_2A, OPTIMAL_RETURN) for r in returns)
    with pytest.raises(ValueError, match="'team_return'"):
        run_episodes(policy, _NoTeamReturnGame(), episodes=1, seed=0)


def train_two_step(mixer: str, seed: int = SEED) -> list[float]:
    config = (
        QMIXConfig()
        .environment(TwoStepGame)
        .env_runners(num_env_runners=0, num_envs_per_env_runner=8)
        .training(mixer=mixer, **TWO_STEP_TRAINING)
        .evaluation(evaluation_duration=2)
        .debugging(seed=seed)
    )
    algo = config.build_algo()
    try:
        for _ in range(TWO_STEP_ITERATIONS):
            result = algo.train()
        assert result[EPSILON] == 1.0
        return eval_returns(algo)
    finally:
        algo.stop()


@pytest.mark.slow
def test_qmix_finds_the_two_step_optimum(ray_session: None) -> None:
    assert train_two_step("qmix") == [OPTIMAL_RETURN] * 2


@pytest.mark.slow
def test_evaluate_a_contract_env_in_and_out_of_domain(ray_session: None, tmp_path: Path) -> None:
    """rllib_ff.evaluate on a user env (the example, not MPEv2): in-domain (None: the training env
    and config) and out of domain (a domain name, or the same as env-config entries), from the live
    algorithm and from its checkpoint, with the same returns and labels; the team that learned to
    go to 2B lands in 2A when agent 0's choice is swapped."""
    from rllib_ff.run_folder import save_checkpoint

    config = (
        QMIXConfig()
        .environment(TwoStepGame)
        .env_runners(num_env_runners=0, num_envs_per_env_runner=8)
        .training(mixer="qmix", **TWO_STEP_TRAINING)
        .evaluation(evaluation_duration=2)
        .debugging(seed=SEED)
    )
    algo = config.build_algo()
    try:
        for _ in range(TWO_STEP_ITERATIONS):
            algo.train()
        live = {d: rllib_ff.evaluate(algo, None, d, episodes=2) for d in (None, "swapped")}
        checkpoint = save_checkpoint(algo, tmp_path / "checkpoint")
    finally:
        algo.stop()
    assert live[None].returns == [OPTIMAL_RETURN] * 2 and live["swapped"].returns == [REWARD_2A] * 2
    assert (live[None].env, live[None].domain, live["swapped"].domain) == ("TwoStepGame", "training", "swapped")
    assert live[None].seed == SEED + EVAL_SEED_OFFSET
    saved = {
        None: rllib_ff.evaluate(checkpoint, None, None, episodes=2),
        "swapped": rllib_ff.evaluate(checkpoint, TwoStepGame, {"domain": "swapped"}, episodes=2),
    }
    for domain, res in saved.items():
        assert res.returns == live[domain].returns and res.seed == live[domain].seed, domain
    assert saved["swapped"].domain == "domain=swapped"
    with pytest.raises(ValueError, match="allowed: a domain name"):
        rllib_ff.evaluate(checkpoint, None, 3, episodes=1)
    with pytest.raises(ValueError, match=r"allowed: \['in_domain', 'swapped'\]"):
        rllib_ff.evaluate(checkpoint, TwoStepGame, "ood3", episodes=1)


@pytest.mark.slow
def test_vdn_settles_for_the_safe_state(ray_session: None) -> None:
    # Additive decomposition: VDN values 2B at about 6.5 < 7 under uniform exploration.
    assert train_two_step("vdn") == [REWARD_2A] * 2


@pytest.mark.slow
def test_train_results_have_rllibs_layout_and_its_episode_return(ray_session: None) -> None:
    """``evaluation_interval=1``: the greedy evaluation at ``result["evaluation"]["env_runners"]``, as
    RLlib's algorithms put it (it used to be nested twice); RLlib's training-side
    ``episode_return_mean`` sums each agent's return, so with the game's two agents present at every
    step it is twice the team return of the same episodes."""
    config = (
        QMIXConfig()
        .environment(TwoStepGame)
        .env_runners(num_env_runners=0, num_envs_per_env_runner=4)
        .training(**{**TWO_STEP_TRAINING, "train_batch_size": 4})
        .evaluation(evaluation_interval=1, evaluation_duration=2)
        .debugging(seed=SEED)
    )
    algo = config.build_algo()
    try:
        result = algo.train()
    finally:
        algo.stop()
    ev = result["evaluation"][ENV_RUNNER_RESULTS]
    assert "evaluation" not in result["evaluation"]
    assert ev["num_episodes"] == len(ev[TEAM_RETURNS]) == 2
    assert ev["team_return_mean"] == ev["episode_return_mean"] == np.mean(ev[TEAM_RETURNS])
    assert result[ENV_RUNNER_RESULTS]["episode_return_mean"] == pytest.approx(2 * result["team_return_mean"])


# ====================================================================== the spread checkpoint
@pytest.fixture(scope="module")
def spread_run(ray_session: None, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Train 2 iterations, evaluate with a fixed seed, save; the algorithm is stopped afterwards."""
    config = build_config(SPREAD, "qmix_mlp", seed=SEED, overrides=SPREAD_OVERRIDES, num_env_runners=1)
    config.evaluation(evaluation_duration=EVAL_EPISODES)
    algo = config.build_algo()
    try:
        for _ in range(ITERATIONS):
            result = algo.train()
        path = tmp_path_factory.mktemp("spread") / "checkpoint"
        returns = eval_returns(algo, seed=EVAL_SEED)
        eval_env = algo.evaluation_env_factory()()
        run = {
            "path": path,
            "returns": returns,
            # One seed convention: both default to the training seed + 10000.
            "default_returns": eval_returns(algo),
            "live": rllib_ff.evaluate(algo, SPREAD, "in_domain", episodes=EVAL_EPISODES),
            "iteration": algo.iteration,
            "result": result,
            "eval_env": eval_env,
            "config": config,
            "learner_weights": algo._on_learners(lambda learner: agent_weights(learner.module[AGENT_MODULE]))[0],
        }
        algo.save_to_path(str(path))
        # The scripts pass relative output dirs: save_checkpoint must accept them.
        rel_root = tmp_path_factory.mktemp("relative")
        cwd = os.getcwd()
        os.chdir(rel_root)
        try:
            save_checkpoint(algo, Path("out") / "checkpoint")
        finally:
            os.chdir(cwd)
        run["relative_path"] = rel_root / "out" / "checkpoint"
        return run
    finally:
        algo.stop()


@pytest.fixture(scope="module")
def resumed(spread_run: dict[str, Any]) -> dict[str, Any]:
    """``Algorithm.from_checkpoint``: what it holds right after the restore, then one more ``train()``."""
    algo = Algorithm.from_checkpoint(str(spread_run["path"]))
    try:
        out: dict[str, Any] = {
            "type": type(algo),
            "iteration": algo.iteration,
            "epsilon": algo.current_epsilon(),
            "returns": eval_returns(algo, seed=EVAL_SEED),
            "learner_weights": algo._on_learners(lambda learner: agent_weights(learner.module[AGENT_MODULE]))[0],
            # Only importable names inside: the lambda runs on the remote env runner.
            "runner_weights": {
                k: torch.as_tensor(np.array(v))
                for k, v in algo.env_runner_group.foreach_env_runner(
                    lambda runner: runner.module[AGENT_MODULE].get_state(), local_env_runner=False
                )[0].items()
            },
        }
        out["result"] = algo.train()
        return out
    finally:
        algo.stop()


# ---------------------------------------------------------------------- (b) save -> restore -> evaluate
@pytest.mark.slow
def test_spread_run_trained_and_evaluated(spread_run: dict[str, Any]) -> None:
    result = spread_run["result"]
    assert spread_run["iteration"] == result["training_iteration"] == ITERATIONS
    # 2 envs x one 100-step spread episode per iteration.
    assert steps_lifetime(result) == ITERATIONS * 2 * 100
    assert result[NUM_TARGET_UPDATES] == ITERATIONS
    returns = spread_run["returns"]
    assert len(returns) == EVAL_EPISODES and all(math.isfinite(r) for r in returns)
    assert len(set(returns)) == EVAL_EPISODES  # the seeds differ per episode


@pytest.mark.slow
def test_restored_algorithm_evaluates_identically(spread_run: dict[str, Any], resumed: dict[str, Any]) -> None:
    assert issubclass(resumed["type"], QMIX)
    for name, w in spread_run["learner_weights"].items():
        assert torch.equal(resumed["learner_weights"][name], w), name
    assert resumed["returns"] == spread_run["returns"]


@pytest.mark.slow
def test_agent_module_alone_evaluates_like_the_algorithm(spread_run: dict[str, Any]) -> None:
    # Same env settings: the config's env_config + the evaluation window, as rllib_ff.evaluate builds.
    env_config = rllib_ff.evaluation.mpev2_eval_env_config(spread_run["path"], SPREAD, "in_domain")
    assert env_config == {"env": SPREAD, "domain": "in_domain", "evaluation": True}
    assert spread_run["config"].env_config == {"domain": "in_domain"}
    ours, theirs = spread_run["eval_env"].par_env, mpev2.MPEv2Env(env_config).par_env
    for attr in ("env_name", "evaluation", "capacity", "observation_spaces", "action_spaces"):
        assert getattr(ours, attr) == getattr(theirs, attr), attr
    assert ours.domain.name == theirs.domain.name == "in_domain"
    res = rllib_ff.evaluate(spread_run["path"], SPREAD, "in_domain", episodes=EVAL_EPISODES, seed=EVAL_SEED)
    assert res.returns == spread_run["returns"]
    assert (res.env, res.domain, res.seed) == (SPREAD, "in_domain", EVAL_SEED)


@pytest.mark.slow
def test_evaluate_takes_the_live_algorithm_and_its_default_seeds(spread_run: dict[str, Any]) -> None:
    live = spread_run["live"]
    assert live.returns == spread_run["default_returns"]  # rllib_ff.evaluate(algo) == algo.evaluate()
    assert live.seed == SEED + 10_000 and live.returns != spread_run["returns"]
    from_checkpoint = rllib_ff.evaluate(spread_run["path"], SPREAD, "in_domain", episodes=EVAL_EPISODES)
    assert from_checkpoint.returns == live.returns and from_checkpoint.seed == live.seed


@pytest.mark.slow
def test_relative_checkpoint_path_saves_and_evaluates(spread_run: dict[str, Any], monkeypatch) -> None:
    monkeypatch.chdir(spread_run["relative_path"].parents[1])
    res = rllib_ff.evaluate(Path("out") / "checkpoint", SPREAD, "in_domain", episodes=EVAL_EPISODES, seed=EVAL_SEED)
    assert res.returns == spread_run["returns"]


# ---------------------------------------------------------------------- (c) resume training
@pytest.mark.slow
def test_restored_algorithm_continues_training(spread_run: dict[str, Any], resumed: dict[str, Any]) -> None:
    saved_steps = steps_lifetime(spread_run["result"])
    assert resumed["iteration"] == spread_run["iteration"] == ITERATIONS
    config = spread_run["config"]
    assert resumed["epsilon"] == piecewise_linear(config.epsilon, saved_steps) < 1.0
    result = resumed["result"]
    assert result["training_iteration"] == ITERATIONS + 1
    assert steps_lifetime(result) == saved_steps + 2 * 100
    assert result[EPSILON] == piecewise_linear(config.epsilon, saved_steps + 2 * 100)


@pytest.mark.slow
def test_restored_algorithm_keeps_updating_target_networks(spread_run: dict[str, Any], resumed: dict[str, Any]) -> None:
    assert resumed["result"][NUM_TARGET_UPDATES] == spread_run["result"][NUM_TARGET_UPDATES] + 1


@pytest.mark.slow
def test_restored_env_runners_get_the_saved_weights(resumed: dict[str, Any]) -> None:
    assert resumed["runner_weights"]
    stale = [k for k, w in resumed["runner_weights"].items() if not torch.equal(w, resumed["learner_weights"][k])]
    assert not stale, stale


# ---------------------------------------------------------------------- (d) OOD and errors
@pytest.mark.slow
@pytest.mark.parametrize("domain", ["ood1", "ood2"])
def test_evaluate_ood_with_in_domain_checkpoint(spread_run: dict[str, Any], domain: str) -> None:
    res = rllib_ff.evaluate(spread_run["path"], SPREAD, domain, episodes=2, seed=EVAL_SEED)
    assert res.domain == domain and len(res.returns) == 2
    assert all(math.isfinite(r) for r in res.returns)
    again = rllib_ff.evaluate(spread_run["path"], SPREAD, domain, episodes=2, seed=EVAL_SEED)
    assert again.returns == res.returns


def test_evaluate_bad_checkpoint_path(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="rllib_ff checkpoint"):
        rllib_ff.evaluate(tmp_path / "nope", SPREAD, "in_domain", episodes=1)


@pytest.mark.slow
def test_evaluate_refuses_another_env_or_domain(spread_run: dict[str, Any]) -> None:
    # spread and tag observations have the same shapes: without the check this runs and means nothing.
    with pytest.raises(ValueError, match=r"trained on MPEv2 env 'spread', not 'tag'"):
        rllib_ff.evaluate(spread_run["path"], "tag", "in_domain", episodes=1)
    with pytest.raises(ValueError, match=r"Unknown domain 'ood3'.*allowed"):
        rllib_ff.evaluate(spread_run["path"], SPREAD, "ood3", episodes=1)


@pytest.mark.slow
def test_evaluate_refuses_an_incomplete_or_unreadable_checkpoint(
    spread_run: dict[str, Any], tmp_path: Path, evaluate_script: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    """Without its config a checkpoint's env and FlickerFusion setting are unknown: refuse, naming the file."""
    config_file = "class_and_ctor_args.pkl"
    weights = Path("learner_group", "learner", "rl_module", AGENT_MODULE, "module_state.pkl")
    cases = {
        "config missing": (lambda c: (c / config_file).unlink(), rf"{config_file} is missing"),
        "config garbage": (lambda c: (c / config_file).write_bytes(b"\x80garbage"), rf"{config_file} cannot be read"),
        "weights truncated": (
            lambda c: (c / weights).write_bytes((c / weights).read_bytes()[:100]),
            r"the agent module in .*agent cannot be read",
        ),
        "weights random": (
            lambda c: (c / weights).write_bytes(np.random.default_rng(0).bytes(4096)),
            r"the agent module in .*agent cannot be read",
        ),
    }
    for name, (damage, words) in cases.items():
        ckpt = tmp_path / name.replace(" ", "_") / "checkpoint"
        shutil.copytree(spread_run["path"], ckpt)
        damage(ckpt)
        with pytest.raises(ValueError, match=words):
            rllib_ff.evaluate(ckpt, SPREAD, "in_domain", episodes=1)
        with pytest.raises(SystemExit) as info:
            evaluate_script.main(["--checkpoint", str(ckpt), "--env", SPREAD, "--episodes", "1"])
        assert info.value.code == 2
        err = capsys.readouterr().err
        assert "--checkpoint" in err and re.search(words, err), (name, err[-500:])


# ---------------------------------------------------------------------- scripts/evaluate.py
@pytest.fixture(scope="module")
def evaluate_script() -> Any:
    return load_script("evaluate", register=True)


@pytest.mark.slow
def test_evaluate_script_writes_json(
    spread_run: dict[str, Any], evaluate_script: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sub" / "results.json"
    argv = ["--checkpoint", str(spread_run["path"]), "--env", SPREAD, "--domains", "in_domain,ood1,ood2"]
    argv += ["--episodes", str(EVAL_EPISODES), "--seed", str(EVAL_SEED), "--out", str(out)]
    assert evaluate_script.main(argv) == 0
    data = json.loads(out.read_text())
    assert [p.name for p in out.parent.iterdir()] == ["results.json"]  # no temp file left
    assert (data["env"], data["episodes"], data["seed"]) == (SPREAD, EVAL_EPISODES, EVAL_SEED)
    assert list(data["results"]) == ["in_domain", "ood1", "ood2"]
    assert data["results"]["in_domain"]["team_returns"] == spread_run["returns"]
    for summary in data["results"].values():
        returns = summary["team_returns"]
        assert summary["episodes"] == len(returns) == EVAL_EPISODES
        assert summary["team_return_mean"] == pytest.approx(np.mean(returns))
        assert summary["team_return_std"] == pytest.approx(np.std(returns))
        assert (summary["team_return_min"], summary["team_return_max"]) == (min(returns), max(returns))
    table = capsys.readouterr().out
    assert "domain" in table and "mean +- std" in table
    for domain, summary in data["results"].items():
        assert f"{summary['team_return_mean']:.2f} +- {summary['team_return_std']:.2f}" in table, domain


@pytest.mark.slow
def test_evaluate_script_vs_random(spread_run: dict[str, Any], evaluate_script: Any, tmp_path: Path) -> None:
    """``--vs-random``: the random team on the same episodes, and the paired difference from both."""
    out = tmp_path / "r.json"
    argv = ["--checkpoint", str(spread_run["path"]), "--env", SPREAD, "--domains", "in_domain,ood1"]
    argv += ["--episodes", str(EVAL_EPISODES), "--seed", str(EVAL_SEED), "--out", str(out), "--vs-random"]
    assert evaluate_script.main(argv) == 0
    data = json.loads(out.read_text())
    assert data["results"]["in_domain"]["team_returns"] == spread_run["returns"]  # the team's own, unchanged
    for domain, summary in data["results"].items():
        rand = rllib_ff.evaluation.evaluate_random(
            spread_run["path"], SPREAD, domain, episodes=EVAL_EPISODES, seed=EVAL_SEED
        )
        assert summary["random"]["team_returns"] == rand.returns  # reproducible from the seed
        diffs = np.subtract(summary["team_returns"], rand.returns)
        assert summary["vs_random"]["mean"] == pytest.approx(diffs.mean())
        assert summary["vs_random"]["wins"] == int((diffs > 0).sum())


@pytest.mark.parametrize(
    "domains, words",
    [("in_domain,ood3", ["'ood3'", "in_domain,ood1,ood2"]), ("ood1,ood1", ["twice"]), (",", ["no domain"])],
)
def test_evaluate_script_rejects_bad_domains(
    evaluate_script: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str], domains: str, words: list[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        evaluate_script.main(["--checkpoint", str(tmp_path), "--env", SPREAD, "--domains", domains])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--domains" in err and all(w in err for w in words), err


def test_evaluate_script_rejects_bad_checkpoint(
    evaluate_script: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit):
        evaluate_script.main(["--checkpoint", str(tmp_path / "nope"), "--env", SPREAD, "--out", str(tmp_path / "r")])
    assert "rllib_ff checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_render_script_renders_trained_team(spread_run: dict[str, Any], tmp_path: Path, suffix: str) -> None:
    """``scripts/render.py --checkpoint ... --domain ood1 --out x.mp4|gif``: one frame per step of an OOD1 episode."""
    import imageio.v3 as iio

    module = load_script("render")
    out = tmp_path / f"team{suffix}"
    argv = ["--checkpoint", str(spread_run["path"]), "--env", SPREAD, "--domain", "ood1", "--out", str(out)]
    assert module.main(argv) == 0
    frames = iio.imread(out, index=None)
    spread_t_max = 100  # MPEv2 Spread episodes are 100 steps
    assert frames.shape[0] == spread_t_max + 1 and frames.shape[-1] == 3  # reset frame + one per step
    assert frames.std() > 0
    assert [p.name for p in tmp_path.iterdir()] == [out.name]  # written atomically: no temp file left


@pytest.mark.slow
def test_evaluate_script_dropout_choices(spread_run: dict[str, Any], evaluate_script: Any, tmp_path: Path) -> None:
    """``--dropout``: ``none`` equals the default for a plain QMIX checkpoint; the others run and are recorded."""
    base = ["--checkpoint", str(spread_run["path"]), "--env", SPREAD, "--domains", "in_domain,ood1"]
    base += ["--episodes", str(EVAL_EPISODES), "--seed", str(EVAL_SEED)]
    results = {}
    for dropout in ("auto", "none", "domain_aware", "train"):
        out = tmp_path / f"{dropout}.json"
        assert evaluate_script.main([*base, "--dropout", dropout, "--out", str(out)]) == 0
        data = json.loads(out.read_text())
        assert data["dropout"] == dropout
        results[dropout] = {d: r["team_returns"] for d, r in data["results"].items()}
    assert results["none"] == results["auto"]
    assert results["auto"]["in_domain"] == spread_run["returns"]
    # In-domain nothing exceeds N_train, so the domain-aware rule drops nothing.
    assert results["domain_aware"]["in_domain"] == results["none"]["in_domain"]
    with pytest.raises(SystemExit):
        evaluate_script.main([*base, "--dropout", "sometimes"])
