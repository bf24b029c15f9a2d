# Upstream profile: the training signal of the official ThermalMonoDepth code (train.py,
# common/loss/*, scripts/train_vivid_resnet18_*.sh), every documented deviation of ours switched
# to the official behaviour (docs/upstream.md has one row per switch and the evidence).
# Apply it as an overlay (only the keys below change):
#   python tools/apply_profile.py profiles/upstream.yaml --out params.upstream.yaml
# Combine with profiles/paper.yaml for upstream's resolution and epochs on a GPU.
loss:
  image_normalization: upstream   # Normalize(0.45, 0.225) of the mapped image for every loss term
  out_of_view: zero               # out-of-image samples exactly 0, no gradient (padding zeros)
  padding_mode: zeros
  smoothness: all_depth           # mean-normalized depth of target and both references
  lambda_sm: 0.01                 # the official scripts' -s default (the paper says 0.1)
  lambda_gc: 0.5
  ssim_weight: 0.85
  mean_over: masked_points        # L_rec and L_gc divided by |V_p & M_sp| (mean_on_mask)
  static_mask_ssim: always        # unwarped side of the auto-mask always with SSIM
  with_ssim: true
  with_mask: true
  with_auto_mask: true
  num_scales: 1
train:
  loss_image_order: augment_then_map  # map (local window, TCTR, CLAHE) after flip/scale-crop/resize
  lr: 1.0e-4
model:
  pose_net: concat_squeeze        # DispPoseResNet: both frames' deepest features concatenated, one 1024->256 squeeze
  encoder_bn_updates: upstream    # BN running statistics as after the 11 encoder passes of a step
  pose_scale: 0.01
  pose_inputs: both_orders        # pose(tgt, ref) and pose(ref, tgt) predicted separately (compute_pose_with_inv)
  pose_prior: none                # the pose vector is the network output alone (no rotation by image alignment)
  pose_input_scale: 1             # one resolution for both networks
  input_normalization: fixed      # (raw / 2^14 - 0.45) / 0.225 (ArrayToTensor(max_value=2**14) + Normalize)
  input_units: counts14           # ViViD's 14-bit counts (max_value=2**14 above)
