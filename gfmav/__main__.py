import sys

from gfmav.cli import main

sys.exit(main())
