"""``python -m posehead`` = the ``posehead`` console script."""

from .cli import main

raise SystemExit(main())
