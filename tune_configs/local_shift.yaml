# local.yaml tested under shift: the same agents, fits and taus (its train, fit and thresholds
# sections are local.yaml's, so a local study's train/, fit/ and thresholds/ folders can be
# copied in and only the evaluation and report run), every test arm also played on the same
# test seeds in two shifted rooms the agents never trained in:
#   - more_lava: four lava tiles instead of two (the agent's view holds hazards it rarely saw);
#   - larger_room: a 9x9 room instead of 7x7 (longer paths, cells it never visited).
# The taus stay those chosen on training's validation episodes: a deployed agent does not know
# the shift is coming. The report opens with the paper's claims by condition.
study: local_shift
storage: results
methods: [random, ensemble, epinet, entropy]
# Test seeds: a confirmatory range that no method, rule or config was chosen on (README
# "Development and confirmation"); 1000000-1004999 were looked at while HILQ was developed.
seeds: {epinet_data: 100000, validation: 500000, test: 3000000, test_role: confirmatory}
train:
  members: 2
  unregularized: 3              # Table 2 per replicate (each of the 3 has its own)
  env_steps: 300000
  max_seq_len: 8
  num_envs_per_env_runner: 32
  checkpoint_every: 20
  compute_dtype: auto           # bf16 matmuls where the CPU has AMX/AVX512-BF16 (~1.5x faster), else fp32
  ppo:
    lr: 5.0e-4
    lr_final: 5.0e-5
    entropy_coeff: 0.12          # decays to 0; measured against 0.03-0.08 in benchmarks/sweeps/learning.yaml
    entropy_coeff_final: 0.0
    num_epochs: 4
    minibatch_size: 256
epinet: {data_steps: 20000, epochs: 50}
thresholds:
  episodes: 200
  rule: lcb
  random_matches: epinet
  # Score scales move with the agents (and K): the paper's 0.49 (ensemble) was 2-3 on one set
  # of agents trained here and 6-8 on the next. `auto` runs a pilot (agent alone) on the same
  # validation episodes and spans the 0.2-0.4 queries/episode band from those scores.
  grids: {ensemble: auto, epinet: auto, entropy: auto}
replicates: {count: 3, mode: rotation, ensemble_with_actor: true}
evaluation:
  episodes: 1000
  conditions:
    more_lava: {env_kwargs: {n_lava: 4}}
    larger_room: {env_kwargs: {size: 9}}
report: {bootstrap: 2000}
