"""Shared by both stations: configuration, messages, models, the controller, metrics."""
