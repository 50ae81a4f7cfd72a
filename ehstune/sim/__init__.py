"""Simulation stage: plant, reference, scenarios, the compiled kernel, the recorder and the
metrics."""
