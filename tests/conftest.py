"""Test-session setup: passive OpenMP waiting (set before torch loads), as the CLI does, so timing-bound tests
(the one-minute overfit) are not starved by spinning threads on a shared machine."""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
