"""Experiments: a trained agent scored on environments, whole studies, and their reports."""
