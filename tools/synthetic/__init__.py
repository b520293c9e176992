"""Renderer and scenarios of the synthetic stress suite (``tools/make_stress_suite.py``)."""
