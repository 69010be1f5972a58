import sys

from rig.app.cli import main

sys.exit(main())
