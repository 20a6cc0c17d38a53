"""``python -m bench``: the FIMic-Bench command line."""

from bench.cli import main

raise SystemExit(main())
