"""`python -m benchmarks [--quick] [--json out.json] [--markdown table.md]`: see benchmarks/suite.py."""

import sys

from benchmarks.suite import main

sys.exit(main())
