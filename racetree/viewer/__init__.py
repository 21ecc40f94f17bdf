"""``racetree view``: the live tree, map and timeline in a browser, or the tree in a terminal (docs/viewer.md)."""
