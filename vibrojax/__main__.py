"""``python -m vibrojax attractor|matrix|basins ...`` (see vibrojax.cli)."""

from vibrojax.cli import main

raise SystemExit(main())
