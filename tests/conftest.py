import os

# the CLI's persistent compilation cache stays off in tests (test_cli checks it in subprocesses)
os.environ.pop("GCJAX_CACHE_DIR", None)
os.environ.pop("GCJAX_CACHE", None)

import gcjax  # noqa: E402,F401  (enables float64 before any test builds arrays)
