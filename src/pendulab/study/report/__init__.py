"""The report of ``pendulab reproduce``: every claim of the paper beside this run's numbers.

:func:`pendulab.study.report.write.write_report` reads only the stage results of the run
directory (``RUN/<stage>/result.json``) and the figures the stages drew. It writes

* ``report.md``: the markdown report, figures linked;
* ``report.html``: the same, self-contained (figures embedded as data URIs);
* ``report.json``: the claims, each with the paper's statement, the measured values and
  where in the stage results each value came from (``source``: ``stage:key.key...``),
  which is how the test checks that every number in the report came from this run.

Verdicts: ``reproduced`` (the measurement supports the paper's statement), ``not
reproduced`` (it contradicts it) and ``differs`` (same direction, different size, or a
statement that depends on the paper's particular controllers), always with the reason;
on a study of another plant, ``not comparable`` for a claim resting on a number printed
for the paper's plant.

The modules:

- :mod:`~pendulab.study.report.values`: a claim, its values with their sources, number
  formats;
- :mod:`~pendulab.study.report.paper`: what the paper says, claim by claim;
- :mod:`~pendulab.study.report.claims`: one function per claim of the paper, each verdict
  computed from the numbers it summarises (tests/test_claims.py changes them);
- :mod:`~pendulab.study.report.anomalies`: where two analyses of one controller disagree,
  with the likely reason (the ``Anomalies`` section);
- :mod:`~pendulab.study.report.render`: the markdown, one function per section;
- :mod:`~pendulab.study.report.constraints`: the ``Constraint-aware control`` section;
- :mod:`~pendulab.study.report.htmlpage`: the same as one self-contained HTML file
  (markdown-it-py);
- :mod:`~pendulab.study.report.plant`: the plant the study ran on (the ``Plant``
  section) and what another plant than the paper's table means for each claim;
- :mod:`~pendulab.study.report.errata`: the printed vs. corrected lab model figure;
- :mod:`~pendulab.study.report.animation`: the GIF of a virtual-lab run (the ``lab`` stage
  draws it);
- :mod:`~pendulab.study.report.write`: :func:`~pendulab.study.report.write.write_report`,
  the ``report`` stage's work, and the environment.

This ``__init__`` imports nothing: it is in the import closure, hence the stage key, of
every stage that uses a module of the report (the ``lab`` stage imports only
:mod:`~pendulab.study.report.animation`).
"""

__all__: list[str] = []
