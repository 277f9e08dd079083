# The diwa DAG: the single source of truth of the pipeline (the Prefect flow reads it).
# Stage commands run `python` from the environment `make setup` creates; params: lists are
# precise so that a change to one section re-runs only the stages that read it.
stages:
  env_info:  # what env.name is made of: an imported env module's source hashes, the env's package versions
    cmd: python -m stages.env_info
    always_changed: true  # it reads files outside the repo; the stages below re-run only when its output changes
    deps:
      - src/diwa/envs/provenance.py
      - stages/env_info.py
    params:
      - env.name
    outs:
      - data/env.json:
          cache: false

  collect_play:
    cmd: python -m stages.collect_play
    meta: {cost_s: 80}  # expected seconds (DVC ignores meta): the flow starts the longest chain first
    deps:
      - data/env.json  # the env module and its packages (env_info)
      - src/diwa/envs
      - src/diwa/data
      - stages/collect_play.py
      - stages/common.py
    params:
      - seed
      - env
      - play
    outs:
      - data/play.hdf5
    metrics:
      - data/metrics/play.json:
          cache: false
    plots:
      - data/plots/play_motion.png:
          cache: false

  collect_demos:
    foreach: ${demos.skills}
    do:
      cmd: python -m stages.collect_demos --skill ${item}
      deps:
        - data/env.json  # the env module and its packages (env_info)
        - src/diwa/envs
        - src/diwa/data
        - stages/collect_demos.py
        - stages/common.py
      params:
        - seed
        - env
        - demos.episodes
        - demos.max_steps
        - demos.expert_noise
        - demos.keep_failures
        - demos.post_success_steps
      outs:
        - data/demos/${item}.hdf5
      metrics:
        - data/metrics/demos/${item}.json:
            cache: false

  train_world_model:
    cmd: python -m stages.train_world_model
    meta: {cost_s: 630}  # expected seconds (DVC ignores meta): the flow starts the longest chain first
    deps:
      - src/diwa/nn.py  # the MLP builder of every network
      - data/play.hdf5
      - src/diwa/world_model
      - src/diwa/data/sequences.py
      - stages/train_world_model.py
    params:
      - seed
      - device
      - matmul_precision
      - world_model
    outs:
      - data/world_model.pt
    metrics:
      - data/metrics/world_model.json:
          cache: false
    plots:
      - data/plots/world_model_open_loop.png:
          cache: false

  train_dynamics:
    cmd: python -m stages.train_dynamics
    meta: {cost_s: 280}  # expected seconds (DVC ignores meta): the flow starts the longest chain first
    deps:
      - src/diwa/nn.py  # the MLP builder of every network
      - data/play.hdf5
      - src/diwa/world_model/dynamics.py
      - src/diwa/data/sequences.py
      - stages/train_dynamics.py
    params:
      - seed
      - device
      - matmul_precision
      - dynamics
      - policy.execute
      - world_model.val_fraction
    outs:
      - data/dynamics.pt
    metrics:
      - data/metrics/dynamics.json:
          cache: false
    plots:
      - data/plots/dynamics_forecast.png:
          cache: false

  encode_demos:
    foreach: ${demos.skills}
    do:
      cmd: python -m stages.encode_demos --skill ${item}
      deps:
        - src/diwa/nn.py  # the MLP builder of every network
        - data/world_model.pt
        - data/demos/${item}.hdf5
        - src/diwa/world_model
        - stages/encode_demos.py
      params:
        - device
        - matmul_precision
      outs:
        - data/latents/${item}.hdf5
      metrics:
        - data/metrics/latents/${item}.json:
            cache: false

  encode_play:
    cmd: python -m stages.encode_play
    deps:
      - data/env.json  # the env module and its packages (env_info)
      - src/diwa/nn.py  # the MLP builder of every network
      - data/world_model.pt
      - data/play.hdf5
      - src/diwa/world_model
      - stages/encode_play.py
    params:
      - device
      - matmul_precision
      - env.name  # which observations the env's oracles read, kept beside the features
    outs:
      - data/latents/play.hdf5
    metrics:
      - data/metrics/latents/play.json:
          cache: false

  train_classifier:
    foreach: ${demos.skills}
    do:
      cmd: python -m stages.train_classifier --skill ${item}
      meta: {cost_s: 45}  # expected seconds (DVC ignores meta): the flow starts the longest chain first
      deps:
        - data/env.json  # the env module and its packages (env_info)
        - src/diwa/nn.py  # the MLP builder of every network
        - data/world_model.pt
        - data/demos/${item}.hdf5
        - data/latents/${item}.hdf5
        - data/latents/play.hdf5
        - src/diwa/reward
        - src/diwa/data/labels.py
        - stages/train_classifier.py
      params:
        - seed
        - device
        - matmul_precision
        - demos.max_steps
        - classifier
      outs:
        - data/reward/${item}.pt
      metrics:
        - data/metrics/classifier/${item}.json:
            cache: false

  pretrain_policy:
    matrix:
      skill: ${demos.skills}
      seed: ${seeds}
    cmd: python -m stages.pretrain_policy --skill ${item.skill} --seed ${item.seed}
    meta: {cost_s: 45}  # expected seconds (DVC ignores meta): the flow starts the longest chain first
    deps:
      - data/latents/${item.skill}.hdf5
      - src/diwa/policy
      - stages/pretrain_policy.py
    params:
      - device
      - matmul_precision
      - policy
    outs:
      - data/policy/${item.skill}/seed${item.seed}/base.pt
    metrics:
      - data/metrics/pretrain/${item.skill}/seed${item.seed}.json:
          cache: false
    plots:
      - data/plots/pretrain/${item.skill}/seed${item.seed}.png:
          cache: false

  diagnose_imagination:  # the fidelity gate of each skill's imagination, before any fine-tuning
    matrix:
      skill: ${demos.skills}
      seed: ${seeds}
    cmd: python -m stages.diagnose_imagination --skill ${item.skill} --seed ${item.seed}
    meta: {cost_s: 50}  # expected seconds (DVC ignores meta): the flow starts the longest chain first
    deps:
      - data/env.json  # the env module and its packages (env_info)
      - src/diwa/nn.py  # the MLP builder of every network
      - data/world_model.pt
      - data/dynamics.pt
      - data/reward/${item.skill}.pt
      - data/policy/${item.skill}/seed${item.seed}/base.pt
      - data/demos/${item.skill}.hdf5  # where real successes were seen (imagination.support_radius)
      - src/diwa/envs
      - src/diwa/evaluation
      - src/diwa/imagination
      - src/diwa/world_model
      - src/diwa/reward
      - src/diwa/policy
      - stages/diagnose_imagination.py
      - stages/evaluate.py  # imagine_from_real_starts
      - stages/common.py
    params:
      - device
      - matmul_precision
      - env
      - imagination
      - evaluate.max_steps
      - evaluate.num_envs
      - evaluate.start_seed  # the gate's starts must stay apart from these
      - evaluate.episodes
      - gate
    metrics:
      - data/metrics/gate/${item.skill}/seed${item.seed}.json:
          cache: false

  gate:  # the gate pooled over skills and seeds: rank imagination variants before fine-tuning
    cmd: python -m stages.gate
    deps:
      - data/metrics/gate
      - src/diwa/evaluation/gate.py
      - stages/gate.py
    params:
      - demos.skills
      - seeds
    metrics:
      - data/metrics/gate.json:
          cache: false

  finetune:
    matrix:
      skill: ${demos.skills}
      seed: ${seeds}
    cmd: python -m stages.finetune --skill ${item.skill} --seed ${item.seed}
    meta: {cost_s: 290}  # expected seconds (DVC ignores meta): the flow starts the longest chain first
    deps:
      - data/env.json  # the env module and its packages (env_info)
      - src/diwa/nn.py  # the MLP builder of every network
      - data/world_model.pt
      - data/dynamics.pt
      - data/reward/${item.skill}.pt
      - data/policy/${item.skill}/seed${item.seed}/base.pt
      - data/latents/${item.skill}.hdf5
      - data/demos/${item.skill}.hdf5
      - src/diwa/imagination
      - src/diwa/world_model
      - src/diwa/rl
      - src/diwa/policy
      - src/diwa/reward
      - stages/finetune.py
      - stages/common.py
    params:
      - device
      - matmul_precision
      - imagination
      - finetune
    outs:
      - data/policy/${item.skill}/seed${item.seed}/finetuned.pt
    metrics:
      - data/metrics/finetune/${item.skill}/seed${item.seed}.json:
          cache: false
    plots:
      - data/plots/finetune/${item.skill}/seed${item.seed}.png:
          cache: false

  evaluate:
    matrix:
      skill: ${demos.skills}
      seed: ${seeds}
    cmd: python -m stages.evaluate --skill ${item.skill} --seed ${item.seed}
    deps:
      - data/env.json  # the env module and its packages (env_info)
      - src/diwa/nn.py  # the MLP builder of every network
      - data/world_model.pt
      - data/policy/${item.skill}/seed${item.seed}/base.pt
      - data/policy/${item.skill}/seed${item.seed}/finetuned.pt
      - data/reward/${item.skill}.pt
      - data/dynamics.pt
      - data/demos/${item.skill}.hdf5  # where real successes were seen (imagination.support_radius); strategies
      - src/diwa/data/hdf5.py  # the demos' reader
      - src/diwa/envs
      - src/diwa/evaluation
      - src/diwa/policy
      - src/diwa/imagination
      - src/diwa/world_model
      - src/diwa/reward
      - stages/evaluate.py
      - stages/common.py
    params:
      - device
      - matmul_precision
      - env
      - imagination
      - evaluate
    metrics:
      - data/metrics/eval/${item.skill}/seed${item.seed}.json:
          cache: false

  finetune_online:
    matrix:  # online.skills: [] skips the DPPO baseline
      skill: ${online.skills}
      seed: ${seeds}
    cmd: python -m stages.finetune_online --skill ${item.skill} --seed ${item.seed}
    meta: {cost_s: 100}  # expected seconds (DVC ignores meta): the flow starts the longest chain first
    deps:
      - data/env.json  # the env module and its packages (env_info)
      - src/diwa/nn.py  # the MLP builder of every network
      - data/world_model.pt
      - data/policy/${item.skill}/seed${item.seed}/base.pt
      - data/metrics/eval/${item.skill}/seed${item.seed}.json
      - src/diwa/policy
      - src/diwa/rl
      - src/diwa/imagination/base.py
      - src/diwa/envs
      - src/diwa/evaluation
      - stages/finetune_online.py
    params:
      - device
      - matmul_precision
      - env
      - finetune  # the PPO's settings
      - online
      - evaluate.start_seed  # its final policy is evaluated from evaluate's starts
      - evaluate.episodes
      - evaluate.max_steps
      - evaluate.num_envs
    outs:
      - data/policy/${item.skill}/seed${item.seed}/online.pt
    metrics:
      # beside the offline metrics: inside report's data/metrics/finetune dependency
      - data/metrics/finetune/${item.skill}/online-seed${item.seed}.json:
          cache: false

  report:
    cmd: python -m stages.report
    deps:
      - data/metrics/eval
      - data/metrics/finetune
      - data/metrics/classifier
      - data/metrics/world_model.json
      - data/metrics/gate.json
      - stages/report.py
      - src/diwa/evaluation/stats.py
      - src/diwa/evaluation/modes.py
    params:
      - demos.skills
      - seeds
    outs:
      - data/report/summary.md:
          cache: false
    metrics:
      - data/report/summary.json:
          cache: false
    plots:
      - data/plots/report_success.png:
          cache: false
      - data/plots/report_imagined_vs_real.png:
          cache: false
