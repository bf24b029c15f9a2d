# thermodepth hyperparameters: one section per stage, every key required and typed
# (schema: src/thermodepth/params.py). Editing a key reruns only the stages that use it.

synth:                      # synthetic raw-thermal ViViD-layout source (stages: synthesize; synth_figure, mapping_figure)
  seed: 0                   # master seed; each sequence derives its own seed from it and its name
  layout: shared_space      # shared_space: one indoor space + one street per dataset from the master seed, every sequence (val, test too)
                            # a trajectory through them, the condition changes temperatures only (ViViD's recording protocol; upstream
                            # trains on real ViViD) | unseen_rooms: a random room/street per sequence (the former default, bit for bit)
  street: straight          # the shared street (shared_space only): straight = one straight street, drives turn <= 4.5 deg/s
                            # (every result so far) | crossing = a crossroads every drive turns at (15-20 deg/s, docs/synth.md)
  height: 256               # rendered thermal height (px)
  width: 320                # rendered thermal width (px)
  frames_per_sequence:      # raw frames per sequence, per scene type, before extract's speed subsampling (15 s at 20 fps:
    indoor: 300             # turns, slow parts, new headings; ViViD's are 500-3000+). Synthesize ~1-2 min on 2 cores (docs/synth.md)
    outdoor: 300
  fps: 20.0                 # frame rate (Hz): frame i is at time i/fps; avg_velocity is in m/s. With
                            # interval 5 a group spans 0.25 s: motion inside the photometric basin (docs/training.md)
  num_val_sequences: 2      # extra validation-only sequences per scene type (indoor_val1, ...)
  netd: 0.05                # temporal noise, kelvin (NETD ~50 mK); fixed-pattern noise scales with it
  blur_sigma: 0.7           # optics PSF, Gaussian standard deviation in pixels (0: none)
  sensor: flir14            # camera response (docs/synth.md "Sensor responses"): flir14 = FLIR-style Planck response, 14-bit counts,
                            # ~4100 at 20 C, ~70 counts/K (ViViD-like; every result so far) | lepton14 = Lepton-3-like 14-bit counts,
                            # other gain/offset (~3100 at 20 C, ~28 counts/K) | tlinear16 = radiometric TLinear, 16-bit, 0.01 K per level
  depth_range:              # GT depth sensor range (m); farther surfaces get depth 0 (no measurement)
    indoor: 20.0
    outdoor: 100.0
  workers: 2                # parallel processes over sequences

extract:                    # raw ViViD layout -> processed layout (stage: extract; min_speed: mapping_figure)
  raw_root: data/raw/synthetic  # raw ViViD-layout root (or an already-processed ViViD root); point at the real dataset here
  format: vivid             # layout of raw_root: vivid (raw or processed ViViD; upstream) | vividpp (ViViD++ via its process_img.py) |
                            # ms2 (MS2 devkit layout) | folder (<scene>_<name>/<n>.png + intrinsics.yaml, no GT); docs/datasets.md
  height: 256               # processed thermal height (px); K is scaled accordingly
  width: 320                # processed thermal width (px)
  min_speed: 0.15           # keep a frame once the sum of avg_velocity values since the last kept one exceeds this (upstream: 0.15)
  protocol: default         # default: validate on <scene>_val* sequences, else on one held-out training sequence; paper: upstream's val lists (test sequences)
  well_lit_frames: null     # optional path to a frame list (numbers or stems) of the well-lit part of indoor_robust_varying -> sequence indoor_robust_varying_lit
  workers: 2                # parallel processes over sequences (1: in-process)

mapping:                    # group-wise thermal mapping cache (stage: map; all keys but method: mapping_figure)
  method: tctr_lde          # tctr_lde (paper) | tctr | raw | local_window | per_frame
  n_bins: 30                # TCTR histogram bins N_bin (paper: 30)
  clip_limit:               # CLAHE clip limit epsilon per scene type (paper: indoor 3, outdoor 2)
    indoor: 3.0
    outdoor: 2.0
  tile_grid: 8              # CLAHE tiles per side (paper: 8x8)
  sequence_length: 3        # frames per group, odd: target t and references t + interval*j, |j| <= (L-1)/2 (upstream: 3)
  interval: 5               # frames between target and each reference, after subsampling (upstream: 5)
  workers: 2                # parallel processes over sequences (does not change the cache: no DVC param)

model:                      # depth and pose networks (docs/upstream.md: pose network switches)
  encoder: resnet18         # resnet18 (paper) | resnet50
  pretrained_weights: null  # optional local torchvision-format ImageNet state dict (.pth); never downloaded
  input_units: counts14     # what the training data's raw uint16 values are: counts14 = 14-bit raw counts (ViViD's FLIR, Lepton 3 raw;
                            #   default) | counts16 = 16-bit raw counts | centikelvin = radiometric TLinear, 0.01 K per level (Lepton 3.5,
                            #   Boson). The fixed normalization's full scale (2^14 | 2^16 | 2^16); stored in the checkpoint, `infer` checks
                            #   input against it (docs/inference.md "Sensor value conventions")
  input_normalization: robust # network input from raw values: fixed = (raw / full scale - input_mean) / input_std, full scale 2^14 for
                            #   counts14 (paper, official code) | robust = per frame asinh((raw - median) / IQR) (camera independent; the
                            #   default since session 10: at 8 x 80 iterations val AbsRel indoor 0.2667 +- 0.0043 vs 0.2753 +- 0.0008, outdoor
                            #   0.2159 +- 0.0155 vs 0.2198 +- 0.0045, seeds 0-2; docs/training.md "Budget")
  input_mean: 0.45          # fixed: network input = (raw / full scale - input_mean) / input_std
  input_std: 0.225         # (one mean/std for the single thermal channel)
  # pose_net (paper Sec. V-A: shared encoder + Monodepth2 pose decoder, either of the first two fits):
  #   squeeze_each = shared encoder, each frame's deepest map squeezed 512->256, then concatenated (Monodepth2's own "shared"; 1.90M params) |
  #   concat_squeeze = shared encoder, both frames' maps concatenated, then one 1024->256 squeeze (upstream code's DispPoseResNet; 1.44M) |
  #   separate_encoder = own ResNet with the 2 frames stacked at conv1, early fusion (SC-SfMLearner; upstream's unused PoseResNet; 12.49M)
  pose_net: concat_squeeze
  pose_scale: 0.03          # pose vector = pose_scale * raw decoder output (Monodepth2 / upstream: 0.01; 0.03 measured best
                            #   on val with the two switches below, docs/training.md "The recipe that learns outdoors")
  pose_inputs: time_ordered # both_orders = pose(tgt, ref) and pose(ref, tgt) as two predictions (upstream, SC-SfMLearner) |
                            #   time_ordered = one prediction per pair, earlier frame first, the other direction its exact inverse
                            #   (as the pose evaluation calls it, frame i then i+1; docs/training.md: time order)
  pose_prior: rotation_from_alignment  # none = the pose vector is the network's output (paper, upstream) | rotation_alignment = the
                            #   network's pose composed after a rotation estimated by direct image alignment of the pair (pure-rotation
                            #   homography, coarse-to-fine Gauss-Newton; no learning, no gradient): the network predicts the translation
                            #   and a residual rotation | rotation_from_alignment = the rotation is the estimate's alone, the network
                            #   predicts the translation (default since session 6: val RE 8x below the static camera's indoors, where the
                            #   pose network alone learned no rotation; thermodepth.rotation_alignment, Bian et al. 2020's weak
                            #   rectification; docs/training.md "Rotation by image alignment") | derotated_pair = the same rotation, and
                            #   the pose network (separate_encoder only) sees the reference warped onto the target's orientation, so the
                            #   pair differs by the translation's parallax alone (session 8: no gain, docs/training.md "Translation")
  pose_input_scale: 1       # pose network input at this multiple of train.height x width (1, 2 or 4; > 1 needs pose_net
                            #   separate_encoder; the official code: 1, one resolution for both networks; session 8: 2 gave no gain
                            #   at 64x80, docs/training.md "Translation")
  alignment_levels: 3       # pyramid levels of that rotation alignment (any pose_prior but none): an integer >= 1 | auto = as deep as the
                            #   frame allows (coarsest level 8-15 px a side: 4 at 64x80, 6 at 256x320). At 64x80 a wash (indoor val, training
                            #   gap: median error 0.0068 rad either way); at 256x320 3 levels leave failures (90th percentile 0.115 rad vs 0.029
                            #   with auto): use auto above 64x80 (profiles/paper.yaml does; docs/training.md "Rotation by image alignment")
  encoder_bn_updates: upstream  # once = each frame updates the shared encoder's batch-norm running stats once per step (3x) |
                            #   upstream = 11x per step in upstream's order (3 depth + 8 pose passes; replayed without gradient).
                            #   Training outputs and gradients are identical; only eval-mode networks differ. No effect with separate_encoder

loss:                       # self-supervised loss, Eq. (3)-(9)
  ssim_weight: 0.85         # gamma in Eq. (4)
  lambda_gc: 0.5            # geometric consistency weight (paper: 0.5)
  lambda_sm: 0.01           # smoothness weight (official scripts: 0.01, the default here; paper text: 0.1)
  with_ssim: true           # SSIM term in L_pe
  with_mask: true           # M_gp = 1 - G_diff weighting
  with_auto_mask: true      # M_sp static-pixel mask (Eq. 8; upstream: on). Off from session 5 to 7 (with the pose network's own
                            #   rotation it let the translation settle with either sign); with rotation_from_alignment it no longer
                            #   hurts (seeds 0-2), docs/training.md "The static-pixel mask with the rotation prior"
  num_scales: 1             # decoder scales used in the loss (upstream: 1)
  padding_mode: zeros       # grid_sample padding for warping: zeros | border
  mean_over: masked_points   # denominator of L_rec, L_gc: valid_points = |V_p| (Eq. 7, 9) | masked_points = |V_p & M_sp| (upstream code)
  image_normalization: upstream # image every loss term sees: unit = mapped/255 in [0, 1] | upstream = (mapped/255 - 0.45)/0.225, the official Normalize (L1 clamp, SSIM constants, edge weights, auto-mask all on it)
  out_of_view: zero        # warp samples of points outside the ref image: blend = bilinear border/padding mix, with gradient | zero = exactly 0, no gradient (upstream; needs padding_mode zeros)
  smoothness: all_depth  # L_sm on: target_disparity = mean-normalized target disparity (paper Eq. 5) | all_depth = mean-normalized depth of target + both references, summed (upstream code; its scripts use lambda_sm 0.01)
  static_mask_ssim: always    # auto-mask M_sp's unwarped error L_pe(I_t, I_s): as_pe = same L_pe as the warped side (Eq. 9) | always = always with SSIM (upstream code; differs only when with_ssim is false)
  min_valid_fraction: 0.05  # a pair term with fewer valid pixels than this fraction is counted as degenerate (logged)
  silog_lambda: 0.5         # supervised mode: scale-invariant log loss weight (Eigen et al. 2014: 0.5; 1 = fully scale invariant)

train:                      # training loop (stage: train); paper setup: profiles/paper.yaml, docs/training.md
  mode: self_supervised     # self_supervised (paper, Eq. 3) | supervised (GT depth, scale-invariant log loss: upper bound)
  seed: 0                   # seeds torch, numpy and augmentation (same seed -> same metrics)
  device: auto              # auto (cuda if available) | cpu | cuda
  height: 64                # training resolution, multiple of 8 (paper profile: 256); sized for the 2-core CPU budget
  width: 80                 # (paper profile: 320)
  batch_size: 4             # paper: 4
  epochs: 8                 # paper: 200. 8 x 80 = 640 iterations (session 10; 5 before): val AbsRel over seeds 0-2 indoor
                            #   0.2810 -> 0.2753, outdoor 0.2313 -> 0.2198 (docs/training.md "Budget"); make repro ~16-19 min
  epoch_size: 80            # iterations per epoch (0: one pass over the training groups, upstream's default)
  lr: 1.0e-4                # Adam learning rate (official code: 1e-4)
  betas: [0.9, 0.999]       # Adam betas
  weight_decay: 0.0         # Adam weight decay
  flip: true                # random horizontal flip
  max_scale_crop: 0.15      # random scale-crop up to this fraction (upstream: 15%)
  loss_image_order: augment_then_map  # map_then_augment: flip/crop/resize the cached full-frame mapping (fast) | augment_then_map: map each augmented raw group on the fly (upstream's order); docs/upstream.md
  num_workers: 0            # DataLoader workers (0: in-process; fastest on 2 cores; results do not depend on it)
  num_val_images: 3         # validation frames in the per-epoch MLflow panel (raw, mapped, predicted, GT)
  pose_lr_scale: 1.0        # Adam lr of the pose-only parameters (pose decoder, separate pose encoder) = lr * this (upstream: 1, one group)
  threads: 1                # intra-op CPU threads of training (torch.set_num_threads), fixed so that results are the same on any machine
                            # (they change with the count); 1: no collapse when other processes share the cores (benchmarks/bench_threads.py;
                            # upstream: PyTorch's default, one thread per core)
  cpu_kernels: portable     # portable: ATen, oneDNN and MKL pinned to the same code paths on any x86 CPU with AVX2 (AVX2 kernels,
                            # MKL_CBWR=COMPATIBLE), so that the weights need not depend on the CPU's vector instructions or vendor |
                            # native: each library picks the fastest for the CPU (upstream); README "Threads and CPU kernels"
  keep_previous: 2          # set-aside runs kept in checkpoints/<scene>.previous/<UTC>/ when a retrain starts (oldest deleted first;
                            # each holds last/best_depth/best_pose, ~325 MB at 256x320); 0: keep none. Not a DVC param (results unchanged)
  distributed:              # data-parallel training (PyTorch DDP, launched by torchrun; docs/training.md "Several GPUs or machines")
    world_size: 1           # processes sharing each global batch of batch_size samples (batch_size / world_size each; must divide it);
                            # 1: one process, no torch.distributed (upstream). >1 from dvc repro: train.py relaunches itself as
                            # `torchrun --standalone --nproc-per-node world_size`; several machines: torchrun by hand, nnodes x nproc-per-node
                            # = world_size. A DVC param: the shards (and local batch-norm statistics) change the weights
    batch_norm: sync        # with world_size > 1 (ignored at 1): sync = torch.nn.SyncBatchNorm, statistics of the global batch as in one
                            # process (CUDA only) | local = each process's own shard statistics (CPU too; differs from one process, measured
                            # in docs/training.md; the checkpoint holds rank 0's running statistics). A DVC param
    backend: auto           # torch.distributed backend: auto (nccl on CUDA, gloo on CPU) | gloo | nccl (CUDA only).
                            # Transport only (the same gradient sums), so not a DVC param

eval:                       # depth and pose evaluation (stages: eval_depth, eval_pose)
  min_depth: 1.0e-3         # Eigen min depth
  max_depth:                # depth caps per scene type (upstream: indoor 10 m, outdoor 80 m)
    indoor: 10.0
    outdoor: 80.0
  checkpoint: best_depth    # checkpoint used for depth evaluation: best_depth | best_pose | last
  pose_checkpoint: best_pose  # checkpoint used for pose evaluation: best_depth | best_pose | last
  pose_snippet: 5           # frames per ATE/RE snippet (SfMLearner: 5), stride 1
  num_figure_frames: 3      # frames per split in the qualitative figure (Fig. 7 style)
  batch_size: 8             # frames per forward pass during evaluation
  device: auto              # auto (cuda if available) | cpu | cuda
