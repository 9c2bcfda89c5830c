"""Shared test set-up: one BLAS thread (as launch.py sets for every role process); the
offline cache kept between runs is the test session's own (a temporary directory), so the
tests neither read a user's cache nor fill it."""
import atexit
import os
import shutil
import tempfile

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
if "REFLECTOR_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="reflector-test-cache-")
    os.environ["REFLECTOR_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
