"""The Jinja2 templates of the generated C, shipped as package data of ``slmpcgen.templates``."""
