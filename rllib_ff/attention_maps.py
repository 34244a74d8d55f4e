"""Where a trained attention agent looks: its attention weights over the entities, mid-episode.

:func:`attention_snapshot` runs one greedy episode of a checkpoint (the loop, loading and
FlickerFusion dropout of ``rllib_ff.evaluate``: ``rllib_ff.rollout.run_episodes`` on the
checkpoint's ``load_trained_agent``) on MPEv2 ``env`` in ``domain`` with reset seed ``seed``, and
keeps the agent module's attention weights at step ``t = t_max // 2`` (the module records them in
the same forward pass that picks the actions; ``QMIXAgentModule.record_attention``). Weights are
averaged over the heads and mapped from each agent's own rows (own row first, kept entities packed)
to the world's entity slots by their features (every observed row is a copy of its slot's state
row), so that one column is one entity for every agent. Per agent, the weights sum to 1 over the
entities it attended; an entity FlickerFusion dropped from that agent's view has weight 0 and is
flagged ``dropped``.

:func:`plot_attention` draws one agents x entities heatmap per snapshot, side by side, entity
types labelled, dropped entities hatched.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rllib_ff.qmix.refil import match_rows

#: Backbones that have attention weights to show.
ATTENTION_BACKBONES = ("attention",)


@dataclass
class AttentionSnapshot:
    """One checkpoint's attention at one step of one episode (see the module docstring)."""

    label: str
    env: str
    domain: str
    seed: int
    step: int
    #: ``[n_agents, n_entities]``: head-averaged weight of agent (row) on entity slot (column).
    weights: np.ndarray
    #: ``[n_agents, n_entities]`` bool: present in the agent's full view, hidden by FlickerFusion.
    dropped: np.ndarray
    agent_labels: list[str]
    entity_labels: list[str]
    #: ``[n_entities]`` type index of every column.
    entity_types: np.ndarray
    type_names: list[str]


def _slot_labels(caps: Sequence[int], type_names: Sequence[str]) -> tuple[list[str], list[int]]:
    labels, types = [], []
    for l, (cap, name) in enumerate(zip(caps, type_names, strict=True)):
        labels += [f"{name} {k}" for k in range(cap)]
        types += [l] * cap
    return labels, types


class _Probe:
    """The evaluation loop's obs transform, wrapped: counts the steps of the episode and, at ``step``,
    keeps the full and the seen (after dropout) observations and turns on weight recording."""

    def __init__(self, inner: Any, module: Any, step: int) -> None:
        self.inner, self.module, self.step = inner, module, step
        self.t = 0
        self.full: dict[str, np.ndarray] | None = None
        self.seen: dict[str, np.ndarray] | None = None
        self.weights: np.ndarray | None = None

    def start_episode(self) -> None:
        start = getattr(self.inner, "start_episode", None)
        if start is not None:
            start()
        self.t = 0

    def __call__(self, obs: dict[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
        if self.t == self.step + 1:  # the forward of `step` has run: keep its weights, stop recording
            self.keep_weights()
        seen = obs if self.inner is None else self.inner(obs, rng)
        if self.t == self.step:
            self.full = {k: np.array(v) for k, v in obs.items()}
            self.seen = {k: np.array(v) for k, v in seen.items()}
            self.module.record_attention(True)
        self.t += 1
        return seen

    def keep_weights(self) -> None:
        w = self.module.attention_weights()
        if w is not None and self.weights is None:
            self.weights = w.reshape(w.shape[0], *w.shape[-2:]).mean(-2).numpy()  # [n, E], heads averaged
        self.module.record_attention(False)


def method_label(checkpoint: str | os.PathLike) -> str:
    """``"<method> (<run folder>)"``: the ``rllib_ff.configs.METHODS`` entry the checkpoint's config
    matches (backbone, FlickerFusion, REFIL), or ``"custom"``."""
    from rllib_ff.checkpoints import algorithm_config
    from rllib_ff.configs import FLICKER_FUSION, METHODS

    config = algorithm_config(checkpoint)
    ff = config.get("flicker_fusion_config") or {}
    name = "custom"
    for method, values in METHODS.items():
        method_ff = values.get(FLICKER_FUSION) or {"enabled": False}
        if (
            values["backbone"] == config.get("backbone")
            and values.get("refil_lambda") == config.get("refil_lambda")
            and bool(ff.get("enabled")) == method_ff["enabled"]
            and (not method_ff["enabled"] or ff.get("mode") == method_ff["mode"])
        ):
            name = method
            break
    return f"{name} ({Path(checkpoint).resolve().parent.name})"


def attention_snapshot(
    checkpoint: str | os.PathLike, env: str, domain: str, *, seed: int = 0, label: str | None = None
) -> AttentionSnapshot:
    """The attention of ``checkpoint``'s agents at ``t = t_max // 2`` of greedy episode ``seed``.

    ``ValueError`` naming the field and its allowed values for a bad ``env`` / ``domain`` or a
    checkpoint whose agent network has no attention; ``FileNotFoundError`` for a missing checkpoint.
    """
    import mpev2
    from mpev2 import Keys
    from mpev2.scenarios import SCENARIOS

    from rllib_ff.evaluation import load_trained_agent, mpev2_eval_env_config
    from rllib_ff.rollout import RecurrentModulePolicy, run_episodes

    if env not in mpev2.ENVS:
        raise ValueError(f"env={env!r} is not allowed; allowed: {list(mpev2.ENVS)}")
    if domain not in mpev2.DOMAINS:
        raise ValueError(f"domain={domain!r} is not allowed; allowed: {list(mpev2.DOMAINS)}")
    if not Path(checkpoint).is_dir():
        raise FileNotFoundError(f"checkpoint {str(checkpoint)!r} does not exist (a folder saved by scripts/train.py)")
    agent = load_trained_agent(checkpoint)
    module = agent.module
    backbone = getattr(module, "backbone", None)
    if backbone not in ATTENTION_BACKBONES:
        raise ValueError(
            f"checkpoint {str(checkpoint)!r}: its agent network has backbone={backbone!r}, which has no attention "
            f"weights; allowed: {list(ATTENTION_BACKBONES)} (methods qmix_attention, ff_attention, refil, ...)"
        )
    env_config = mpev2_eval_env_config(agent, env, domain)
    step = SCENARIOS[env].t_max // 2
    rollout_env = mpev2.MPEv2Env(env_config)
    spec = agent.flicker_fusion
    probe = _Probe(None if spec is None else spec.obs_transform(rollout_env), module, step)
    try:
        policy = RecurrentModulePolicy(module)
        run_episodes(policy, rollout_env, episodes=1, seed=seed, obs_transform=probe)
        probe.keep_weights()
    finally:
        module.record_attention(False)
        rollout_env.close()
    if probe.full is None or probe.seen is None or probe.weights is None:
        raise ValueError(f"the episode of seed {seed} ended before step {step}; no attention to show")
    full, seen = probe.full, probe.seen
    state, state_mask = full[Keys.STATE], full[Keys.STATE_MASK]  # every agent holds the same [E, F] state
    seen_slot = match_rows(seen[Keys.ENTITIES], seen[Keys.ENTITY_MASK], state, state_mask)  # [n, E]
    full_slot = match_rows(full[Keys.ENTITIES], full[Keys.ENTITY_MASK], state, state_mask)
    n, e = seen_slot.shape
    weights = np.zeros((n, e))
    seen_any = np.zeros((n, e), bool)
    full_any = np.zeros((n, e), bool)
    for i in range(n):
        rows = seen_slot[i] >= 0
        weights[i, seen_slot[i, rows]] = probe.weights[i, rows]
        seen_any[i, seen_slot[i, rows]] = True
        full_any[i, full_slot[i, full_slot[i] >= 0]] = True
    caps = list(module.model_config["type_caps"])
    type_names = list(mpev2.ENTITY_TYPES[env])
    entity_labels, entity_types = _slot_labels(caps, type_names)
    own = full_slot[:, 0]
    return AttentionSnapshot(
        label=label if label is not None else method_label(checkpoint),
        env=env,
        domain=domain,
        seed=seed,
        step=step,
        weights=weights,
        dropped=full_any & ~seen_any,
        agent_labels=[entity_labels[k] for k in own],
        entity_labels=entity_labels,
        entity_types=np.asarray(entity_types),
        type_names=type_names,
    )


def plot_attention(snapshots: Sequence[AttentionSnapshot], path: str | os.PathLike) -> Path:
    """One agents x entities heatmap per snapshot, side by side; returns the written path.

    Columns: the entities present in any snapshot's step (world slots, labelled by type); dropped
    entities hatched; one shared colour scale from 0 to the largest weight.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = np.zeros(len(snapshots[0].entity_labels), bool)
    for s in snapshots:
        shown |= (s.weights > 0).any(0) | s.dropped.any(0)
    cols = np.flatnonzero(shown)
    vmax = max(float(s.weights[:, cols].max()) for s in snapshots) or 1.0
    fig, axes = plt.subplots(
        1,
        len(snapshots),
        figsize=(1.2 + 0.55 * len(cols) * len(snapshots), 1.6 + 0.45 * snapshots[0].weights.shape[0]),
        squeeze=False,
        constrained_layout=True,
    )
    image = None
    for ax, s in zip(axes[0], snapshots, strict=True):
        w = s.weights[:, cols]
        image = ax.imshow(w, cmap="viridis", vmin=0.0, vmax=vmax, aspect="auto")
        for i, j in zip(*np.nonzero(s.dropped[:, cols]), strict=True):
            ax.add_patch(
                plt.Rectangle(
                    (j - 0.5, i - 0.5), 1, 1, fill=True, facecolor="white", hatch="xx", edgecolor="grey", linewidth=0
                )
            )
        for i in range(w.shape[0]):
            for j in range(w.shape[1]):
                if w[i, j] > 0:
                    ax.text(
                        j,
                        i,
                        f"{w[i, j]:.2f}",
                        ha="center",
                        va="center",
                        fontsize=6,
                        color="white" if w[i, j] < 0.6 * vmax else "black",
                    )
        ax.set_xticks(range(len(cols)), [s.entity_labels[c] for c in cols], rotation=60, ha="right", fontsize=7)
        ax.set_yticks(range(w.shape[0]), s.agent_labels, fontsize=7)
        types = s.entity_types[cols]
        for j in np.flatnonzero(types[1:] != types[:-1]):
            ax.axvline(j + 0.5, color="white", linewidth=1.5)
        ax.set_title(f"{s.label}\n{s.env} {s.domain}, seed {s.seed}, t = {s.step}", fontsize=8)
        ax.set_xlabel("entity (hatched: dropped by FlickerFusion)", fontsize=7)
        ax.set_ylabel("agent (query)", fontsize=7)
    fig.colorbar(image, ax=axes[0].tolist(), shrink=0.8, label="attention weight (mean over heads)")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out
