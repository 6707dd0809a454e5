"""``make test`` runs the files that start the real SITL firmware one after another on one worker
(``tests/conftest.py``'s ``FIRMWARE_FILES``): a file that starts it and is not listed would run beside them."""

from pathlib import Path

from tests.conftest import FIRMWARE_FILES

TESTS = Path(__file__).parent


def test_every_file_that_starts_the_firmware_is_in_the_firmware_group():
    call = "find_ardupilot_bin" + "("  # written so that this file is not one of them
    starts = {p.name for p in TESTS.glob("test_*.py") if call in p.read_text(encoding="utf-8")}
    assert starts == FIRMWARE_FILES, (sorted(starts - FIRMWARE_FILES), sorted(FIRMWARE_FILES - starts))
