"""`python -m pedlog` is the `pedlog` command."""

from pedlog.cli import main

raise SystemExit(main())
