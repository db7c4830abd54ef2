"""What a sweep's results say: statistics with confidence intervals, summaries, the paper's claims.

Pure functions of a results frame (pandas, numpy, scipy). Modules: ``stats`` (distributions,
paired comparisons, failures, sensitivity, convergence), ``summary`` (``summary.csv`` and the CLI's
table, on top of ``stats``), ``claims`` (the verdict on each paper claim).
"""
