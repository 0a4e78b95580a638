"""The presets (``*.yaml`` beside this file), installed as the package ``piezo_rt.presets``.

This directory is their one home in the repository; ``pyproject.toml`` maps it to
``piezo_rt.presets`` so that an installed piezo_rt (editable or from a wheel) finds them
with :mod:`importlib.resources`: :func:`piezo_rt.config.preset_path`, ``piezo-rt configs``.
"""
