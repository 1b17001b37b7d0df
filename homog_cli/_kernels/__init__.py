"""The compiled kernels of the robust estimator (Cython, GIL released around every loop): the core
(``_core.pyx`` and its includes, split as PoseLib splits its estimators: scores, models,
sampling, the loop, refinement) behind the argument boundary (``_boundary.pyx``), which is all a
caller reaches. This face hands on the boundary's names."""

from ._boundary import (BUILD, MAX_ITERS, MAX_POINTS, Model, Score, adaptive_iterations, corner_covariance,
                        dlt_fit, final_fit, normalise_pair, polish, ransac_loop, refine_transfer, screen_4pt_batch,
                        solve_4pt_batch, support, transfer_errors)

__all__ = ["BUILD", "MAX_ITERS", "MAX_POINTS", "Model", "Score", "adaptive_iterations", "corner_covariance", "dlt_fit",
           "final_fit", "normalise_pair", "polish", "ransac_loop", "refine_transfer", "screen_4pt_batch",
           "solve_4pt_batch", "support", "transfer_errors"]
