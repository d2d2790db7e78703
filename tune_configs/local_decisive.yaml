# local.yaml, decided by the study itself: it starts with local.yaml's 3 replicates (by
# rotation: base, member_0 and member_1 take turns, K = 2) and then adds 2 replicates a round,
# each acting with a newly trained regularised agent (its ensemble: the 2 agents trained just
# before it) and its own unregularised agent (Table 2), until every claim of the paper is
# decided (supported, refuted or equivalent within report.equivalence's margins), 10
# replicates are reached, or training has taken 12 agent-hours. Every look spends part of the
# family's 5% (O'Brien-Fleming-type alpha spending with Holm over the claims: the report's
# "The looks" section). Everything else is local.yaml's, the study's name too: it is the local
# study continued, in a storage of its own. To reuse a finished `make study`'s first round
# (its agents, fits and rows are this config's), copy results/local to results/decisive/local
# and run `hilq run tune_configs/local_decisive.yaml --rerun-from thresholds` (the replicates
# section changes the thresholds stage's view, not the training's or the fits').
study: local
storage: results/decisive
methods: [random, ensemble, epinet, entropy]
seeds: {epinet_data: 100000, validation: 500000, test: 3000000, test_role: confirmatory}
train:
  members: 2
  unregularized: 3              # every replicate its own, later rounds' too
  env_steps: 300000
  max_seq_len: 8
  num_envs_per_env_runner: 32
  checkpoint_every: 20
  compute_dtype: auto
  ppo:
    lr: 5.0e-4
    lr_final: 5.0e-5
    entropy_coeff: 0.12
    entropy_coeff_final: 0.0
    num_epochs: 4
    minibatch_size: 256
epinet: {data_steps: 20000, epochs: 50}
thresholds:
  episodes: 200
  rule: lcb
  random_matches: epinet
  grids: {ensemble: auto, epinet: auto, entropy: auto}
replicates:
  mode: rotation
  ensemble_with_actor: true
  until_decided: {start: 3, step: 2, max: 10, max_agent_hours: 12}
evaluation: {episodes: 1000}
report: {bootstrap: 2000}
