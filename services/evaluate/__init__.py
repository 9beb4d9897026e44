"""Scoring attitude estimates against ground truth: metrics, alignment, datasets, offline runs.

See ``docs/evaluation.md``. :mod:`.metrics` and :mod:`.align` are pure functions the live
evaluator reuses.
"""
