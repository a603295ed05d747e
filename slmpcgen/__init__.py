"""slmpcgen: successive-linearization MPC compiler (YAML model in, dependency-free C99 out)."""

__version__ = "0.1.0"
