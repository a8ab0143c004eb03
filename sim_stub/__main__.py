"""``python -m sim_stub --profile vehicles/X.toml --instance I``: one stub vehicle."""

import sys

from sim_stub.cli import stub_main

if __name__ == "__main__":
    sys.exit(stub_main())
