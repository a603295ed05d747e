"""QP solver backends of the generated C, each with its numpy twin or reference solver."""
