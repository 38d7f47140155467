"""Measurements against the model: records, the model run, scoring, the report, CSV input."""
