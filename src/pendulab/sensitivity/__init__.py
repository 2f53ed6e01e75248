"""Parameter sensitivity (paper section 4): local trajectories S = p* dz/dp
(:mod:`~pendulab.sensitivity.local`: complex step vs forward/reverse AD, the naive complex
step) and global DGSM rankings with SALib validation (:mod:`~pendulab.sensitivity.dgsm`).

This ``__init__`` imports neither: the study's ``sensitivity`` and ``dgsm`` stages are
keyed by their import closures, and an edit to one must not redo the other.
"""

__all__: list[str] = []
