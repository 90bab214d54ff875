"""Shared infrastructure: diagnostics (the one-line user errors), file input and output, colour
encodings, constants that the command line needs before anything heavy loads, and output staging."""
