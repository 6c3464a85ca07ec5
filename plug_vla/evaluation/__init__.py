"""Evaluation: closed-loop rollouts in the simulators (``evaluate``) and offline predictions on
dataset frames (``predict``)."""
