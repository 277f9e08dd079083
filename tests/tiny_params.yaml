# The tiny scale: the default DAG's code paths with every loop cut short (tests/test_pipeline.py, scripts/faults.py).
# Each section here updates params.yaml's section of the same name.
play: {episodes: 3, steps_per_episode: 60}
demos: {skills: [open_drawer, turn_on_led], episodes: 3}
world_model: {deter: 32, stoch: 4, classes: 4, hidden: 32, batch: 4, seq_len: 16, steps: 100, val_every: 50,
              checkpoint_every: 25, eval_context: 4, eval_horizons: [1, 2, 4, 8], eval_windows: 8}
dynamics: {hidden: 32, layers: 2, steps: 20, batch: 64, eval_chunks: 2, members: 2}
classifier: {embed: [32], head: [32], embed_dim: 16, steps: 30, batch: 32}
policy: {hidden: [32, 32], denoising_steps: 6, epochs: 3, batch: 32, ema_start_epoch: 1}
finetune: {envs: 4, steps_per_iter: 3, max_episode_steps: 12, iterations: 2, critic_hidden: [32],
           ft_denoising_steps: 3, minibatch: 16, update_epochs: 2, critic_warmup_iters: 1}
online: {skills: [turn_on_led], iterations: 3, envs: 2}
evaluate: {episodes: 3, num_envs: 2, max_steps: 12, render_episodes: 1}
gate: {episodes: 3, repeats: 2, noise: [0.3]}
language: {horizon: 4, execute: 2, plan_state_dim: 4, model_dim: 16, text_dim: 16, heads: 2, time_dim: 8,
           denoising_steps: 4, ddim_steps: 2, epochs: 2, batch: 64, baseline_epochs: 2, finetune_envs: 4, chains: 2, chain_length: 2}
