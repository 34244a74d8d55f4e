# The absent-agent A/B on Tag (results/reference/README.md): as plans/reference_tag.yaml's runs,
# with the reference's QMIX-MLP rule for absent agent slots (every slot unrolled from step 0 on zero
# observations and mixed at every step; rllib_ff/modules/absent_agents.py). Compare with that plan's
# runs of the same method and seed.
#   python scripts/benchmark.py plans/reference_tag_absent.yaml --out results
name: reference_tag_absent  # names the output folder <out>/reference_tag_absent/
envs: [tag]  # the cell where our FF-MLP was furthest from the paper
methods: [qmix_mlp, ff_mlp]  # the reference's QMIX-MLP rule, on its own method and on FF-MLP
seeds: [1, 2]  # the seeds of plans/reference_tag.yaml
budget: {total_env_steps: 1000000, test_interval: 50000, test_episodes: 10}  # the same as plans/reference_tag.yaml
eval: {episodes: 30, seed: 50000}  # the same as plans/reference_tag.yaml
overrides: {absent_agents: reference}  # the only difference: the reference's absent-agent rule (now the MLP default; explicit, so the plan means what it ran)
