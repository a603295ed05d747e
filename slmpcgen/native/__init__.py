"""The generated C compiled and loaded (cffi), and cross-built for Cortex-M."""
