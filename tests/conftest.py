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


FIRMWARE_FILES = frozenset({"test_ardupilot_copter.py", "test_ardupilot_copter_truth.py", "test_ardupilot_rover.py",
                            "test_ardupilot_sitl.py", "test_fake_firmware_vs_sitl.py"})
"""The test files that run the real ArduPilot SITL firmware (each finds it with ``find_ardupilot_bin``:
``tests/test_suite_groups.py`` checks the list against them). Under ``make test`` (``--dist loadgroup``) they run one
after another on one worker, never two at once: SITL runs on the wall clock, and beside another worker on a 2-core
machine the harness loop stalled (1.0-1.4 s of firmware time in one step), which ended in a 1.1 s GPS_INPUT gap in
the rover's stream once and in the copter's looks lost for 3 s once (two of the first three suite runs on both
cores, 2026-12-21; which test ran beside them was not recorded). A second SITL with its harness and vehicle process
is the heaviest neighbour there is."""


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Under ``--dist loadgroup``: each test file is one unit of work (as ``loadfile``: a module's fixture runs
    once), and :data:`FIRMWARE_FILES` together are one."""
    if not (config.getoption("loadgroup", False) or config.getoption("dist", "no") == "loadgroup"):
        return  # what xdist's own worker reads (``loadgroup``); ``dist`` on the controller
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            name = item.path.name
            item.add_marker(pytest.mark.xdist_group("firmware" if name in FIRMWARE_FILES else name))
