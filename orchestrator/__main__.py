"""`python -m orchestrator` is the `hilq` command."""

from orchestrator.cli import main

raise SystemExit(main())
