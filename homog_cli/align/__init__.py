"""Stacks and sequences onto one frame: exposure brackets, focus stacks, timelapses, bursts,
scans of one page (:func:`register_stack`, then :func:`warped_frames` and :func:`merge_frames`),
and videos stabilised (:func:`stabilise`)."""

from __future__ import annotations

from .merge import MERGERS, merge_frames
from .output import output_canvas, warped_frames
from .prepare import clipped_mask, registration_copy
from .register import FrameResult, StackRegistration, reference_index, register_stack
from .video import StabiliseResult, stabilise

__all__ = ["register_stack", "StackRegistration", "FrameResult", "reference_index", "registration_copy",
           "clipped_mask", "output_canvas", "warped_frames", "merge_frames", "MERGERS", "stabilise",
           "StabiliseResult"]
