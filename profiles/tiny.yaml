# Tiny profile: the whole pipeline in about a minute on 2 cores, for the end-to-end test
# (tests/test_pipeline_e2e.py) and for a quick smoke on a new machine:
#   python tools/apply_profile.py profiles/tiny.yaml --out /tmp/params.yaml
# Only the keys listed here change; everything else stays as in params.yaml.
synth:
  height: 64
  width: 80
  frames_per_sequence:
    indoor: 40
    outdoor: 40
  num_val_sequences: 1
extract:
  height: 64
  width: 80
mapping:
  interval: 2
train:
  height: 48
  width: 64
  batch_size: 2
  epochs: 2
  epoch_size: 2
  num_val_images: 1
eval:
  num_figure_frames: 1
