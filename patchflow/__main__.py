"""`python -m patchflow ...`: the `patchflow` command (patchflow.service.cli)."""
import sys

from patchflow.service.cli import main

if __name__ == "__main__":
    sys.exit(main())
