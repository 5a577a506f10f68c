# The paper's studies as data (`sb3-dora experiment NAME --env ID --out DIR [--preset P]`): each experiment is a
# list of variants run through the pipeline of zoo_configs/dora.yml (its env entries, presets and method
# registry), plus the paper's published values to set beside ours. rl-zoo does not read this file.
#
# variants: name -> a method of dora.yml's registry with replacements. A bare registry name (dora, escp, focal,
#   corro, promptdt, dora-nodebias, dora-edac, dora-combo, cql, oracle) is a variant as it is.
#     method:   the registry method it starts from
#     settings: entries replacing the method's (merged key by key, as the registry's own entries are)
#     data:     which part of the run's collected data it trains on, never collected again
#               (sb3_dora.data.MultiTaskDataset.subset): fraction (of each task's transitions, default 1),
#               mode (first: the first fraction in collection order, the default, the part a shorter SAC run
#               would have collected; random: seeded whole episodes), seed (of random, default 0; the same half
#               for every training seed), n_tasks (the first N collected training tasks in index order: the
#               family's training tasks are seeded uniform draws, so the first N are a random N) or tasks
#               (explicit indices)
#   A variant that on some env and preset resolves to the same settings as its method (dora-beta1 on
#   Pendulum-gravity, whose beta is 1) is not trained again: the table shows the method's result for it.
#
# experiments: name ->
#     title, source: what the study is and where in the paper its values come from
#     claim:     what the paper's text says where it gives no number (a figure without stated values)
#     protocols: the evaluation protocols of its table (added to the preset's when missing there)
#     variants:  the variants it compares, in the table's order
#     requires:  train_tasks: the fewest training tasks the preset must collect
#     figure:    curve (x: variant -> value, xlabel, xscale), bars, or latent (each variant's Fig. 3 scatter)
#     paper:     ENV_ID -> variant -> protocol -> [mean, std] (normalised return, 5 seeds), transcribed from the
#                paper's tables (dora-icml2024.tex)
variants:
  dora-beta0.2:
    method: dora
    settings: {beta: 0.2}
  dora-beta1:
    method: dora
    settings: {beta: 1.0}
  dora-beta10:
    method: dora
    settings: {beta: 10.0}
  dora-h4:
    method: dora
    settings: {history_len: 4}
  dora-h8:
    method: dora
    settings: {history_len: 8}
  dora-h16:
    method: dora
    settings: {history_len: 16}
  # Without the distortion loss: only beta * L_debias trains the encoder (its loss is still logged).
  dora-nodistortion:
    method: dora
    settings:
      policy_kwargs:
        context_encoder_kwargs:
          distortion_weight: 0.0
  dora-tasks5:
    method: dora
    data: {n_tasks: 5}
  dora-tasks8:
    method: dora
    data: {n_tasks: 8}
  dora-tasks10:
    method: dora
    data: {n_tasks: 10}
  dora-half:
    method: dora
    data: {fraction: 0.5}
  escp-half:
    method: escp
    data: {fraction: 0.5}
  focal-half:
    method: focal
    data: {fraction: 0.5}
  corro-half:
    method: corro
    data: {fraction: 0.5}
  promptdt-half:
    method: promptdt
    data: {fraction: 0.5}

experiments:
  table1:
    title: Stationary dynamics, IID and OOD test tasks
    source: Table 1 (top IID, bottom OOD)
    protocols: [iid, ood]
    variants: [escp, focal, corro, promptdt, dora]
    paper:
      DoraCheetahGravity-v0:
        escp: {iid: [78.22, 21.13], ood: [64.30, 24.69]}
        focal: {iid: [51.99, 10.44], ood: [42.84, 12.14]}
        corro: {iid: [56.70, 15.48], ood: [38.72, 14.78]}
        promptdt: {iid: [49.59, 18.44], ood: [30.19, 7.74]}
        dora: {iid: [86.31, 16.45], ood: [70.05, 17.02]}
      DoraPendulumGravity-v0:
        escp: {iid: [96.55, 17.24], ood: [86.02, 12.26]}
        focal: {iid: [74.95, 12.55], ood: [29.53, 14.41]}
        corro: {iid: [76.82, 11.39], ood: [57.21, 18.36]}
        promptdt: {iid: [34.71, 15.95], ood: [20.89, 10.99]}
        dora: {iid: [100.08, 0.01], ood: [98.09, 13.95]}
      DoraWalkerGravity-v0:
        escp: {iid: [52.82, 21.01], ood: [35.64, 20.12]}
        focal: {iid: [17.22, 12.05], ood: [12.69, 7.08]}
        corro: {iid: [44.49, 24.67], ood: [29.02, 19.60]}
        promptdt: {iid: [26.09, 4.38], ood: [18.91, 11.78]}
        dora: {iid: [66.87, 21.64], ood: [43.33, 14.21]}
      DoraHopperGravity-v0:
        escp: {iid: [78.70, 19.17], ood: [71.96, 24.40]}
        focal: {iid: [34.10, 11.12], ood: [12.96, 4.63]}
        corro: {iid: [76.73, 14.19], ood: [16.70, 7.73]}
        promptdt: {iid: [42.44, 22.19], ood: [33.52, 10.82]}
        dora: {iid: [74.68, 17.34], ood: [71.52, 21.37]}
      DoraCheetahDof-v0:
        escp: {iid: [93.90, 24.49], ood: [73.60, 22.73]}
        focal: {iid: [39.36, 9.27], ood: [27.36, 12.27]}
        corro: {iid: [53.80, 13.90], ood: [43.08, 16.09]}
        promptdt: {iid: [43.99, 16.23], ood: [30.77, 10.46]}
        dora: {iid: [97.85, 12.30], ood: [77.48, 12.25]}
      DoraCheetahTorso-v0:
        escp: {iid: [56.21, 12.37], ood: [56.50, 11.65]}
        focal: {iid: [39.35, 6.33], ood: [38.13, 6.50]}
        corro: {iid: [51.93, 16.22], ood: [50.89, 6.69]}
        promptdt: {iid: [45.30, 5.60], ood: [34.04, 4.83]}
        dora: {iid: [61.60, 1.19], ood: [61.57, 1.34]}

  table2:
    title: Non-stationary dynamics (a new task every 50 steps)
    source: Table 2
    protocols: [ns50]
    variants: [escp, focal, corro, promptdt, dora]
    paper:
      DoraCheetahGravity-v0:
        escp: {ns50: [65.42, 6.54]}
        focal: {ns50: [49.96, 6.41]}
        corro: {ns50: [54.08, 8.54]}
        promptdt: {ns50: [23.52, 7.75]}
        dora: {ns50: [71.61, 7.56]}
      DoraPendulumGravity-v0:
        escp: {ns50: [85.92, 16.37]}
        focal: {ns50: [8.66, 5.42]}
        corro: {ns50: [69.66, 14.80]}
        promptdt: {ns50: [11.36, 5.86]}
        dora: {ns50: [97.11, 16.91]}
      DoraWalkerGravity-v0:
        escp: {ns50: [27.34, 10.75]}
        focal: {ns50: [17.91, 10.76]}
        corro: {ns50: [33.62, 14.86]}
        promptdt: {ns50: [14.49, 2.81]}
        dora: {ns50: [40.46, 19.04]}
      DoraHopperGravity-v0:
        escp: {ns50: [54.29, 25.39]}
        focal: {ns50: [21.09, 7.99]}
        corro: {ns50: [53.26, 20.36]}
        promptdt: {ns50: [15.91, 10.13]}
        dora: {ns50: [49.74, 23.74]}
      DoraCheetahDof-v0:
        escp: {ns50: [80.72, 8.49]}
        focal: {ns50: [37.27, 13.76]}
        corro: {ns50: [52.41, 13.99]}
        promptdt: {ns50: [20.24, 12.66]}
        dora: {ns50: [91.83, 10.57]}
      DoraCheetahTorso-v0:
        escp: {ns50: [53.99, 16.09]}
        focal: {ns50: [42.23, 15.01]}
        corro: {ns50: [45.58, 15.98]}
        promptdt: {ns50: [33.79, 10.51]}
        dora: {ns50: [60.13, 13.65]}

  table5:
    title: Half of each task's data, non-stationary dynamics (ns50)
    source: Table 5 (appendix "Performance with Less Offline Data Available"), Cheetah-gravity only
    protocols: [ns50]
    variants: [focal-half, focal, corro-half, corro, promptdt-half, promptdt, escp-half, escp, dora-half, dora]
    paper:
      DoraCheetahGravity-v0:
        focal-half: {ns50: [47.43, 4.24]}
        focal: {ns50: [49.96, 6.41]}
        corro-half: {ns50: [51.93, 4.84]}
        corro: {ns50: [54.08, 8.54]}
        promptdt-half: {ns50: [32.85, 7.66]}
        promptdt: {ns50: [23.52, 7.75]}
        escp-half: {ns50: [51.75, 4.36]}
        escp: {ns50: [65.42, 6.54]}
        dora-half: {ns50: [66.28, 7.85]}
        dora: {ns50: [71.61, 7.56]}

  table6:
    title: 5, 8 and 10 training tasks, non-stationary dynamics (ns50)
    source: >-
      Table 6 (appendix "Performance with Less Offline Data Available"), Cheetah-gravity only; the paper does not
      say which 5 or 8 of its 10 tasks it kept: here the first 5 or 8 (the family's training tasks are seeded
      uniform draws)
    protocols: [ns50]
    requires: {train_tasks: 10}
    variants: [dora-tasks5, dora-tasks8, dora-tasks10]
    figure:
      kind: curve
      x: {dora-tasks5: 5, dora-tasks8: 8, dora-tasks10: 10}
      xlabel: training tasks
    paper:
      DoraCheetahGravity-v0:
        dora-tasks5: {ns50: [54.92, 17.71]}
        dora-tasks8: {ns50: [65.48, 10.58]}
        dora-tasks10: {ns50: [71.61, 7.56]}

  table7:
    title: DORA's encoder with CQL, EDAC and COMBO, non-stationary dynamics (ns50)
    source: Table 7 (appendix "Ablation Studies on Offline RL Algorithms")
    protocols: [ns50]
    variants: [dora, dora-edac, dora-combo]
    paper:
      DoraCheetahGravity-v0:
        dora: {ns50: [71.61, 7.56]}
        dora-edac: {ns50: [73.58, 5.44]}
        dora-combo: {ns50: [69.16, 7.36]}
      DoraCheetahDof-v0:
        dora: {ns50: [91.83, 10.57]}
        dora-edac: {ns50: [89.89, 5.85]}
        dora-combo: {ns50: [93.04, 7.47]}
      DoraPendulumGravity-v0:
        dora: {ns50: [97.11, 16.91]}
        dora-edac: {ns50: [93.12, 15.35]}
        dora-combo: {ns50: [100.08, 0.05]}

  table8:
    title: A new task every 10, 30 and 50 steps
    source: Table 8 (appendix "Performance with Different Changing Rate of Non-stationary Dynamics")
    protocols: [ns10, ns30, ns50]
    variants: [dora]
    paper:
      DoraCheetahGravity-v0:
        dora: {ns10: [64.28, 4.01], ns30: [66.62, 5.78], ns50: [71.61, 7.56]}
      DoraCheetahDof-v0:
        dora: {ns10: [85.09, 5.63], ns30: [87.44, 6.48], ns50: [91.83, 10.57]}
      DoraPendulumGravity-v0:
        dora: {ns10: [96.89, 14.56], ns30: [96.49, 12.44], ns50: [97.11, 16.91]}

  beta:
    title: Sensitivity to the debias weight beta (0.2, 1, 10)
    source: Appendix "Ablation Studies on beta" and its figure (bars over 3 envs, 5 seeds, no values stated)
    claim: >-
      Excessively large or small values of beta lead to a decline in policy performance; in Pendulum-gravity
      beta = 0.2 shows the better average performance (the paper's Table 4 uses beta = 1 there).
    protocols: [iid, ood, ns50]
    variants: [dora-beta0.2, dora-beta1, dora-beta10]
    figure:
      kind: curve
      x: {dora-beta0.2: 0.2, dora-beta1: 1.0, dora-beta10: 10.0}
      xlabel: beta
      xscale: log
    paper: {}

  history:
    title: History length H (4, 8, 16)
    source: Section "Ablation Studies" and its figure (right; 3 envs, 5 seeds, no values stated)
    claim: DORA is not sensitive to the RNN history length.
    protocols: [iid, ood, ns50]
    variants: [dora-h4, dora-h8, dora-h16]
    figure:
      kind: curve
      x: {dora-h4: 4, dora-h8: 8, dora-h16: 16}
      xlabel: history length H
      xscale: log
    paper: {}

  no-debias:
    title: Without the debias loss (beta = 0)
    source: >-
      Section "Ablation Studies" and its figure (left; 3 envs, 5 seeds, no values stated); the appendix's latent
      visualisation without the debias loss (Cheetah-gravity)
    claim: >-
      The debias loss significantly improves DORA; without it, representations of tasks with similar dynamics no
      longer show correlations.
    protocols: [iid, ood, ns50]
    variants: [dora, dora-nodebias]
    figure:
      kind: bars
    paper: {}

  no-distortion:
    title: Without the distortion loss
    source: Section "Ablation Studies" and the appendix's latent visualisation without the distortion loss
    claim: >-
      DORA does not converge without the distortion loss (left out of the paper's bar chart); the encoder
      cannot extract informative representations.
    protocols: [iid, ood, ns50]
    variants: [dora, dora-nodistortion]
    figure:
      kind: latent
    paper: {}

  omrl-context:
    title: The general OMRL setting (a context episode before each test episode, z held fixed)
    source: Appendix "Experiments in the Setting of OMRL" and its figure (test returns in IID dynamics, no values)
    claim: DORA outperforms the baselines in 5 of the 6 MuJoCo tasks.
    protocols: [iid-context, ood-context, iid]
    variants: [escp, focal, corro, dora]
    figure:
      kind: bars
    paper: {}

  # Not one of the paper's studies: it asks whether a context can pay at all on a family, data design and budget.
  # Run it with the presets context-value (the paper's per-task behaviour data) and context-value-shared (one SAC
  # run over all tasks, so that the task does not identify the behaviour policy); their curve: entries make every
  # training evaluate itself, and the report has the learning curves and the steps at which each method's
  # interval first lies above cql's.
  context-value:
    title: When does context pay? No context (cql) against the true task parameter (oracle) and DORA
    source: >-
      Not in the paper (it reports no context-free row); the question behind it is whether the encoders can be told
      apart on a family, data design and budget at all
    claim: >-
      The paper's premise: a policy that knows the dynamics (the oracle, and an encoder that infers them) adapts
      where a context-free one cannot.
    protocols: [iid, ns50]
    variants: [cql, oracle, dora]
    paper: {}
