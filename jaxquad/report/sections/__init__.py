"""The report's sections, each a function of the data it shows that returns a
:class:`~jaxquad.report.document.Section` (or None where the run has nothing for it).

``statistics`` (headline, summary, paired comparison, sensitivity, convergence, time traces, compute
times), ``paper_tables`` (the paper's tables beside ours), ``reading_changes`` (what each open reading
moves), ``search_results`` (gain tuning, worst-case search), ``failures`` and ``provenance``; and
``failure_run``, the sections of a failure run's report (``jaxquad failure``).
:func:`jaxquad.report.content.collect` reads a sweep's run folder (:mod:`jaxquad.report.source`) and calls
them, :func:`jaxquad.report.content.collect_failure` a failure run's.
"""
