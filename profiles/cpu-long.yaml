# CPU-long profile: the rung between the default (about 400 iterations per scene, the 20-minute
# `make repro`) and the GPU paper profile. Same data, networks and loss as the default; 6x the
# iterations. Sized for about 2 h for both scenes on 2 CPU cores with OMP_NUM_THREADS=1
# (estimate from the default's measured step time: 2400 iterations x ~1.3 s + validation; only its
# first 6 epochs have run, docs/training.md). Apply it as an overlay and run in a separate workspace:
#   python tools/apply_profile.py profiles/cpu-long.yaml --out params.cpu-long.yaml
#   dvc exp run -S train.epochs=16 -S train.epoch_size=150      (the same values, one -S each)
train:
  epochs: 16            # 16 x 150 = 2400 iterations per scene (default: 5 x 80)
  epoch_size: 150
