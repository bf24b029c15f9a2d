"""Bodies of the ``eval_depth`` and ``eval_pose`` stages.

* :mod:`thermodepth.evaluation.depth` — Table I: Eigen metrics of each test group, the
  image-free depth baselines on the same images, the qualitative figure;
* :mod:`thermodepth.evaluation.pose` — Table II: snippet ATE/RE, the pose baselines on the same
  snippets, full-trajectory alignment and its figure;
* :mod:`thermodepth.evaluation.common` — what both share: loading the evaluated checkpoint, the
  method description and the MLflow parameters of the run.

The metrics files they write are read by :mod:`thermodepth.report` (``docs/results.md``) and
:mod:`thermodepth.summary`; their keys are :mod:`thermodepth.metric_keys`, the test groups and
sequences :mod:`thermodepth.vivid`. This package file imports nothing, so that importing one
submodule loads only what that one needs.
"""
