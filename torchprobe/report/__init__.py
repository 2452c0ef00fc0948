"""Reading results: TensorBoard dashboards, matplotlib figures, GIF/MP4 videos.

Submodules are imported directly (``torchprobe.report.tensorboard``, ...); the
plotting ones need the ``plots`` extra (matplotlib, imageio).
"""
