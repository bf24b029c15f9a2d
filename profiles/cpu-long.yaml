# CPU-long profile: the rung between the default (640 iterations per scene since session 10; the 20-minute
# `make repro`) and the GPU paper profile. Same data, networks and loss as the default; 3.75x the
# iterations. Sized for about 2 h for both scenes on 2 quiet CPU cores with one thread each
# (measured: 0.75-1.3 s per iteration at 64x80 with the machine partly loaded; docs/training.md
# has the outdoor run of session 4, 2400 iterations, val AbsRel 0.1868). Run it beside the
# pipeline on the data `make repro` built (the workspace's DVC outputs stay untouched):
#   python tools/run_profile.py profiles/cpu-long.yaml --parallel --results docs/results_cpu_long.md
# (figures in runs/cpu-long/figures; docs/figures holds stage outputs only)
# or as a DVC experiment: dvc exp run $(python tools/apply_profile.py profiles/cpu-long.yaml --exp-args)
train:
  epochs: 16            # 16 x 150 = 2400 iterations per scene (default: 8 x 80 since session 10)
  epoch_size: 150
