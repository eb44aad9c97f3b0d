"""Tests of acfnet.engine (trainer, checkpoints, schedules, evaluation CLI glue)."""
