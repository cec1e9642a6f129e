import sys

from edgs.cli import main

sys.exit(main())
