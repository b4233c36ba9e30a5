"""``python -m posereg.weights [MODEL]``: print the shipped checkpoint's path (for ``train --init``)."""

import sys

from posereg.weights import shipped_checkpoint

path = shipped_checkpoint(sys.argv[1] if len(sys.argv) > 1 else "dcp-mn")
if path is None:
    sys.exit("no shipped weights for this model")
print(path)
