"""The nuScenes detection metric under its original public name; it lives in `detr3d.evaluation.metric`."""

from detr3d.evaluation.metric import TP_METRICS, evaluate, evaluate_subset, filter_boxes, format_table

__all__ = ["TP_METRICS", "evaluate", "evaluate_subset", "filter_boxes", "format_table"]
