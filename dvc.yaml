# thermodepth pipeline. Paths are CLI arguments here; hyperparameters come from params.yaml.
# Each stage depends on its own script, the library modules it uses, and its params by key.
stages:
  synthesize:
    cmd: python pipeline/synthesize.py data/raw/synthetic
    deps:
      - pipeline/synthesize.py
      - src/thermodepth/synth
      - src/thermodepth/data/layout.py
    params:
      - synth
    outs:
      - data/raw/synthetic

  extract:
    cmd: python pipeline/extract.py ${extract.raw_root} data/processed
    deps:
      - pipeline/extract.py
      - src/thermodepth/data
      - ${extract.raw_root}
    params:
      - extract
    outs:
      - data/processed

  map:
    foreach: [indoor, outdoor]
    do:
      cmd: python pipeline/map_groups.py data/processed data/mapped/${item} --scene ${item}
      deps:
        - pipeline/map_groups.py
        - src/thermodepth/mapping.py
        - src/thermodepth/data/layout.py
        - data/processed
      params:
        - mapping
      outs:
        - data/mapped/${item}
