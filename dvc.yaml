# thermodepth pipeline. Paths are CLI arguments here; hyperparameters come from params.yaml.
# Each stage depends on its own script, the library modules it uses, and its params by key.
stages:
  synthesize:
    cmd: python pipeline/synthesize.py data/raw/synthetic
    deps:
      # the synth modules that shape the data (not synth/figure.py: a docs figure only)
      - pipeline/synthesize.py
      - src/thermodepth/synth/__init__.py
      - src/thermodepth/synth/dataset.py
      - src/thermodepth/synth/navigation.py
      - src/thermodepth/synth/radiometry.py
      - src/thermodepth/synth/render.py
      - src/thermodepth/synth/scenes.py
      - src/thermodepth/synth/sensor.py
      - src/thermodepth/synth/sequences.py
      - src/thermodepth/synth/spaces.py
      - src/thermodepth/synth/trajectories.py
      - src/thermodepth/data/__init__.py
      - src/thermodepth/data/layout.py
      - src/thermodepth/data/splits.py   # the ViViD sequence names rendered
      - src/thermodepth/params.py
      - src/thermodepth/config.py
      - src/thermodepth/fileio.py
      - src/thermodepth/parallel.py
      - src/thermodepth/stage.py
    params:
      - synth
    outs:
      - data/raw/synthetic

  extract:
    # single quotes: raw_root is a path, never shell syntax (params.py refuses a ' inside it)
    cmd: python pipeline/extract.py '${extract.raw_root}' data/processed
    deps:
      - pipeline/extract.py
      - src/thermodepth/data
      - src/thermodepth/params.py
      - src/thermodepth/config.py
      - src/thermodepth/fileio.py
      - src/thermodepth/parallel.py
      - src/thermodepth/stage.py
      - ${extract.raw_root}
    params:                   # every extract key that changes the output (not workers)
      - extract.raw_root
      - extract.height
      - extract.width
      - extract.min_speed
      - extract.protocol
      - extract.well_lit_frames   # a path: if you set it, also list that file under deps
    outs:
      - data/processed

  map:
    foreach: [indoor, outdoor]
    do:
      cmd: python pipeline/map_groups.py data/processed data/mapped/${item} --scene ${item}
      deps:
        - pipeline/map_groups.py
        - src/thermodepth/mapping.py
        - src/thermodepth/mapcache.py
        - src/thermodepth/data
        - src/thermodepth/params.py
        - src/thermodepth/config.py
        - src/thermodepth/fileio.py
        - src/thermodepth/parallel.py
        - src/thermodepth/stage.py
        - data/processed
      params:                 # every mapping key that changes the cache (not workers); only this
        - mapping.method      # scene's clip limit, so editing the other scene's leaves it cached
        - mapping.n_bins
        - mapping.clip_limit.${item}
        - mapping.tile_grid
        - mapping.sequence_length
        - mapping.interval
      outs:
        - data/mapped/${item}

  train:
    foreach: [indoor, outdoor]
    do:
      cmd: >-
        python pipeline/train.py data/processed data/mapped/${item} checkpoints/${item}
        --scene ${item} --metrics metrics/train_${item}.json
        --figure docs/figures/train_${item}.png
      deps:
        - pipeline/train.py
        - src/thermodepth/training
        - src/thermodepth/checkpoint.py
        - src/thermodepth/models.py
        - src/thermodepth/losses.py
        - src/thermodepth/geometry.py
        - src/thermodepth/metrics.py
        - src/thermodepth/predict.py
        - src/thermodepth/mapcache.py
        - src/thermodepth/mapping.py
        - src/thermodepth/parallel.py
        - src/thermodepth/tracking.py
        - src/thermodepth/viz.py
        - src/thermodepth/data
        - src/thermodepth/params.py
        - src/thermodepth/config.py
        - src/thermodepth/fileio.py
        - src/thermodepth/stage.py
        - data/processed
        - data/mapped/${item}
      params:                 # the mapping params reach training through the cache dep
        - model
        - loss
        - train
        - eval.min_depth      # validation depth caps (best_depth selection); no other eval key
        - eval.max_depth.${item}
      outs:
        - checkpoints/${item}:
            persist: true     # kept across runs so a killed run resumes from last.pt
      metrics:
        - metrics/train_${item}.json:
            cache: false
      plots:
        - docs/figures/train_${item}.png:
            cache: false

  eval_depth:
    foreach: [indoor, outdoor]
    do:
      cmd: >-
        python pipeline/eval_depth.py data/processed checkpoints/${item} --scene ${item}
        --metrics metrics/depth_${item}.json --figure docs/figures/depth_${item}.png
      deps:
        - pipeline/eval_depth.py
        - src/thermodepth/evaluation.py
        - src/thermodepth/predict.py
        - src/thermodepth/metrics.py
        - src/thermodepth/checkpoint.py
        - src/thermodepth/models.py
        - src/thermodepth/geometry.py
        - src/thermodepth/mapping.py
        - src/thermodepth/tracking.py
        - src/thermodepth/viz.py
        - src/thermodepth/data
        - src/thermodepth/params.py
        - src/thermodepth/config.py
        - src/thermodepth/fileio.py
        - src/thermodepth/stage.py
        - data/processed
        - checkpoints/${item}
      params:                 # the mapping of the figure comes from the checkpoint's own params
        - eval.min_depth
        - eval.max_depth.${item}
        - eval.checkpoint
        - eval.num_figure_frames
        - eval.batch_size
        - eval.device
      metrics:
        - metrics/depth_${item}.json:
            cache: false
      outs:
        - docs/figures/depth_${item}.png:
            cache: false

  eval_pose:
    foreach: [indoor, outdoor]
    do:
      cmd: >-
        python pipeline/eval_pose.py data/processed checkpoints/${item} --scene ${item}
        --metrics metrics/pose_${item}.json --figure docs/figures/trajectory_${item}.png
      deps:
        - pipeline/eval_pose.py
        - src/thermodepth/evaluation.py
        - src/thermodepth/predict.py
        - src/thermodepth/metrics.py
        - src/thermodepth/checkpoint.py
        - src/thermodepth/models.py
        - src/thermodepth/geometry.py
        - src/thermodepth/mapping.py
        - src/thermodepth/tracking.py
        - src/thermodepth/viz.py
        - src/thermodepth/data
        - src/thermodepth/params.py
        - src/thermodepth/config.py
        - src/thermodepth/fileio.py
        - src/thermodepth/stage.py
        - data/processed
        - checkpoints/${item}
      params:
        - eval.pose_checkpoint
        - eval.pose_snippet
        - eval.batch_size
        - eval.device
      metrics:
        - metrics/pose_${item}.json:
            cache: false
      plots:
        - docs/figures/trajectory_${item}.png:
            cache: false

  report:
    cmd: python pipeline/report.py metrics docs/results.md
    deps:                     # evaluation.py holds the table layout; it imports the rest
      - pipeline/report.py
      - src/thermodepth/evaluation.py
      - src/thermodepth/predict.py
      - src/thermodepth/metrics.py
      - src/thermodepth/checkpoint.py
      - src/thermodepth/models.py
      - src/thermodepth/geometry.py
      - src/thermodepth/mapping.py
      - src/thermodepth/tracking.py
      - src/thermodepth/viz.py
      - src/thermodepth/data
      - src/thermodepth/params.py
      - src/thermodepth/config.py
      - src/thermodepth/fileio.py
      - src/thermodepth/stage.py
      - metrics/depth_indoor.json
      - metrics/depth_outdoor.json
      - metrics/pose_indoor.json
      - metrics/pose_outdoor.json
    outs:
      - docs/results.md:
          cache: false
