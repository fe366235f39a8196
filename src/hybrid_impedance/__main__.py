"""``python -m hybrid_impedance``: see :mod:`hybrid_impedance.cli`."""

import sys

from .cli import main

if __name__ == "__main__":  # not when a worker process (a study's Dask workers) imports this module again
    sys.exit(main())
