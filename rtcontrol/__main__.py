import sys

from rtcontrol.cli import main

sys.exit(main())
