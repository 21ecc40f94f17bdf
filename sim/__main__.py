"""``python -m sim``: the simulator CLI on its own (``racetree sim`` mounts the same)."""

from sim.cli import main

raise SystemExit(main())
