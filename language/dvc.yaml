# The language pipeline (LAD, docs/language.md): not part of the default DAG, so `make` stays within its
# time budget. `make language` (the flow) or `dvc repro language/dvc.yaml` runs it, and every default
# stage it reads from first. Paths are the repository root's (wdir: ..); its lock is language/dvc.lock.
stages:
  embed_instructions:  # every skill's phrasings through the frozen sentence encoder (no other stage loads it)
    wdir: ..
    cmd: python -m stages.embed_instructions
    deps:
      - data/env.json  # the env module (its spec's instructions) and its packages (env_info)
      - src/diwa/language/instructions.py
      - src/diwa/language/encoder.py
      - stages/embed_instructions.py
    params:
      - env.name
      - demos.skills
      - language.skills
      - language.encoder
    outs:
      - data/language/instructions.npz
    metrics:
      - data/metrics/language/instructions.json:
          cache: false

  train_planner:  # LAD: one language-conditioned latent planner for every skill, on all skills' encoded demos
    wdir: ..
    cmd: python -m stages.train_planner
    meta: {cost_s: 8200}  # expected seconds (DVC ignores meta): the flow starts the longest chain first
    deps:
      - data/language/instructions.npz
      - data/latents
      - src/diwa/language/planner.py
      - src/diwa/language/train.py
      - src/diwa/language/flat.py  # the instruction projection (language.instruction: projected)
      - src/diwa/policy/backbones.py
      - src/diwa/policy/normalizer.py
      - src/diwa/policy/schedule.py
      - stages/train_planner.py
    params:  # what training reads (sampling's guidance, ddim_steps and execute, and the chains, are evaluate_language's)
      - seed
      - device
      - matmul_precision
      - demos.skills
      - language.skills
      - language.horizon
      - language.plan_state_dim
      - language.instruction
      - language.text_noise.planner
      - language.backbone
      - language.model_dim
      - language.layers
      - language.unet_dims
      - language.text_dim
      - language.heads
      - language.time_dim
      - language.denoising_steps
      - language.cond_drop
      - language.lr
      - language.lr_final
      - language.weight_decay
      - language.batch
      - language.epochs
      - language.ema_decay
    outs:
      - data/language/planner.pt
    metrics:
      - data/metrics/language/planner.json:
          cache: false
    plots:
      - data/plots/language/planner_loss.png:
          cache: false

  train_language_policy:  # the plan-free language baseline: the policy section's network + the instruction embedding
    wdir: ..
    cmd: python -m stages.train_language_policy
    meta: {cost_s: 260}  # expected seconds (DVC ignores meta): the flow starts the longest chain first
    deps:
      - data/language/instructions.npz
      - data/latents
      - src/diwa/nn.py
      - src/diwa/policy
      - src/diwa/language/flat.py
      - stages/train_language_policy.py
      - stages/train_planner.py
    params:
      - seed
      - device
      - matmul_precision
      - demos.skills
      - policy
      - language.skills
      - language.text_noise.policy
      - language.baseline_epochs
    outs:
      - data/language/policy.pt
    metrics:
      - data/metrics/language/policy.json:
          cache: false

  train_language_gaussian:  # the MCIL-like baseline: the same network and data, a Gaussian (MSE) head instead of diffusion
    wdir: ..
    cmd: python -m stages.train_language_policy --gaussian
    meta: {cost_s: 260}  # expected seconds (DVC ignores meta): the flow starts the longest chain first
    deps:
      - data/language/instructions.npz
      - data/latents
      - src/diwa/nn.py
      - src/diwa/policy
      - src/diwa/language/flat.py
      - stages/train_language_policy.py
      - stages/train_planner.py
    params:
      - seed
      - device
      - matmul_precision
      - demos.skills
      - policy
      - language.skills
      - language.text_noise.gaussian
      - language.baseline_epochs
    outs:
      - data/language/gaussian.pt
    metrics:
      - data/metrics/language/gaussian.json:
          cache: false

  finetune_language:  # the plan-free language policy fine-tuned by one PPO run over every skill in imagination
    wdir: ..
    cmd: python -m stages.finetune_language
    meta: {cost_s: 400}  # expected seconds (DVC ignores meta): the flow starts the longest chain first
    deps:
      - data/env.json  # the env module and its packages (env_info)
      - data/language/policy.pt
      - data/language/instructions.npz
      - data/world_model.pt
      - data/dynamics.pt
      - data/reward
      - data/latents
      - data/demos
      - src/diwa/nn.py
      - src/diwa/imagination
      - src/diwa/world_model
      - src/diwa/rl
      - src/diwa/policy
      - src/diwa/reward
      - src/diwa/language/flat.py
      - stages/finetune_language.py
      - stages/evaluate_language.py  # load_instruction_policy
      - stages/finetune.py
      - stages/train_planner.py
      - stages/common.py
    params:
      - seed
      - device
      - matmul_precision
      - env.name
      - imagination
      - finetune
      - language.finetune_envs
    outs:
      - data/language/finetuned.pt
    metrics:
      - data/metrics/language/finetune.json:
          cache: false
    plots:
      - data/plots/language/finetune.png:
          cache: false

  evaluate_language:  # the planner in the real env from the evaluation starts, training and held-out phrasings
    wdir: ..
    cmd: python -m stages.evaluate_language
    meta: {cost_s: 300}  # expected seconds (DVC ignores meta): the flow starts the longest chain first
    deps:
      - data/env.json  # the env module and its packages (env_info)
      - data/language/planner.pt
      - data/language/policy.pt
      - data/language/finetuned.pt
      - data/language/gaussian.pt
      - data/language/instructions.npz
      - data/world_model.pt
      - src/diwa/envs
      - src/diwa/evaluation
      - src/diwa/language
      - src/diwa/policy
      - src/diwa/world_model
      - stages/evaluate_language.py
      - stages/train_planner.py
      - stages/common.py
    params:
      - seed
      - device
      - matmul_precision
      - env
      - language
      - evaluate.episodes
      - evaluate.start_seed
      - evaluate.max_steps
      - evaluate.num_envs
    metrics:
      - data/metrics/language/eval.json:
          cache: false

  report_language:  # the language models' tables beside each skill's own base policy, and the chains plot
    wdir: ..
    cmd: python -m stages.report_language
    deps:
      - data/metrics/language/eval.json
      - data/report/summary.json  # each skill's own base policy, for scale
      - stages/report_language.py
      - stages/report.py
    outs:
      - data/report/language.md:
          cache: false
    plots:
      - data/plots/report_language_chains.png:
          cache: false
