# Paper profile: the training setup of Shin et al. (RA-L 2022, Sec. VI-A) and of the official
# ThermalMonoDepth code (train.py and scripts/train_vivid_resnet18_*.sh). Meant for a GPU and
# the real ViViD dataset (point extract.raw_root at it); on 2 CPU cores it would take weeks.
# Apply it as an overlay (only the keys below change; docs/training.md has the other ways):
#   python tools/apply_profile.py profiles/paper.yaml --out params.paper.yaml
#   dvc exp run -S train.height=256 -S train.width=320 ...   (the same values, one -S each)
train:
  height: 256            # upstream trains on the 256x320 processed ViViD ("VIVID_256")
  width: 320
  batch_size: 4          # -b 4
  epochs: 200            # paper: 200 epochs
  epoch_size: 0          # upstream --epoch-size 0: one pass over the training groups per epoch
  lr: 1.0e-4             # official code 1e-4 (the paper's text says 1e-6)
  betas: [0.9, 0.999]    # upstream --momentum 0.9 --beta 0.999
  weight_decay: 0.0
  flip: true             # RandomHorizontalFlip + RandomScaleCrop (up to 15%)
  max_scale_crop: 0.15
  device: auto
loss:
  lambda_gc: 0.5         # paper: lambda_gc 0.5, lambda_sm 0.1, gamma 0.85 (the official code's
  lambda_sm: 0.1         # default -s is 0.01; the paper's value is used here)
  ssim_weight: 0.85
  num_scales: 1          # --num-scales 1
mapping:
  n_bins: 30             # --rearrange-bin 30
  clip_limit:            # --clahe-clip 3 (indoor) / 2 (outdoor)
    indoor: 3.0
    outdoor: 2.0
  tile_grid: 8
  interval: 5            # --interval 5, --sequence-length 3
  sequence_length: 3
extract:
  height: 256
  width: 320
model:
  alignment_levels: auto # not the paper's: the default pose_prior's rotation alignment, as deep as a 256x320
                         # frame allows (6 levels; 3, tuned at 64x80, leave a tail of failed alignments here:
                         # indoor val 90th percentile 0.115 -> 0.029 rad, docs/training.md)
