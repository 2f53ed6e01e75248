"""``pendulab reproduce``: the paper's whole study as cached, resumable stages.

:mod:`~pendulab.study.config` (settings and presets), :mod:`~pendulab.study.stage` (what
a stage is; keys from the import closure), :mod:`~pendulab.study.stages` (one module per
stage), :mod:`~pendulab.study.pipeline` (:func:`~pendulab.study.pipeline.run_study`),
:mod:`~pendulab.study.report` (the report beside the paper's numbers).

This ``__init__`` imports nothing: every stage module's import closure includes it.
"""

__all__: list[str] = []
