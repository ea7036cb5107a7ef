"""The detection pipeline under training: items, preprocessing, the detector and its evaluation.

:mod:`.item` (one sample, typed), :mod:`.dataset` (a reader's samples as items), :mod:`.augment` and :mod:`.batch`
(items to model inputs, augmented for training or not), :mod:`.preprocess` (the no-augmentation preprocessor of
evaluation and inference), :mod:`.dg_hooks` (where DG-BEV plugs in), :mod:`.detector` (``build_detector(cfg, ...)``
and the weights check), :mod:`.domain` (one domain's data), :mod:`.evaluate` (``evaluate(model, domain, ...) ->
(report, predictions)``) and :mod:`.depth_error`. The trainer, ``python -m dgbev_warp.eval``, ``Inference`` and the
Table 1 runner all use it.
"""
