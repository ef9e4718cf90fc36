"""``python -m aicbf_torch.sweeps SWEEP.toml --out DIR``: the ``aicbf ablate`` command."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
