"""The version of twin, in one place: the package's ``__version__``, ``twin --version`` and the ONNX
metadata read it here (tests/test_packaging.py checks it against pyproject.toml)."""

__version__ = "0.1.0"
