"""Fitting a material to a capture's targets: options and results, the objective, the search,
the solver and its steps, uncertainty, the verdict, the Illuminant fit, and the public ``fit``."""
