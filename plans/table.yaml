# The paper's Table 1, MLP backbone: every MPEv2 env x {qmix_mlp, ff_mlp} x 3 training seeds, 1M env
# steps each (36 runs; 15-60 min per run on 2 CPUs), every hyperparameter from tune_configs/defaults/
# (the reference's values; nothing tuned for one method).
#   python scripts/benchmark.py plans/table.yaml --out results
# Resumable: a finished run is skipped, a killed run restarts from its start. Results are committed
# under results/table/ (see its README.md). Schema: rllib_ff/benchmark/__init__.py.
name: table  # names the output folder <out>/table/
envs: [spread, tag, adversary, guard, repel, hunt]  # all six; each trained in-domain, evaluated on OOD1 and OOD2
methods: [qmix_mlp, ff_mlp]  # the backbone and FlickerFusion on it: the only difference is the dropout
seeds: [0, 1, 2]  # training seeds (fixed, never changed)
budget: {total_env_steps: 1000000, test_interval: 50000, test_episodes: 10}  # equal for every run; test_* = curve points
eval: {episodes: 30, seed: 50000}  # final greedy evaluation: 30 episodes per domain, reset seeds 50000.. (disjoint from training)
overrides: {}  # none: both methods run the per-(env, method) defaults unchanged
