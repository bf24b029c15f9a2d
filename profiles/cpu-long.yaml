# CPU-long profile: the rung between the default (640 iterations per scene since session 10; the 20-minute
# `make repro`) and the GPU paper profile. Same data, networks and loss as the default; 3.75x the
# iterations. Measured (session 11, docs/training.md): both scenes at once on 2 quiet cores, one
# thread each, 23 min of training and about 27 min in all (0.5-0.65 s per iteration with the
# validation); 2 h 8 min when other runs shared the cores (session 7). It meets issue 11's
# cpu-long bar (test AbsRel 0.174 / 0.153 / 0.181, 0.78 / 0.76 / 0.55 x the layout prior). Run it beside the
# pipeline on the data `make repro` built (the workspace's DVC outputs stay untouched):
#   python tools/run_profile.py profiles/cpu-long.yaml --parallel --results docs/results_cpu_long.md
# (figures in runs/cpu-long/figures; docs/figures holds stage outputs only)
# or as a DVC experiment: dvc exp run $(python tools/apply_profile.py profiles/cpu-long.yaml --exp-args)
train:
  epochs: 16            # 16 x 150 = 2400 iterations per scene (default: 8 x 80 since session 10)
  epoch_size: 150
