import os

# the CLI's persistent compilation cache stays off in tests (test_cli checks it in subprocesses), and so does
# its one-device-per-core setting: main() called in a test process must not change the process's devices
os.environ.pop("GCJAX_CACHE_DIR", None)
os.environ.pop("GCJAX_CACHE", None)
os.environ["GCJAX_HOST_DEVICES"] = "1"

import gcjax  # noqa: E402,F401  (enables float64 before any test builds arrays)
