"""`python -m opa.cli` (the same as the `opa` console script)."""
import sys

from opa.cli import main

sys.exit(main())
