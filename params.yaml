# diwa parameters: the default scale (a 2-core CPU runs the whole DAG in minutes).
# Every section is validated by a pydantic model in src/diwa/config.py.
seed: 0                # data, world model, classifiers
seeds: [0]             # policy stages (pretrain, finetune, evaluate) run once per seed and skill; paper: [0, 1, 2]
device: cpu            # cpu | cuda | cuda:N | auto

env:
  name: playtable      # a registered name, or "package.module:register" to load another env
  obs_keys: [proprio, scene, blocks]   # recorded; any of: proprio, scene, blocks, rgb_static, rgb_gripper
  image_size: 64
  frame_skip: 20       # physics steps (2 ms each) per env step: 25 Hz control
  render_backend: auto # auto | osmesa | egl | glfw  (used only when an rgb_* key is asked for)

play:
  episodes: 240        # 36k frames: collection is cheap (~20 s), and more play shrinks the WM's val gap
  steps_per_episode: 150
  noise: 0.1           # std of Gaussian noise on the play agent's actions
  agent_options:       # the play agent's own settings (see diwa/envs/play.py)
    fumble_prob: 0.3   # share of skill attempts aimed 2-6 cm off target (near misses; expert attempts fumbled so succeed
                       # 30-70%). With recon_scale 1 it did not help; with recon_scale 100 and no fumbles imagination called
                       # ~all base episodes successes, as play showed no approach that failed (see issue 5)
    tilt_prob: 0.3     # share of segments holding the palm at a random roll/pitch up to tilt_max (0.6 rad): base policies
                       # tilt their palm, and on a level-palm world model the posterior lost the gripper there (EE error
                       # along failed base episodes 6.9 cm, successes 2.8; with tilted play 2.2 / 1.6)
    jitter_prob: 0.3   # share of segments with extra N(0, jitter_std^2) on every action dim: the shaky, half-released
    jitter_std: 0.3    # attempts a noisy policy makes. Validation starts 5000+, 8 skills x 50: base 74.7% -> 81.2%
                       # partial_prob (default 0): share of attempts cut short (partial_shortfall [0.05, 0.5] of the push,
                       # pull or press), the half-moved objects base policies leave. Measured (validation starts 5000+,
                       # 8 x 50, at 0.3): base real 78.8% / imagined 96.4%, noise drop real 32 / imagined 3 pts: not adopted

demos:
  skills: [open_drawer, close_drawer, move_slider_left, move_slider_right,
           turn_on_lightbulb, turn_off_lightbulb, turn_on_led, turn_off_led]
  episodes: 50
  max_steps: 72
  expert_noise: 0.1    # std of Gaussian noise added to expert actions
  keep_failures: false # also store failed expert episodes (labelled by per-frame success)
  post_success_steps: 5  # frames recorded after the first success (positives for the classifier)

tracking:
  experiment: diwa
  tracking_uri: null   # null: sqlite:///<repo>/mlflow.db, MLFLOW_TRACKING_URI overrides
  log_every: 50

# world model: RSSM (GRU + categorical latents), trained on play data (paper: deter 1024, 32x32, batch 50x50)
world_model:
  deter: 256           # GRU deterministic state size
  stoch: 16            # number of categorical latents
  classes: 16          # classes per latent
  hidden: 256          # MLP width
  kl_balance: 0.8      # loss = (1-b)*KL(post||sg prior) + b*KL(sg post||prior)
  kl_scale: 0.6        # paper 0.3; DreamerV3's dyn 0.5 / rep 0.1 ≈ 0.6 here. Measured: 0.1 reconstructs sharper but imagines
                       # base-policy success 40 points above real; 0.6 is within 6 points (4 skills)
  free_nats: 1.0
  recon_scale: 100.0   # reconstruction weight = a decoder std of 0.1 per-dim std. Measured on base-policy episodes (validation
                       # starts): open-loop EE error from step 8, modes h32 18 -> 9 cm; at 1.0 the state is ~4 cm coarse
  lr: 1.0e-3           # 3e-4 in the paper (bigger model, longer training)
  lr_final: 1.0e-4     # cosine decay to this at the last step
  eps: 1.0e-5
  weight_decay: 0.05
  grad_clip: 100.0
  batch: 16           # sequences per batch
  seq_len: 32          # steps per sequence
  reset_prob: 0.01     # probability of resetting the recurrent state
  steps: 3500
  obs_keys: [proprio, scene]  # what the world model (and so the policy) sees, a subset of env.obs_keys
  unimix: 0.01         # uniform mix into the latent categoricals
  embed_initial: true  # an episode's first h from its first observation (not zeros): first-frame EE error 8.7 -> 0.9 cm
  cnn_depth: 16        # first conv channels (only with rgb_* obs keys)
  val_fraction: 0.1    # play episodes held out
  val_every: 250
  val_batches: 4
  checkpoint_every: 200  # resume checkpoints in data/checkpoints/ (not a DVC out)
  eval_context: 8      # real frames filtered before open-loop imagination
  eval_horizons: [1, 2, 4, 8, 16, 32]
  eval_windows: 128
  eval_samples: 8      # open-loop point forecast: the mean of 8 sampled futures (modes and one sample reported too)

# dynamics MLP on the observed vector state (proprio, scene): predicts every frame of a policy chunk; what
# imagination steps with when finetune.dynamics is `state` (the RSSM's posterior filters its predicted frames)
dynamics:
  keys: [proprio, scene]  # the state, in this order; must be the world model's obs_keys
  hidden: 512
  layers: 3
  steps: 4000
  batch: 1024
  lr: 1.0e-3
  eval_chunks: 8       # held-out forecast, chained chunk by chunk
  members: 1           # >1: an ensemble (member i at seed + i); imagination steps each chunk with a random member
                       # (MBPO). Measured (validation starts 5000+, 8 x 50, the same base): 3 members fine-tuned - base
                       # +4.0 pts, 1 member +3.75; imagined success at the first iteration still .97-.98 on
                       # turn_on_lightbulb and turn_off_led: the members share the error fine-tuning exploits

# reward classifier on world-model latents: NT-Xent + cross-entropy (paper: [512, 512] + [512, 512])
classifier:
  embed: [256, 256]
  head: [256, 256]
  temperature: 0.5
  lr: 3.0e-4           # AdamW
  steps: 1000
  batch: 256
  embed_dim: 128       # embedding the contrastive loss sees (L2-normalised there); the head reads it too
  positive_fraction: 0.5   # class balancing: share of positives in every batch
  ce_weight: 1.0       # loss = ce_weight * BCE + contrastive_weight * supervised NT-Xent
  contrastive_weight: 1.0
  weight_decay: 1.0e-4
  val_fraction: 0.2    # demo (and play) episodes held out, split by episode, never by frame
  play_negatives: 20000  # most play frames labelled failure kept as negatives (null: all)
  imagined_stride: null  # null: posterior features only, as in the paper (state dynamics imagination feeds the
                       # classifier posterior features). 18: also train on play replayed open loop in the RSSM's prior,
                       # a window (demos.max_steps) every 18 frames, and the demos replayed whole, imagined frame t with
                       # real frame t's label (what the RSSM imagination needed)
  imagined_latents: [modes, samples]  # imagine those windows through the prior's modes and through sampled latents
  condition_on_start: true  # also read the episode's start (the oracles judge against the start)
  decoded_keys: [scene]  # read the world model's decoded scene, not its latent. With the two lines above, on the base's
                       # real filtered frames (validation starts) it fires on 0-40% of real failures; the latent classifier
                       # with imagined training fired on 92% of the sliders' (issue 5's note)

# diffusion policy pretraining on demonstrations (paper: MLP [512, 512, 512])
policy:
  backbone: mlp        # mlp | unet1d | transformer | gaussian
  denoising_steps: 20  # DDPM steps K
  schedule: cosine     # cosine | linear
  hidden: [256, 256, 256]
  obs_horizon: 1
  chunk: 4             # actions per chunk
  execute: 4           # actions executed per chunk (<= chunk)
  ema_decay: 0.995
  ema_start_epoch: 20
  lr: 1.0e-3           # paper: 1e-4 (over far more epochs); measured: 1e-4 underfits here (loss 0.15 vs 0.076, open_drawer base 0.20 vs 0.54)
  lr_final: 1.0e-5     # cosine decay target
  weight_decay: 1.0e-6
  batch: 256
  epochs: 200
  ddim_steps: null     # DDIM steps for act() (deterministic); null: DDPM over all K steps
  time_dim: 32         # sinusoidal timestep embedding size (even)
  unet_dims: [64, 128] # unet1d channels per level (one stride-2 downsample between levels)
  transformer_dim: 128 # transformer token width (a multiple of the heads)
  transformer_heads: 4
  transformer_layers: 2  # decoder layers: self-attention over action tokens + cross-attention to cond tokens

# PPO fine-tuning over the denoising chain, inside the world model (no simulator steps)
finetune:
  envs: 200            # imagined environments in parallel (paper: 50; imagination is cheap, updates are not)
  steps_per_iter: 18   # chunk steps per env per iteration (paper: 36)
  max_episode_steps: 72
  iterations: 20
  actor_lr: 1.0e-4     # paper: 1e-5 over many more iterations. Measured (validation starts 5000+, 4 skills x 50): 3e-4
                       # gave fine-tuned - base -3.0 pts where 1e-4 gave +2.0 (PPO's clip already binds on 28-31%)
  critic_lr: 1.0e-3
  critic_hidden: [256, 256, 256]
  gamma: 0.999
  gae_lambda: 0.95
  denoise_gamma: 0.99
  ft_denoising_steps: 5    # fine-tune the last K' denoising steps (paper: 10 of 20). Measured (validation starts 5000+,
                           # 8 x 50): fine-tuned - base -0.75 pts at 10 (and 1.7x the fine-tuning time), +3.75 at 5
  min_std: 0.1
  noise_clip: 3.0
  clip: 0.05           # PPO clip at the final denoising step (paper: ~0.01)
  clip_base: 0.005     # PPO clip at the first fine-tuned step, growing exponentially to clip (paper: 0.001)
  clip_rate: 3.0
  bc_alpha: 0.05
  target_kl: 0.1       # null: no early stopping on KL
                       # Measured (4 skills, validation starts): actor_lr 1e-3, clip 0.2, no KL stop, bc_alpha 0 -> real
                       # success -59 pts with the classifier, -60.5 with decoded_oracle; imagined success stays 54-100%
  update_epochs: 5
  minibatch: 3600      # (decision, denoising step) samples per PPO minibatch
  reward_scaling: true
  norm_adv: true       # normalise advantages per minibatch (DPPO's default). Measured false (validation starts 5000+,
                       # 4 skills x 50, the same base): fine-tuned - base +1.5 pts against +6.0; the policy moved half as
                       # far (approx-KL ~1e-4 vs 2e-4), on the drawers and sliders as on the lights
  critic_warmup_iters: 2
  play_starts: 0       # play frames meeting the skill's precondition, added to the demos' first frames (the env's
                       # reset distribution, as evaluation's). Measured (validation starts 5000+, 8 x 50, state
                       # dynamics): fine-tuned - base +9.75 pts with 0 (no skill fell), +4.75 with 500 (those start
                       # the gripper mid-play, where the eval never starts it)
  success_threshold: 0.5  # reward 1 and terminate when the classifier's P(success) at a chunk's end exceeds it. Measured
                          # (validation starts 5000+, 8 x 50): fine-tuned - base +0.5 pts at 0.9, +3.75 at 0.5
  success_frames: 1    # the classifier must fire on the last N imagined frames of a chunk (<= policy.execute)
  reward: classifier   # decoded_oracle: the skill's oracle on the decoded imagined scene, a privileged ablation. Measured
                       # (validation starts, 8 x 50): fine-tuned - base +3.0 pts with it, +3.0 with the classifier
  sample_latents: false   # the prior's modes. Measured (8 skills, validation starts 5000+): fine-tuned 60.5% with modes,
                          # 55.7% sampling the prior, base 61.7%; sampled futures predict better open loop (world_model.json)
  execution_noise: 0.0  # std of N(0, s^2) the imagined env adds to every executed action (action units; PPO's log-probs
                        # stay the chain's): only chunks that succeed with a margin pay. Measured (validation starts
                        # 5000+, 8 x 50, the same base): fine-tuned - base +3.25 pts at 0.15, +3.75 at 0; imagined success
                        # at the first iteration still .97-.99 on turn_off_led and turn_on_lightbulb
  dynamics: state      # state: imagine with the dynamics MLP (data/dynamics.pt), its frames filtered by the RSSM
                       # posterior (decoded_oracle then reads the imagined state's scene); rssm: with the world model's prior.
                       # Measured (validation starts 5000+, 8 x 50): fine-tuned - base +6.0 pts with state (no skill
                       # fell), -8.0 and +3.0 with rssm in the last two runs; held-out play scene MSE one chunk ahead
                       # .011 (MLP) vs .055 (RSSM prior modes) vs .069 (copy-last): bench/dynamics_probe.py
  binary_state: mean   # state dynamics: keep the regression's value of the lights (0/1 dims), or sample: draw them on/off
                       # with it as P(on). Measured (validation starts 5000+, 50 each): sample gave turn_off_led 58% and
                       # turn_on_led 66% against mean's 78% / 90% (base 78% / 82%): a drawn flip pays for uncertainty

# the online DPPO baseline: the finetune section's PPO (all its settings but envs and iterations) in the real
# simulator, with the skill's oracle as the reward. Its own section, so `dvc exp run -S online.*` re-runs only it
online:
  skills: [open_drawer, close_drawer, move_slider_left, move_slider_right,
           turn_on_lightbulb, turn_off_lightbulb, turn_on_led, turn_off_led]  # ~1 min/skill here; [] to skip
  iterations: 40       # x envs 10 x finetune.steps_per_iter 18 chunks of 4 actions: ~29k real env steps
  envs: 10             # default: its final policy 77% mean on the evaluation starts, base 80%. At the offline budget
                       # (-S online.envs=200 -S online.iterations=20, ~280k env steps, ~5.5 min per skill on one
                       # thread) it is the same PPO with a perfect model and reward: base 80.5% -> 96.5% (+16.0 pts)
                       # on the evaluation starts, 80.75% -> 93.75% (+13.0) on the validation starts 5000+

# evaluation in the real simulator from fixed start states
evaluate:
  episodes: 50
  start_seed: 1000     # episode i starts from seed start_seed + i
  max_steps: 72
  num_envs: 10
  render_episodes: 2   # episodes per policy rendered (static camera) and logged to MLflow as image strips
  register_policy: true  # register the fine-tuned policy (diwa-<skill>), alias "champion" when it beats the current one
  imagined_repeats: 4    # also imagine each policy from each real start (world model + classifier): imagined vs real
  sensitivity_noise: [0.3]  # also evaluate the base policy with N(0, 0.3) on every action, real and imagined: does
                           # imagination see that it got worse? ([] to skip; ~10 s per skill)
  branch_episodes: 10    # branch 10 real base episodes at every decision: chunk vs chunk + N(0, branch_noise^2), each
  branch_noise: 0.3      # followed by branch_follow_chunks policy chunks, real and imagined: do the two branches' real
  branch_follow_chunks: 2  # and imagined divergences correlate, do real outcome flips flip the reward? (14-23 s per skill)
