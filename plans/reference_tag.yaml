# Ours beside the authors' code on Tag (results/reference/README.md): QMIX-MLP and FF-MLP trained
# in-domain for 1M env steps at the per-(env, method) defaults (the reference's values) but with
# absent agents masked, the same budget as the reference runs, 2 training seeds each; final greedy
# evaluation 30 episodes per domain. plans/reference_tag_absent.yaml is the same with the default rule.
#   python scripts/benchmark.py plans/reference_tag.yaml --out results
# Resumable: a finished run is skipped, a killed run restarts from its start.
name: reference_tag  # names the output folder <out>/reference_tag/
envs: [tag]  # the cell where our FF-MLP was furthest from the paper
methods: [qmix_mlp, ff_mlp]  # the reference's tag/qmix and tag/qmix_dropout
seeds: [1, 2]  # training seeds (the reference runs use seeds 1 and 2 too)
budget: {total_env_steps: 1000000, test_interval: 50000, test_episodes: 10}  # 1M as the reference runs; test_* = curve points
eval: {episodes: 30, seed: 50000}  # final greedy evaluation: 30 episodes per domain, reset seeds 50000.. (disjoint from training)
overrides: {absent_agents: masked}  # the A/B's other arm (the default until the A/B chose "reference" for the MLP backbone)
