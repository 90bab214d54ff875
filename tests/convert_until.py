"""``omats-fit convert ...`` that stops for good once it has written N
converted materials, for ``tests/test_batch.py`` to kill it there from
outside (SIGKILL), as a crash or ``kill -9`` would::

    python tests/convert_until.py N convert OLD/ --out-dir NEW/ ...

The program runs as installed (``python -m omats_fit``); only the batch's
writer of converted materials is wrapped, here, so that the kill lands at a
known point whatever the machine's speed.
"""

import signal
import sys


def main() -> None:
    from omats_fit.cli import main as omats_fit
    from omats_fit.conversion import batch

    limit, sys.argv = int(sys.argv[1]), ["omats-fit", *sys.argv[2:]]
    write, written = batch.atomic_write_text, []

    def write_then_stop(path, text):
        write(path, text)
        written.append(path)
        while len(written) >= limit:
            signal.pause()  # until the test's SIGKILL

    batch.atomic_write_text = write_then_stop
    omats_fit()


if __name__ == "__main__":  # not in the batch's worker processes, which import this file too (spawn)
    main()
