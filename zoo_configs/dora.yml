# DORA (the paper's Table 4), rl-zoo format keyed by env id: the keys are DORA's constructor arguments, plus
# rl-zoo's n_timesteps (CQL gradient steps) and the offline dataset's folder; the offline learner's hyperparameters
# (CQL's for the paper's learner) are its learner_kwargs. rl-zoo3 reads it as it is:
#   python -m sb3_dora.zoo train --algo dora --env DoraPendulumGravity-v0 --conf-file zoo_configs/dora.yml
# The paper gives the encoder's budget (2,000,000 steps; 400,000 for Pendulum-gravity) but not the CQL stage's:
# n_timesteps is OfflineRL-Kit's CQL default (1000 epochs x 1000 steps). It does not give the distortion kernel
# width alpha nor the moving-average rate lambda either: the values below were chosen by
# benchmarks/encoder_sweep.py (see docs/results/encoder_choices.md).
DoraCheetahGravity-v0: &paper
  n_timesteps: 1000000
  policy: 'MlpPolicy'
  dataset: data/DoraCheetahGravity-v0
  beta: 0.2
  history_len: 8
  latent_dim: 2
  encoder_steps: 2000000
  encoder_batch_size: 256
  encoder_lr: !!float 3e-4
  distortion_alpha: 0.1
  ema_lambda: 0.1
  latent_std: 0.5
  actor_lr: !!float 1e-4
  critic_lr: !!float 3e-4
  ent_coef_lr: !!float 1e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  # The CQL learner's (sb3_dora.learners.CQL): its penalty's weight and temperature, and the actions it samples.
  learner_kwargs:
    cql_weight: 5.0
    cql_temperature: 1.0
    cql_n_actions: 10
  policy_kwargs:
    net_arch: [256, 256, 256]

DoraCheetahDof-v0:
  <<: *paper
  dataset: data/DoraCheetahDof-v0
  beta: 1.0

DoraCheetahTorso-v0:
  <<: *paper
  dataset: data/DoraCheetahTorso-v0
  beta: 1.0

DoraHopperGravity-v0:
  <<: *paper
  dataset: data/DoraHopperGravity-v0
  beta: 0.2

DoraWalkerGravity-v0:
  <<: *paper
  dataset: data/DoraWalkerGravity-v0
  beta: 1.0

DoraPendulumGravity-v0:
  <<: *paper
  dataset: data/DoraPendulumGravity-v0
  beta: 1.0
  encoder_steps: 400000

# Not one of the paper's settings: the pendulum whose actuator's gain changes and reverses in the tasks with
# u < 0 (nonstationary_envs), where a context has to pay. Pendulum-gravity's settings.
DoraPendulumActuator-v0:
  <<: *paper
  dataset: data/DoraPendulumActuator-v0
  beta: 1.0
  encoder_steps: 400000

# The method registry of `sb3-dora run --methods ...` (rl-zoo ignores this key: it is not an env id). Each method
# is DORA's two-stage training with these entries replacing the env's settings above (policy_kwargs merged key
# by key; `per_env: {ENV_ID: {...}}` replaces some for one env only); the encoder baselines share the contextual
# CQL stage and the evaluation, as the paper's baselines do; dora-edac changes the learner instead. The
# encoders' own constants are their constructors' defaults (the reference code's): see sb3_dora/encoders/.
# A method that names another learner takes of the settings' learner_kwargs (the CQL learner's) those its learner
# has: COMBO the cql_* entries, EDAC none of them (sb3_dora.learners.inherited_learner_kwargs).
methods:
  dora: {}
  # DORA without the debias loss (the paper's ablation, beta = 0).
  dora-nodebias:
    beta: 0.0
  # Offline ESCP: the same GRU encoder trained with ESCP's RMDM loss; z is 2-D as in ESCP.
  escp:
    policy_kwargs:
      context_encoder_class: EscpEncoder
  # FOCAL: a transition MLP averaged over the window, distance metric loss; its latent_size default, 20.
  focal:
    latent_dim: 20
    policy_kwargs:
      context_encoder_class: FocalEncoder
  # CORRO: a unit-norm transition encoder, InfoNCE with CVAE negatives, mean aggregation; Walker's latent, 32.
  corro:
    latent_dim: 32
    policy_kwargs:
      context_encoder_class: CorroEncoder
  # Reference rows the paper does not report. cql: no context (z empty), the lower bound.
  cql:
    latent_dim: 0
    policy_kwargs:
      context_encoder_class: NoContextEncoder
  # oracle: the true task parameter u in the observation (offline from the datasets' task metadata, online from
  # gymnasium.make(..., observe_task=True)): the upper bound of a perfect encoder.
  oracle:
    latent_dim: 0
    observe_task: true
    policy_kwargs:
      context_encoder_class: NoContextEncoder
  # DORA's encoder with EDAC instead of CQL (paper Table 7), OfflineRL-Kit's EDAC defaults: N = 10 critics for
  # HalfCheetah and Walker2d, 50 for Hopper (per_env: entries for one env id only); eta = 1. The reference has
  # no InvertedDoublePendulum setting: Pendulum-gravity keeps N = 10.
  dora-edac:
    learner: edac
    learner_kwargs:
      n_critics: 10
      eta: 1.0
    per_env:
      DoraHopperGravity-v0:
        learner_kwargs:
          n_critics: 50
  # DORA's encoder with COMBO instead of CQL (paper Table 7), OfflineRL-Kit's COMBO defaults: half real, half
  # model rollouts of length 5 (1 for Walker2d) from 50,000 real states every 1000 steps, a 7-member dynamics
  # ensemble conditioned on z; the conservative term takes the CQL learner's cql_* entries of the settings.
  dora-combo:
    learner: combo
    learner_kwargs:
      real_ratio: 0.5
      rollout_freq: 1000
      rollout_batch_size: 50000
      rollout_length: 5
    per_env:
      DoraWalkerGravity-v0:
        learner_kwargs:
          rollout_length: 1
  # Prompt-DT (sb3_dora.PromptDT), a policy of its own: only device and precision come from the settings above;
  # the reference's sizes (3 layers, 1 head, width 128) and optimiser, and its budget: 5000 iterations x 10 steps
  # (n_timesteps here replaces the run's CQL budget for this method).
  promptdt:
    algorithm: promptdt
    n_timesteps: 50000
    context_len: 20
    prompt_len: 8
    n_prompt_trajectories: 5
    batch_size_per_task: 16

# Named presets of `sb3-dora run` (and of `python -m sb3_dora.zoo --preset NAME`): each replaces entries of the
# env's settings above. rl-zoo ignores this key (it is not an env id).
#   env:      the env id used when the command names none
#   seeds:    training seeds (each method and seed trains and evaluates one model)
#   methods:  methods of the registry above (default [dora]); a mapping name -> entries replaces some of a
#             method's entries for this preset only
#   collect:  tasks and transitions per task of the behaviour data; sac: entries replacing zoo_configs/sac.yml's
#   dora:     entries replacing the env's DORA settings above
#   method_overrides: method name -> entries replacing that method's for this preset, whichever methods run
#   evaluate: protocols (sb3_dora.evaluation.PROTOCOLS) and episodes per test task
#   checkpoint: every_steps / every_minutes of the trainings' checkpoints (default 10000 / 10; not part of a
#             run's identity; --checkpoint-every-steps / --checkpoint-every-minutes replace them)
presets:
  # The README's main job: minutes on a 2-core CPU. Smaller SAC and DORA networks, 4 training tasks.
  quickstart:
    env: DoraPendulumGravity-v0
    seeds: [0]
    collect:
      tasks: [0, 3, 6, 9]
      transitions: 12000
      sac:
        learning_starts: 1000
        batch_size: 128
        policy_kwargs:
          net_arch: [64, 64]
    dora:
      n_timesteps: 10000
      encoder_steps: 2000
      batch_size: 128
      learner_kwargs:
        cql_n_actions: 4
      policy_kwargs:
        net_arch: [64, 64]
    # The learners of Table 7 at the quickstart's budget (when --methods names them).
    method_overrides:
      dora-combo:
        learner_kwargs:
          rollout_batch_size: 5000
          dynamics_hidden: [64, 64, 64, 64]
          dynamics_max_epochs: 30
      # A paper-size Prompt-DT step takes 0.2-0.4 s on a 2-core CPU (docs/performance.md): a quarter of the
      # sequences, half the context and 5000 steps keep it to minutes.
      promptdt:
        n_timesteps: 5000
        batch_size_per_task: 4
        context_len: 10
        warmup_steps: 500
    evaluate:
      # ns10 as well: the quickstart policy's episodes are short, a change every 10 steps shows in them.
      protocols: [iid, ood, ns50, ns10]
      n_episodes: 1
  # About an hour on a 2-core CPU: all 10 training tasks, three seeds, all non-stationary protocols.
  cpu:
    env: DoraPendulumGravity-v0
    seeds: [0, 1, 2]
    collect:
      transitions: 20000
      sac:
        learning_starts: 2000
        batch_size: 128
        policy_kwargs:
          net_arch: [64, 64]
    dora:
      n_timesteps: 15000
      encoder_steps: 10000
      batch_size: 256
      learner_kwargs:
        cql_n_actions: 10
      policy_kwargs:
        net_arch: [128, 128]
    evaluate:
      protocols: [iid, ood, ns50, ns30, ns10]
      n_episodes: 1
  # The seven-method comparison of docs/results/comparisons.md: HalfCheetah-gravity (smooth returns: no
  # balance-or-fall), 10 training tasks x 12,000 SAC transitions, 3 seeds, a budget of about an hour on a
  # 2-core CPU. CORRO's CVAE gets 10 epochs (its reference 100 would cost more than its encoder here).
  compare:
    env: DoraCheetahGravity-v0
    seeds: [0, 1, 2]
    methods:
      dora: {}
      dora-nodebias: {}
      escp: {}
      focal: {}
      corro:
        policy_kwargs:
          context_encoder_kwargs:
            cvae_epochs: 10
      cql: {}
      oracle: {}
    collect:
      transitions: 12000
      sac:
        learning_starts: 1000
        batch_size: 128
        policy_kwargs:
          net_arch: [64, 64]
    dora:
      n_timesteps: 10000
      encoder_steps: 3000
      batch_size: 128
      learner_kwargs:
        cql_n_actions: 4
      policy_kwargs:
        net_arch: [64, 64]
    evaluate:
      protocols: [iid, ood, ns50]
      n_episodes: 1
  # The same comparison with better behaviour data (SAC for 30,000 transitions per task, so that the data holds
  # running gaits whose dynamics depend on gravity) and twice the training budget: about 1.5 hours of the CPU.
  compare-long:
    env: DoraCheetahGravity-v0
    seeds: [0, 1, 2]
    methods:
      dora: {}
      dora-nodebias: {}
      escp: {}
      focal: {}
      corro:
        policy_kwargs:
          context_encoder_kwargs:
            cvae_epochs: 5
      cql: {}
      oracle: {}
    collect:
      transitions: 30000
      sac:
        learning_starts: 2000
        batch_size: 128
        policy_kwargs:
          net_arch: [64, 64]
    dora:
      n_timesteps: 20000
      encoder_steps: 5000
      batch_size: 128
      learner_kwargs:
        cql_n_actions: 4
      policy_kwargs:
        net_arch: [64, 64]
    evaluate:
      protocols: [iid, ood, ns50]
      n_episodes: 1
  # The context-value study (zoo_configs/experiments.yml): does a context pay on this family, data and budget?
  # 10 training tasks x 20,000 SAC transitions (SAC 2 x 64), CQL 2 x 64 with batch 256 for 20,000 steps, each
  # training evaluating itself every 2,000 steps on iid and ns50; 3 seeds. -shared: the same on the shared
  # behaviour design (one SAC run over the 10 tasks).
  context-value: &context_value
    env: DoraPendulumGravity-v0
    seeds: [0, 1, 2]
    methods: [cql, oracle, dora]
    collect:
      transitions: 20000
      sac:
        learning_starts: 2000
        batch_size: 128
        policy_kwargs:
          net_arch: [64, 64]
    dora:
      n_timesteps: 20000
      encoder_steps: 5000
      batch_size: 256
      learner_kwargs:
        cql_n_actions: 4
      policy_kwargs:
        net_arch: [64, 64]
    curve:
      eval_every_steps: 2000
      protocols: [iid, ns50]
      n_episodes: 1
    evaluate:
      protocols: [iid, ood, ns50]
      n_episodes: 1
  context-value-shared:
    <<: *context_value
    collect:
      design: shared
      transitions: 20000
      sac:
        learning_starts: 2000
        batch_size: 128
        policy_kwargs:
          net_arch: [64, 64]
  # The shared design at the per-task design's behaviour quality (beyond the paper): ten shared SAC runs of
  # 20,000 steps each, as long as a per-task run, each recording 2,000 of every task's transitions. The task does
  # not identify the behaviour, and the behaviour learned as much as a per-task run's: the confound alone removed.
  context-value-shared-matched:
    <<: *context_value
    collect:
      design: shared
      shared_runs: 10
      transitions: 20000
      sac:
        learning_starts: 2000
        batch_size: 128
        policy_kwargs:
          net_arch: [64, 64]
  # The same data at half the training budget (10,000 CQL steps, a point every 1,000): where the oracle's lead,
  # if there is one, shows early, at half the CPU time.
  context-value-short:
    <<: *context_value
    dora:
      n_timesteps: 10000
      encoder_steps: 5000
      batch_size: 256
      learner_kwargs:
        cql_n_actions: 4
      policy_kwargs:
        net_arch: [64, 64]
    curve:
      eval_every_steps: 1000
      protocols: [iid, ns50]
      n_episodes: 1
  # The context-value study on the MuJoCo families (Cheetah-gravity, Cheetah-dof, Hopper-gravity) at what a 2-core
  # CPU collects and trains in about 40 minutes a data design: 10 tasks x 10,000 SAC transitions (SAC 2 x 64),
  # 10,000 CQL steps (2 x 64, batch 256), a point every 2,000 steps on iid and ns50; 3 seeds. Name the family with
  # --env. -shared: the same on the shared behaviour design.
  context-value-mujoco: &context_value_mujoco
    <<: *context_value
    collect:
      transitions: 10000
      sac:
        learning_starts: 2000
        batch_size: 128
        policy_kwargs:
          net_arch: [64, 64]
    dora:
      n_timesteps: 10000
      encoder_steps: 5000
      batch_size: 256
      learner_kwargs:
        cql_n_actions: 4
      policy_kwargs:
        net_arch: [64, 64]
  context-value-mujoco-shared:
    <<: *context_value_mujoco
    collect:
      design: shared
      transitions: 10000
      sac:
        learning_starts: 2000
        batch_size: 128
        policy_kwargs:
          net_arch: [64, 64]
  # The seven encoder methods where a context is measured to pay: Pendulum-gravity on the paper's per-task
  # behaviour data at the context-value preset's budget, where the oracle's IQM interval lies above cql's from
  # 16,000 CQL steps on (docs/results/context_value.md, where its results are; CORRO's are not complete yet).
  benchmark:
    <<: *context_value
    methods:
      dora: {}
      dora-nodebias: {}
      escp: {}
      focal: {}
      corro:
        policy_kwargs:
          context_encoder_kwargs:
            cvae_epochs: 10
      cql: {}
      oracle: {}
  # The paper's protocol: its budgets (zoo_configs/sac.yml and the entries above) and five seeds.
  paper:
    seeds: [0, 1, 2, 3, 4]
    collect: {}
    dora: {}
    evaluate:
      protocols: [iid, ood, ns50, ns30, ns10]
      n_episodes: 1
