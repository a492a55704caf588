import os

# the CLI's persistent compilation cache stays off in tests (test_cli checks it in subprocesses)
os.environ.setdefault("GCJAX_NO_CACHE", "1")

import gcjax  # noqa: E402,F401  (enables float64 before any test builds arrays)
