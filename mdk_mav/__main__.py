import sys

from mdk_mav.cli import main

sys.exit(main())
