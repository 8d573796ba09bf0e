"""Depth labels for training: multi-view stereo depth of posed sequences, kept where multi-view consistent.

:func:`make_labels` (``stvo-map labels``) writes a label folder (:mod:`stvo.io.label_dir`) that the
training reader (:mod:`stvo.train.real_scenes`, ``depth_labels`` / ``kind: labels``) reads.
Modules: :mod:`.sequence` (frames and poses at the storage size), :mod:`.prior` (sparse prior depth
from triangulated tracks), :mod:`.generate` (the MVS and its filter), :mod:`.check` (against a
reference depth), :mod:`.make` (the whole).
"""
from stvo_map.labels.make import LabelOptions, make_labels

__all__ = ["LabelOptions", "make_labels"]
