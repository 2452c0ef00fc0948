"""Monte Carlo evaluation: episodes x planners with identical scenes, resumable
result files, paper-style tables with confidence intervals and paired tests.

Submodules are imported directly (``torchprobe.evaluation.stats``, ...) so that
importing the package stays cheap.
"""
