"""The ``omats-fit`` command line: argv -> options -> one library call per command -> print -> exit code."""

from .run import main as main
