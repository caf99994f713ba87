"""``python -m viewer render|grid|report ...`` (the same subcommands as ``shellfit``)."""
import sys

from ._cli import main

if __name__ == "__main__":
    sys.exit(main())
