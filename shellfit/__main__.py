import sys

from shellfit.cli import main

sys.exit(main())
