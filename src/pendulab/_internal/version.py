"""The package version: one home, read by ``pendulab.__version__``, ``pendulab --version``,
the packaging metadata (pyproject's dynamic version) and the study's stage keys."""

__all__ = ["VERSION"]

VERSION = "0.1.0"
