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
