"""The stages of ``pendulab reproduce``, one module each, in the order they run.

Every stage calls the library's own API (the same functions as the individual commands),
writes its files into ``ctx.dir`` and returns the numbers the report needs; paths in
results are relative to the run directory. Each module defines ``STAGE``; its key
covers the module's import closure (:mod:`pendulab.study.stage`). To add a stage, write
a module here with ``run_<name>(ctx)``, its ``inputs`` and ``STAGE``, and list it in
:data:`pendulab.study.pipeline.STAGES`. This ``__init__`` imports nothing: every
stage's closure includes it, and it must not pull in the other stages.
"""

__all__: list[str] = []
