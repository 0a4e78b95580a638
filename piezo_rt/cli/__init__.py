"""The ``piezo-rt`` command line (:func:`main`)."""

from .main import main  # noqa: F401
