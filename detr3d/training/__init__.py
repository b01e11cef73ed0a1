"""Training: the loop and its parts (step, optimiser and schedule, checkpoints, logs, sample stream,
time budget, distributed) and the config-driven run of ``detr3d train``."""
