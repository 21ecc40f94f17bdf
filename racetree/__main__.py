import sys

from racetree.cli import main

sys.exit(main())
