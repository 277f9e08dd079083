# The diwa DAG: the single source of truth of the pipeline (the Prefect flow reads it).
# Stage commands run `python` from the environment `make setup` creates; params: lists are
# precise so that a change to one section re-runs only the stages that read it.
stages:
  collect_play:
    cmd: python -m stages.collect_play
    deps:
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
    deps:
      - data/play.hdf5
      - src/diwa/world_model
      - src/diwa/data/sequences.py
      - stages/train_world_model.py
    params:
      - seed
      - device
      - world_model
    outs:
      - data/world_model.pt
    metrics:
      - data/metrics/world_model.json:
          cache: false
    plots:
      - data/plots/world_model_open_loop.png:
          cache: false

  encode_demos:
    foreach: ${demos.skills}
    do:
      cmd: python -m stages.encode_demos --skill ${item}
      deps:
        - data/world_model.pt
        - data/demos/${item}.hdf5
        - src/diwa/world_model
        - stages/encode_demos.py
      params:
        - device
      outs:
        - data/latents/${item}.hdf5
      metrics:
        - data/metrics/latents/${item}.json:
            cache: false
