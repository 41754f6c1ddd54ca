"""Reports: one reader/writer per result file, markdown and figures.

* :mod:`~myocal.reports.fit` -- ``fit.json`` (writer, and :func:`~myocal.reports.fit.leg_from_fit`
  its reader), ``report.md``, figures, ``problem_resolved.toml``, ``failure.json``;
* :mod:`~myocal.reports.loop` -- ``loop.json`` and its report;
* :mod:`~myocal.reports.stretch` -- ``params.json`` (writer and reader), ``study.json`` and reports;
* :mod:`~myocal.reports.moments` -- ``myocal moments``: ``summary.json``, ``predictions.csv``;
* :mod:`~myocal.reports.compare` -- ``comparison.json`` / ``comparison.md``;
* :mod:`~myocal.reports.plots` -- the figures (matplotlib, no screen needed).
"""
