"""calibrate stage: scene parameters from measurements (``fit``, docs/fit.md)."""
