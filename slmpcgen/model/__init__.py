"""The model: the YAML file read and validated (spec), its expressions, the symbolic model and its
numeric twin."""
