# thermodepth pipeline. Paths are CLI arguments here; hyperparameters come from params.yaml.
# Each stage depends on its own script, the library modules it uses, and its params by key.
stages:
  synthesize:
    cmd: python pipeline/synthesize.py data/raw/synthetic
    deps:
      # the synth modules that shape the data (not synth/figure.py: a docs figure only)
      - pipeline/synthesize.py
      - src/thermodepth/camera.py
      - src/thermodepth/shapes.py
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
      - src/thermodepth/vivid.py         # the ViViD sequence names rendered
      - src/thermodepth/params.py
      - src/thermodepth/config.py
      - src/thermodepth/fileio.py
      - src/thermodepth/parallel.py
      - src/thermodepth/stage.py
    params:                   # every synth key that changes the data (not workers)
      - synth.seed
      - synth.layout
      - synth.street
      - synth.height
      - synth.width
      - synth.frames_per_sequence
      - synth.fps
      - synth.num_val_sequences
      - synth.netd
      - synth.blur_sigma
      - synth.sensor
      - synth.depth_range
    outs:
      - data/raw/synthetic

  extract:
    # single quotes: raw_root is a path, never shell syntax (params.py refuses a ' inside it)
    cmd: python pipeline/extract.py '${extract.raw_root}' data/processed
    deps:
      - pipeline/extract.py
      - src/thermodepth/camera.py
      - src/thermodepth/shapes.py
      - src/thermodepth/data
      - src/thermodepth/vivid.py
      - src/thermodepth/params.py
      - src/thermodepth/config.py
      - src/thermodepth/fileio.py
      - src/thermodepth/parallel.py
      - src/thermodepth/stage.py
      - ${extract.raw_root}
    params:                   # every extract key that changes the output (not workers)
      - extract.raw_root
      - extract.format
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
        - src/thermodepth/cpu_kernels.py
        - src/thermodepth/models.py
        - src/thermodepth/rotation_alignment.py
        - src/thermodepth/losses.py
        - src/thermodepth/geometry.py
        - src/thermodepth/metrics.py
        - src/thermodepth/metric_keys.py
        - src/thermodepth/predict.py
        - src/thermodepth/mapcache.py
        - src/thermodepth/mapping.py
        - src/thermodepth/parallel.py
        - src/thermodepth/tracking.py
        - src/thermodepth/serving.py
        - src/thermodepth/viz.py
        - src/thermodepth/data
        - src/thermodepth/camera.py
        - src/thermodepth/shapes.py
        - src/thermodepth/params.py
        - src/thermodepth/config.py
        - src/thermodepth/fileio.py
        - src/thermodepth/stage.py
        - data/processed
        - data/mapped/${item}
      params:                 # the mapping params reach training through the cache dep
        - model               # every model and loss key changes the weights
        - loss
        - train.mode          # the train keys that change the weights (not device, num_workers,
        - train.seed          # num_val_images: the MLflow panel; keep_previous: old checkpoints)
        - train.height
        - train.width
        - train.batch_size
        - train.epochs
        - train.epoch_size
        - train.lr
        - train.betas
        - train.weight_decay
        - train.flip
        - train.max_scale_crop
        - train.loss_image_order
        - train.pose_lr_scale
        - train.threads
        - train.cpu_kernels   # the kernels' float order changes the weights
        - train.distributed.world_size  # the shards change the weights (not backend: transport)
        - train.distributed.batch_norm
        - eval.min_depth      # validation depth caps (best_depth selection); no other eval key
        - eval.max_depth.${item}
      outs:
        - checkpoints/${item}:
            persist: true     # kept across runs so a killed run resumes from last.pt
        # the full record (labels, every metric, baselines): the summary stage reads it
        - metrics/train_${item}.json:
            cache: false
        # per-epoch curves as data (written beside --metrics); top-level plots: below
        - metrics/train_${item}.tsv:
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
        - src/thermodepth/evaluation/__init__.py
        - src/thermodepth/evaluation/common.py
        - src/thermodepth/evaluation/depth.py
        - src/thermodepth/metric_keys.py
        - src/thermodepth/vivid.py
        - src/thermodepth/predict.py
        - src/thermodepth/metrics.py
        - src/thermodepth/checkpoint.py
        - src/thermodepth/cpu_kernels.py
        - src/thermodepth/models.py
        - src/thermodepth/rotation_alignment.py
        - src/thermodepth/geometry.py
        - src/thermodepth/mapping.py
        - src/thermodepth/tracking.py
        - src/thermodepth/serving.py
        - src/thermodepth/viz.py
        - src/thermodepth/data
        - src/thermodepth/camera.py
        - src/thermodepth/shapes.py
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
      outs:
        # the full record (labels, sequence lists, every metric): report and summary read it
        - metrics/depth_${item}.json:
            cache: false
      plots:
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
        - src/thermodepth/evaluation/__init__.py
        - src/thermodepth/evaluation/common.py
        - src/thermodepth/evaluation/pose.py
        - src/thermodepth/evaluation/two_view.py
        - src/thermodepth/metric_keys.py
        - src/thermodepth/vivid.py
        - src/thermodepth/predict.py
        - src/thermodepth/metrics.py
        - src/thermodepth/checkpoint.py
        - src/thermodepth/cpu_kernels.py
        - src/thermodepth/models.py
        - src/thermodepth/rotation_alignment.py
        - src/thermodepth/geometry.py
        - src/thermodepth/mapping.py
        - src/thermodepth/tracking.py
        - src/thermodepth/serving.py
        - src/thermodepth/viz.py
        - src/thermodepth/data
        - src/thermodepth/camera.py
        - src/thermodepth/shapes.py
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
      outs:
        # the full record (labels, trajectories, every metric): report and summary read it
        - metrics/pose_${item}.json:
            cache: false
      plots:
        - docs/figures/trajectory_${item}.png:
            cache: false

  report:
    cmd: python pipeline/report.py metrics docs/results.md
    deps:                     # JSON in, Markdown out: no network, geometry or torch
      - pipeline/report.py
      - src/thermodepth/report.py
      - src/thermodepth/metric_keys.py
      - src/thermodepth/vivid.py
      - src/thermodepth/fileio.py
      - src/thermodepth/stage.py
      - metrics/depth_indoor.json
      - metrics/depth_outdoor.json
      - metrics/pose_indoor.json
      - metrics/pose_outdoor.json
    outs:
      - docs/results.md:
          cache: false

  ablation_report:            # Table III on the synthetic benchmark (issue 16): the grid runs beside the
    cmd: >-                   # pipeline (`python tools/ablation.py ablations/table3.yaml`, ~1.5 h on 2 cores),
      python pipeline/ablation_report.py ablations/table3.yaml ablations/table3.runs.json
      metrics/mapping_analysis.json docs/results_table3.md docs/figures/ablation_table3.png
    deps:                     # its gathered results are committed; JSON in, Markdown and a PNG out
      - pipeline/ablation_report.py
      - src/thermodepth/ablation.py
      - src/thermodepth/config.py
      - src/thermodepth/metric_keys.py
      - src/thermodepth/vivid.py
      - src/thermodepth/viz.py
      - src/thermodepth/fileio.py
      - src/thermodepth/stage.py
      - ablations/table3.yaml
      - ablations/table3.runs.json
      - metrics/mapping_analysis.json
    outs:
      - docs/results_table3.md:
          cache: false
    plots:
      - docs/figures/ablation_table3.png:
          cache: false

  summary:
    cmd: python pipeline/summarize.py metrics metrics/summary.json metrics/timing.json
    deps:
      - pipeline/summarize.py
      - src/thermodepth/summary.py
      - src/thermodepth/metric_keys.py
      - src/thermodepth/vivid.py
      - src/thermodepth/params.py
      - src/thermodepth/config.py
      - src/thermodepth/fileio.py
      - src/thermodepth/stage.py
      - metrics/depth_indoor.json
      - metrics/depth_outdoor.json
      - metrics/pose_indoor.json
      - metrics/pose_outdoor.json
      - metrics/train_indoor.json
      - metrics/train_outdoor.json
      - metrics/train_indoor.tsv
      - metrics/train_outdoor.tsv
    metrics:                  # what `dvc exp show` / `dvc metrics diff` compare: flat numbers
      - metrics/summary.json:
          cache: false
      - metrics/timing.json:  # training wall time: machine-dependent, kept apart from results
          cache: false

  # Documentation figures of the synthetic source and of the mapping methods: rendered in memory
  # from params (no data deps), so they follow the params and the code instead of going stale.
  synth_figure:
    cmd: python pipeline/synth_figure.py docs/figures/synth_overview.png
    deps:
      - pipeline/synth_figure.py
      - src/thermodepth/camera.py
      - src/thermodepth/shapes.py
      - src/thermodepth/synth
      - src/thermodepth/data/__init__.py
      - src/thermodepth/data/layout.py
      - src/thermodepth/vivid.py
      - src/thermodepth/viz.py
      - src/thermodepth/params.py
      - src/thermodepth/config.py
      - src/thermodepth/fileio.py
      - src/thermodepth/parallel.py
      - src/thermodepth/stage.py
    params:                   # every synth key that changes the data (not workers)
      - synth.seed
      - synth.layout
      - synth.street
      - synth.height
      - synth.width
      - synth.frames_per_sequence
      - synth.fps
      - synth.num_val_sequences
      - synth.netd
      - synth.blur_sigma
      - synth.sensor
      - synth.depth_range
    plots:
      - docs/figures/synth_overview.png:
          cache: false

  mapping_figure:
    cmd: >-
      python pipeline/mapping_figure.py docs/figures/mapping_analysis.png docs/mapping_analysis.md
      --metrics metrics/mapping_analysis.json
    deps:
      - pipeline/mapping_figure.py
      - src/thermodepth/camera.py
      - src/thermodepth/shapes.py
      - src/thermodepth/mapping_analysis.py
      - src/thermodepth/mapping.py
      - src/thermodepth/mapcache.py
      - src/thermodepth/geometry.py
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
      - src/thermodepth/data
      - src/thermodepth/vivid.py
      - src/thermodepth/viz.py
      - src/thermodepth/params.py
      - src/thermodepth/config.py
      - src/thermodepth/fileio.py
      - src/thermodepth/parallel.py
      - src/thermodepth/stage.py
    params:                   # all methods are measured: not mapping.method
      - synth.seed
      - synth.layout
      - synth.street
      - synth.height
      - synth.width
      - synth.frames_per_sequence
      - synth.fps
      - synth.num_val_sequences
      - synth.netd
      - synth.blur_sigma
      - synth.sensor
      - synth.depth_range
      - mapping.n_bins
      - mapping.clip_limit
      - mapping.tile_grid
      - mapping.sequence_length
      - mapping.interval
      - extract.min_speed
    outs:
      - docs/mapping_analysis.md:
          cache: false
      - metrics/mapping_analysis.json:   # the table's numbers (a full record, not a DVC metric)
          cache: false
    plots:
      - docs/figures/mapping_analysis.png:
          cache: false

# Training curves as data: `dvc plots diff` overlays experiments (x: epoch). The PNGs stay as
# the stages' own plots (every PNG a stage writes is a `plots:` entry, cache: false).
plots:
  - val_abs_rel:
      x: epoch
      y:
        metrics/train_indoor.tsv: [abs_rel, layout_prior_abs_rel]
        metrics/train_outdoor.tsv: [abs_rel, layout_prior_abs_rel]
      title: validation AbsRel per epoch (model vs layout prior)
  - val_pose:
      x: epoch
      y:
        metrics/train_indoor.tsv: [ate, re, static_ate]
        metrics/train_outdoor.tsv: [ate, re, static_ate]
      title: validation ATE / RE per epoch (model vs static camera)
  - train_loss:
      x: epoch
      y:
        metrics/train_indoor.tsv: [loss]
        metrics/train_outdoor.tsv: [loss]
      title: mean training loss per epoch
