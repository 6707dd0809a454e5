"""Suite-wide guards."""

import sys

import pytest

SMALLEST_NORMAL = sys.float_info.min


@pytest.fixture(autouse=True)
def no_flush_to_zero_leak():
    """Fail the test that leaves the process flushing subnormal floats to zero (e.g. a leaked
    ``torch.set_flush_denormal(True)``): it silently changes every later computation."""
    yield
    assert SMALLEST_NORMAL / 2 > 0.0, "this test left flush-to-zero on (process-wide floating-point state)"
