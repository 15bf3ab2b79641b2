"""``python -m ecp_rt.cli``: the ``ecp-rt`` command, for the processes the service starts (the
dashboard's figures and replays)."""

import sys

from ecp_rt.cli.main import main

if __name__ == "__main__":
    sys.exit(main())
