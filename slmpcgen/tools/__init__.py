"""What users run on a model and its controller: simulation, benchmarks, validation, NMPC
comparison."""
