import sys

from sril_trl.cli import main

sys.exit(main())
