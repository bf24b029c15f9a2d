# The paper's Table III (Sec. VI-D) on the synthetic benchmark (issue 16):
#   python tools/ablation.py ablations/table3.yaml --jobs 2
# trains and evaluates every row x seed x scene into runs/table3/ (resumable) and writes
# docs/results_table3.md and docs/figures/ablation_table3.png (thermodepth.ablation).
# Each row is an overlay on params.yaml; `paper` names the paper's own row printed beside it.
# The grid overlay (under every row's) pins the session-9 defaults it ran with (129 min on 2 cores):
# train.epochs 5 (5 x 80 iterations) and model.input_normalization fixed. Since session 10 the
# default is 8 epochs with the robust input; at 8 epochs the grid would take ~3.5 h.
name: table3
scenes: [indoor, outdoor]
seeds: [0, 1, 2]
steps: [depth]
overlay: {train: {epochs: 5}, model: {input_normalization: fixed}}
rows:
  - name: base
    label: "Base (raw values in the loss)"
    paper: base
    overlay: {mapping: {method: raw}}
  - name: local_window
    label: "Shin et al. (T): local-window min-max"
    paper: ""
    overlay: {mapping: {method: local_window}}
  - name: tctr
    label: "+ TCTR"
    paper: tctr
    overlay: {mapping: {method: tctr}}
  - name: tctr_lde
    label: "+ LDE (TCTR + LDE, N_bin 30: the default)"
    paper: tctr_lde
    overlay: {}
  - name: n_bins_20
    label: "TCTR + LDE, N_bin 20"
    paper: n_bins_20
    overlay: {mapping: {n_bins: 20}}
  - name: n_bins_40
    label: "TCTR + LDE, N_bin 40"
    paper: n_bins_40
    overlay: {mapping: {n_bins: 40}}
  - name: supervised
    label: "Supervised: the same network on GT depth (not the paper's MiDaS-v2)"
    paper: ""
    overlay: {train: {mode: supervised}}
claims:
  - {text: "(c) Base > TCTR", better: tctr, worse: base}
  - {text: "(c) TCTR >= TCTR + LDE", better: tctr_lde, worse: tctr}
  - {text: "(d) N_bin 30 better than 20", better: tctr_lde, worse: n_bins_20}
  - {text: "(d) N_bin 30 better than 40", better: tctr_lde, worse: n_bins_40}
  - {text: "Self-supervised below its supervised bound", better: supervised, worse: tctr_lde}
