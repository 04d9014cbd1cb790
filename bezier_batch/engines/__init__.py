"""Engines that run the batch pipeline elsewhere than ``bezier_batch.dispatch`` (this process):
``ray_engine`` on a Ray cluster."""

ENGINES = ("local", "ray")
