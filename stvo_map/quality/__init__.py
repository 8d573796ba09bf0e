"""Map quality and scale against references.

Accuracy, completeness and F-score against a reference surface (:mod:`.map_metrics`); a fused map
against a dataset's ground truth (:mod:`.map_reference`); the metric scale of a keyframe set from
a reference trajectory or COLMAP model (:mod:`.metric_scale`).
"""
